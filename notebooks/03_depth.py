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
# # 03 · Monocular inverse depth — the class-agnostic 3D signal (paper Sec. 4.2, appendix Fig. 6)
#
# The paper uses the off-the-shelf DPT model (inverse depth, known only up to scale and shift).
# DPT weights cannot be downloaded here, so a small class-agnostic encoder–decoder is trained with
# a scale-and-shift-invariant loss (MiDaS style) on single views rendered for it
# (`lfm3d.signaldata`: instances 1000 and up of every *seen* category, none in any pair set);
# `signals.ExternalDepth(fn)` plugs in DPT/MiDaS when a user has the weights on disk. Metrics
# after per-image least-squares scale-and-shift alignment of inverse depth, then inverted to
# depth: RMSE in cm over object pixels, the same as a fraction of a constant prediction's (which
# the alignment turns into the mean inverse depth), AbsRel and δ<1.25, on the pair sets' instances
# of the seen categories and on the unseen categories. Objects of 30 cm seen from 0.5–1.2 m
# span a narrow depth range, so the constant already scores well on δ<1.25; RMSE relative to
# the constant separates the sources better.
#
# At scale `release` (what `make figures` runs) the network is the committed release model,
# loaded, not trained: `models/inverse-depth-seen.safetensors` with its card `models/inverse-depth-seen.json` (recipe,
# training data key, steps, wall time, machine, commit, sha256, validation curve); `make train`
# retrains it, and so does this notebook with `retrain=True`.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root
retrain = False          # scale `release`: train the network again (`make train`'s recipe) instead of
                         # loading the committed one from models/

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from IPython.display import Markdown, display

from lfm3d import plots, report, signalnet, signals
from lfm3d.experiments import datasets, estimators
from lfm3d.shapes import SEEN_CATEGORIES, UNSEEN_CATEGORIES

source = estimators.ensure_depth_net(S, retrain=retrain)
log = estimators.network_log(S, "inverse_depth", list(SEEN_CATEGORIES), retrained=retrain)   # the card of a released model
print("network:", source.net.cfg, f"{signalnet.count_parameters(source.net) / 1e6:.2f}M parameters")
print("training:", {k: v for k, v in log.items() if k not in ("curve", "code", "recipe", "architecture", "commit")})
fig = plots.validation_curve_figure({f"depth_net ({S.name})": log["curve"]}, "depth RMSE, validation (cm)")
plots.save_figure(fig, out / f"03_depth_curve_{S.name}.png")
print(" | ".join(f"{c['step']}: {c['val_cm']:.2f} cm" for c in log["curve"]))

# %% [markdown]
# ## Depth RMSE (cm), relative to a constant, AbsRel and δ<1.25 after scale-and-shift alignment

# %%
rows = estimators.evaluate_depth(S, source)
table = estimators.metrics_markdown(rows, {"rmse_cm": "RMSE (cm)", "const_rmse_cm": "constant RMSE (cm)",
                                           "rel_rmse": "RMSE / constant's", "absrel": "AbsRel",
                                           "const_absrel": "constant AbsRel", "delta1": "δ<1.25",
                                           "const_delta1": "constant δ<1.25", "views": "views"})
table += f"\nScale `{S.name}`: procedural renders; the paper used DPT (no depth metrics reported).\n"
(out / f"03_depth_metrics_{S.name}.md").write_text(table)
report.update_results(out / "results.json", [
    report.Record("depth", name, "synthetic", metric, m[metric], None, None, S.name, seed)
    for name, m in rows.items() for metric in ("rmse_cm", "rel_rmse", "absrel", "delta1")])
display(Markdown(table))

# %% [markdown]
# ## Rendered views: input / predicted / rendered inverse depth / error (like Fig. 6)
# Predicted inverse depth is shown after alignment to the rendered one (same colour scale).

# %%
views = (datasets.split_views(S, "test", list(SEEN_CATEGORIES), 3, seed)
         + datasets.split_views(S, "test", list(UNSEEN_CATEGORIES), 3, seed))
examples = [signals.example_maps(source, v, "inverse_depth") for v in views]
fig = plots.signal_examples_figure(
    examples, [("rgb", "input"), ("pred", "predicted (aligned)"), ("gt", "rendered"), ("error", "error")],
    error_label="|d - d*| / d*", column_titles=[f"{v['category']}" for v in views])
plots.save_figure(fig, out / f"03_depth_examples_{S.name}.png")

# %% [markdown]
# ## Real temple views (qualitative)
# The Middlebury temple has **no ground-truth depth**, so these are shown, not scored. The mask is
# `realdata.brightness_mask` (bright plaster on a dark cloth); the prediction is min–max
# normalized on it.

# %%
temple = datasets.temple_views(4)
examples = [signals.example_maps(source, v, "inverse_depth") for v in temple]
fig = plots.signal_examples_figure(examples, [("rgb", "input"), ("mask", "mask"), ("pred", "predicted inverse depth")],
                                   column_titles=[v["name"] for v in temple])
plots.save_figure(fig, out / f"03_depth_temple_{S.name}.png")
