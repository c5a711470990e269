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
# The shoe finetuned 2D matcher and LFM-3D (NOCS) evaluated with more keypoints per view than
# they were trained with, in the paper's ratio 1:2:4 (paper: 1024 / 2048 / 4096), without
# retraining, on the rendered 90–120° shoe test pairs.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import report
from lfm3d.experiments import paper, rows, tables

print("keypoint counts:", rows.keypoint_counts(S))
summaries = tables.keypoint_table(S, out, seed=seed)

# %%
records = report.summary_records(summaries, "table4", S.name, seed)
report.update_results(out / "results.json", records)
print(report.records_table(records, paper.ACC, ("shoe",), paper.TABLE4, rows.table4_paper_rows(S)))
print((out / "table4.md").read_text())
