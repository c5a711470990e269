# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 07 · Keypoints per view — paper Table 4
#
# **What the paper does.** Its appendix asks whether more keypoints at test time help a matcher
# trained with 1024 a view: the shoe SG-Finetuned and the NOCS LFM-3D, *without retraining*,
# get 1024, 2048 and 4096 SuperPoint keypoints per view on the 90–120° shoe pairs and are scored
# by Acc@5/10/15 as in Table 1. It finds LFM-3D ahead of SG-Finetuned at every count, and the
# count itself mattering little (best at 2048 for both).
#
# **The protocol here** (`tables.keypoint_table`). Our matchers are trained with $n_{\text{train}}$
# keypoints a view (`TrainScale.max_keypoints`) and tested, unchanged, with
# $n \in \{n_{\text{train}}, 2n_{\text{train}}, 4n_{\text{train}}\}$ (`rows.keypoint_counts`: the
# paper's ratio 1:2:4), on the rendered 90–120° shoe test pairs, with the pose pipeline,
# Acc@N and cluster-bootstrap intervals of `06_relative_pose`. The row at the count in the
# same place of the ratio is the paper's. Where the detector finds fewer keypoints on the object
# than a count allows, the count changes nothing: the table states the median detected at each.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from IPython.display import Markdown, display

from lfm3d import report
from lfm3d.experiments import paper, rows, sections, tables

print("keypoint counts:", rows.keypoint_counts(S))
summaries = tables.keypoint_table(S, out, seed=seed)

# %%
records = report.summary_records(summaries, "table4", S.name, seed)
report.update_results(out / "results.json", records)
display(Markdown(report.records_table(records, paper.ACC, ("shoe",), paper.TABLE4, rows.table4_paper_rows(S))))
display(Markdown((out / "table4.md").read_text()))

# %% [markdown]
# ## Against the paper
#
# Read from the records above (unpaired intervals: Table 4 has no paired differences, so a
# claim holds only when the two intervals do not overlap). A count above what the detector finds
# on the object changes nothing: the table's note gives the median detected at each count.

# %%
Markdown(sections.against_the_paper(out / "results.json", "07"))
