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
# # 06 · Relative pose across wide baselines — the classical rows of Table 1
#
# The paper's Table 1 reports rotation accuracy (Acc@5/10/15°) of the relative pose estimated
# from matches on 90–120° object pairs. Here the classical and pretrained rows run on rendered
# held-out 90–120° pairs (shoe, camera, unseen categories) and on real photographs (the
# Middlebury temple, in the 90–120° band and easier bands): SIFT and ALIKED (standing in for
# SuperPoint) with mutual nearest neighbours and Lowe's ratio test, pretrained LightGlue
# (standing in for SG-MegaDepth), and NOCS + sparse / dense PnP with the rendered NOCS (an
# oracle upper bound) and, for shoes as in the paper, with the trained NOCS network of 02.
# Pose AUC@5/10/20 (SuperGlue's convention) and 95% bootstrap intervals sit beside.

# %% tags=["parameters"]
scale = "small"
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.nbrun import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import evaluate, paper, report

summaries = evaluate.first_results_table(S, out, seed=seed, network_nocs=True)

# %% [markdown]
# ## Rendered 90–120° pairs, beside the paper's Objectron numbers

# %%
records = evaluate.report_records(summaries["rendered"], "table1", S.name, seed)
report.update_results(out / "results.json", records)
print(report.markdown_table(records, paper.ACC, ("shoe", "camera", "unseen"), paper.TABLE1, evaluate.PAPER_ROWS))

# %%
print((out / "table1_rendered.md").read_text())

# %% [markdown]
# ## Temple photographs by optical-axis band

# %%
report.update_results(out / "results.json", evaluate.report_records(summaries["temple"], "temple", S.name, seed))
print((out / "table1_temple.md").read_text())
