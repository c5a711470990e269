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
# # 08 · Qualitative matches — paper Figs. 1 and 5
#
# **What the paper shows.** Matches at confidence 0.2 on wide-baseline pairs: SG-MegaDepth
# finds few, low-confidence matches; finetuning raises their confidence; LFM-3D adds correct
# matches spread over more of the object, which helps the essential-matrix estimate. Its
# failures: feature-less objects and out-of-distribution shapes, where the local features and
# the 3D estimate both go wrong.
#
# **Here.** Matches on held-out 90–120° pairs for the pretrained 2D matcher, the 2D finetuned one and
# LFM-3D (on shoes also the LFM-3D trained and fed with the rendered NOCS): green where the
# match agrees with the ground truth (reprojection within the threshold of
# `lfm3d.groundtruth`), red where not. Then LFM-3D's failure cases (its largest
# rotation errors) and a temple photograph pair (no ground truth: random colours).

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import plots
from lfm3d.experiments import datasets, rows, tables

shoe_models = (rows.PRETRAINED_2D, "SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)", rows.REFERENCE_3D)
camera_models = (rows.PRETRAINED_2D, "SG-Finetuned (camera)", "LFM-3D MDE (camera)")
pairs = {split: datasets.eval_pairs(S, split) for split in ("shoe", "camera")}
stored = {split: datasets.eval_features(S, split) for split in ("shoe", "camera")}
for split, models in (("shoe", shoe_models), ("camera", camera_models)):
    panels = tables.qualitative_matches(S, pairs[split][0], models, stored[split], k=0)
    plots.save_figure(plots.matches_figure(pairs[split][0], panels), out / f"fig1_matches_{split}.png")

# %% [markdown]
# ## Failure cases of LFM-3D (shoe): the pairs with its largest rotation errors

# %%
for rank, k in enumerate(tables.failure_pairs(S, "LFM-3D NOCS (shoe)", "shoe", count=2)):
    panels = tables.qualitative_matches(S, pairs["shoe"][k], shoe_models, stored["shoe"], k=k)
    plots.save_figure(plots.matches_figure(pairs["shoe"][k], panels), out / f"fig5_failure_{rank}.png")

# %% [markdown]
# ## A temple photograph pair (90–120°), generic models

# %%
temple = datasets.temple_evaluation_pairs(S, datasets.TEMPLE_BANDS[0])
if temple:
    models = (rows.PRETRAINED_2D, "SG-Finetuned (generic)", "LFM-3D MDE (generic)")
    panels = tables.qualitative_matches(S, temple[0], models, max_keypoints=S.features.real_max_keypoints)
    plots.save_figure(plots.matches_figure(temple[0], panels), out / "fig1_matches_temple.png")
