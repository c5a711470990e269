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
# Matches on held-out 90–120° pairs for the pretrained 2D matcher, the 2D finetuned one and
# LFM-3D (on shoes also the LFM-3D trained and fed with the rendered NOCS): green where the
# match agrees with the ground truth (reprojection within the threshold of
# `lfm3d.groundtruth`), red where not. Then LFM-3D's failure cases (its largest
# rotation errors) and a temple photograph pair (no ground truth: random colours).

# %% tags=["parameters"]
scale = "small"
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.nbrun import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import evaluate, plots

splits = evaluate.rendered_test_splits(S)
shoe_models = (evaluate.PRETRAINED_2D, "SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)", evaluate.REFERENCE_3D)
camera_models = (evaluate.PRETRAINED_2D, "SG-Finetuned (camera)", "LFM-3D MDE (camera)")
for split, models in (("shoe", shoe_models), ("camera", camera_models)):
    pair = splits[split][0]
    plots.save_figure(plots.matches_figure(pair, evaluate.qualitative_matches(S, pair, models)),
                      out / f"fig1_matches_{split}.png")

# %% [markdown]
# ## Failure cases of LFM-3D (shoe): the pairs with its largest rotation errors

# %%
for rank, k in enumerate(evaluate.failure_pairs(S, "LFM-3D NOCS (shoe)", "shoe", count=2)):
    pair = splits["shoe"][k]
    plots.save_figure(plots.matches_figure(pair, evaluate.qualitative_matches(S, pair, shoe_models)),
                      out / f"fig5_failure_{rank}.png")

# %% [markdown]
# ## A temple photograph pair (90–120°), generic models

# %%
temple = evaluate.temple_evaluation_pairs(S, evaluate.TEMPLE_BANDS[0])
if temple:
    models = (evaluate.PRETRAINED_2D, "SG-Finetuned (generic)", "LFM-3D MDE (generic)")
    panels = evaluate.qualitative_matches(S, temple[0], models, S.features.real_max_keypoints)
    plots.save_figure(plots.matches_figure(temple[0], panels), out / "fig1_matches_temple.png")
