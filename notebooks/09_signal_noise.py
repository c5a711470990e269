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
# # 09 · How good must the 3D signal be? — LFM-3D against NOCS noise (beyond the paper)
#
# The LFM-3D trained with the rendered NOCS (shoe) evaluated on the rendered 90–120° shoe test
# pairs with the rendered NOCS plus Gaussian noise of growing std (`signals.NoisyOracle`),
# without retraining; the x axis is the input's mean NOCS error in cm on the shoe test views.
# Marked on the same axis: that model fed the NOCS network of `02_nocs`, and the LFM-3D trained
# with the network's NOCS (the paper's recipe) fed the same. The finetuned 2D matcher (no
# signal) is the level LFM-3D must beat.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import plots, report
from lfm3d.experiments import tables

rows, baseline = tables.signal_noise_curve(S, seed=seed)
plots.save_figure(plots.noise_curve_figure(rows, baseline=baseline), out / "signal_noise.png")

# %%
table = tables.signal_noise_markdown(rows, baseline)
(out / "signal_noise.md").write_text(table)
print(table)
records = tables.signal_noise_records(rows, S.name, seed)
report.update_results(out / "results.json", records)
