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
# # 02 · NOCS regression — the class-specific 3D signal (paper Sec. 4.2, Fig. 3)
#
# **What the paper does.** LFM-3D's class-specific 3D signal is the Normalized Object Coordinate
# Space (NOCS, Wang et al. 2019): every model of a category is registered in one canonical frame
# and scaled to the same extent (about 30 cm), and a network predicts, for every object pixel,
# the point of the unit cube it shows. Here a mesh vertex $\mathbf X$ of the canonical frame
# (centre $\mathbf c$, longest side $s = 30$ cm, `lfm3d.shapes`) has
#
# $$\mathbf n(\mathbf X) = \frac{\mathbf X - \mathbf c}{s} + \tfrac12 \in [0, 1]^3 ,$$
#
# rendered exactly per pixel by `lfm3d.data`. The paper trains a 28M-parameter U-Net (a reduced
# Imagen U-Net) on 327 Google Scanned Objects shoes, 500 renders each, to regress $\mathbf n$
# directly (not by classification as in the original NOCS), from a tight crop around the
# instance mask, and reports a regression error of **1.4 cm** on unseen shoe models.
#
# **What this notebook does.** The same network idea (`lfm3d.signalnet.UNet`) is trained on single
# views rendered for it (`lfm3d.signaldata`): procedural *shoe* instances of their own id range
# (1000 and up, none of them in any pair set), random direction, distance, focal length, crop
# jitter and roll, upright views oversampled, colour augmentation. The loss
# (`signalnet.nocs_loss`, kind `l1`) is the masked mean absolute error over the object mask $M$,
# plus, where the network has a mask head, $0.2\times$ the binary cross-entropy of the mask:
#
# $$\mathcal L_{\text{NOCS}} = \frac{1}{3\,|M|} \sum_{i \in M} \lVert \hat{\mathbf n}_i - \mathbf n_i \rVert_1
#   \; [+\, 0.2\, \mathrm{BCE}(\hat m, M)] .$$
#
# The reported error is the paper's: the mean Euclidean distance in cm on the 30 cm object,
# $e = \frac{30\,\text{cm}}{|M|} \sum_{i\in M} \lVert \hat{\mathbf n}_i - \mathbf n_i \rVert_2$, over the
# pixels (and at the keypoints LFM-3D reads it at), on every shoe instance of the pair sets (all
# unseen by the network), with a 95% interval from a bootstrap over instances, beside the trivial
# baseline that predicts the mean training NOCS everywhere. The mask is the rendered one (the
# paper uses an off-the-shelf instance segmenter).
#
# At scale `release` (what `make figures` runs) the network is the committed release model,
# loaded, not trained: `models/nocs-shoe.safetensors` with its card `models/nocs-shoe.json` (recipe,
# training data key, steps, wall time, machine, sha256, validation curve); `make train`
# retrains it, and so does this notebook with `retrain=True`.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root
retrain = False          # scale `release`: train the network again (`make train`'s recipe) instead of
                         # loading the committed one from models/
category = "shoe"

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from IPython.display import Markdown, display

from lfm3d import plots, report, signalnet, signals
from lfm3d.experiments import datasets, estimators, paper, sections

source = estimators.ensure_nocs_net(S, category, retrain=retrain)
log = estimators.network_log(S, "nocs", [category], retrained=retrain)   # the card of a released model
print("network:", source.net.cfg, f"{signalnet.count_parameters(source.net) / 1e6:.2f}M parameters")
print("training:", {k: v for k, v in log.items() if k not in ("curve", "code", "recipe", "architecture", "commit")})

# %% [markdown]
# ## Validation curve (held-out training-range instances, inference-like crops)

# %%
rows = estimators.evaluate_nocs(S, category, source)
fig = plots.validation_curve_figure({f"nocs_net ({S.name})": log["curve"]}, "NOCS error, validation (cm)",
                                    rows["mean-NOCS baseline, unseen instances"]["nocs_cm"],
                                    "mean-NOCS baseline (unseen instances)")
plots.save_figure(fig, out / f"02_nocs_curve_{S.name}.png")
print(" | ".join(f"{c['step']}: {c['val_cm']:.2f} cm" for c in log["curve"]))

# %% [markdown]
# ## NOCS error in cm (30 cm objects), unseen shoe instances: pixels, keypoints, elevation

# %%
table = estimators.metrics_markdown(rows, {"nocs_cm": "NOCS error (cm)", "nocs_cm_lo": "95% low",
                                           "nocs_cm_hi": "95% high", "x_cm": "|x| (cm)", "y_cm": "|y| (cm)",
                                           "z_cm": "|z| (cm)", "pixels": "pixels / keypoints",
                                           "instances": "instances"})
table += (f"\nPaper (28M U-Net, GSO shoes, unseen models): {paper.NOCS_ERROR_CM:g} cm. Scale `{S.name}`: procedural {category} "
          f"renders; keypoints: {S.features.extractor}, {S.features.max_keypoints} a view.\n")
(out / f"02_nocs_error_{S.name}.md").write_text(table)
report.update_results(out / "results.json", [
    report.Record("nocs", name, "synthetic", metric, m[metric], m["nocs_cm_lo"] if metric == "nocs_cm" else None,
                  m["nocs_cm_hi"] if metric == "nocs_cm" else None, S.name, seed)
    for name, m in rows.items() for metric in ("nocs_cm", "x_cm", "y_cm", "z_cm")]
    + [report.Record("nocs", "nocs_net, validation (training-range instances)", "synthetic", "nocs_cm",
                     log["curve"][-1]["val_cm"], None, None, S.name, seed)])
display(Markdown(table))

# %% [markdown]
# ## Input / mask / predicted NOCS / error (like Fig. 3)

# %%
views = datasets.split_views(S, "test", [category], 6, seed)
examples = [signals.example_maps(source, v, "nocs") for v in views]
fig = plots.signal_examples_figure(
    examples, [("rgb", "input"), ("mask", "mask"), ("pred", "predicted NOCS"), ("gt", "rendered NOCS"),
               ("error", "error")], error_label="NOCS error (cm)")
plots.save_figure(fig, out / f"02_nocs_examples_{S.name}.png")

# %% [markdown]
# ## Against the paper
#
# Read from the records this notebook wrote (`figures/results.json`). Where the error stays above
# the paper's, the network is the likely reason: far smaller than the paper's 28M U-Net and
# trained on procedural shoes, not 327 scanned ones (its size and steps are printed above);
# `09_signal_noise` measures what an error of this size costs LFM-3D.

# %%
Markdown(sections.against_the_paper(out / "results.json", "02"))
