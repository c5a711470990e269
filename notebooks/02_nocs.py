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
# The paper trains a 28M-parameter U-Net on 327 Google Scanned Objects shoes (500 renders each)
# to regress normalized object coordinates per pixel from a tight crop around the object mask,
# and reports a **1.4 cm** error on unseen shoes (objects of ~30 cm). Here the same network idea
# (`lfm3d.signals`, `UNet`) is trained on our procedural *shoe* renders, at the width of the
# chosen scale, and evaluated on held-out shoe instances against the trivial baseline that
# predicts the mean training NOCS everywhere. The mask is the rendered one (the paper uses an
# off-the-shelf instance segmenter).

# %% tags=["parameters"]
scale = "small"
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root
category = "shoe"

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
import json

from lfm3d import plots, report, signalnet, signals
from lfm3d.experiments import datasets, estimators

source = estimators.ensure_nocs_net(S, category)
log = estimators.network_artefact(S, "nocs", [category]).folder / "train.json"
print("network:", source.net.cfg, f"{signalnet.count_parameters(source.net) / 1e6:.2f}M parameters")
print("training:", json.loads(log.read_text()))

# %% [markdown]
# ## NOCS error in cm (30 cm objects)

# %%
rows = estimators.evaluate_nocs(S, category, source)
table = estimators.metrics_markdown(rows, {"nocs_cm": "NOCS error (cm)", "pixels": "pixels"})
table += f"\nPaper (28M U-Net, GSO shoes, unseen models): 1.4 cm. Scale `{S.name}`: procedural {category} renders.\n"
(out / f"02_nocs_error_{S.name}.md").write_text(table)
print(table)
report.update_results(out / "results.json", [
    report.Record("nocs", name, "synthetic", "nocs_cm", m["nocs_cm"], None, None, S.name, seed)
    for name, m in rows.items()])

# %% [markdown]
# ## Input / mask / predicted NOCS / error (like Fig. 3)

# %%
views = datasets.split_views(S, "test", [category], 6, seed)
examples = [signals.example_maps(source, v, "nocs") for v in views]
fig = plots.signal_examples_figure(
    examples, [("rgb", "input"), ("mask", "mask"), ("pred", "predicted NOCS"), ("gt", "rendered NOCS"),
               ("error", "error")], error_label="NOCS error (cm)")
plots.save_figure(fig, out / f"02_nocs_examples_{S.name}.png")
