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
# **Why.** The paper notes that "the model can be sensitive to the choice of 3D signal" (NOCS
# helps shoes far more than depth helps cameras) and that pose from NOCS + PnP is "highly
# sensitive to the quality of the predicted NOCS map", but it does not measure how LFM-3D's gain
# falls as the signal degrades. This notebook does, on the shoe.
#
# **The noise model** (`signals.NoisyOracle`). The LFM-3D trained with the rendered NOCS is fed
# the rendered NOCS $\mathbf n_i$ of every object pixel plus independent Gaussian noise of std
# $\sigma$ (NOCS units, the unit cube; the noise is a fixed function of the seed and the image,
# so the same view always gets the same noise), without retraining:
#
# $$\tilde{\mathbf n}_i = \mathbf n_i + \boldsymbol\epsilon_i, \qquad \boldsymbol\epsilon_i \sim
#   \mathcal N(\mathbf 0, \sigma^2 I_3), \qquad
#   \mathbb E\,\lVert\boldsymbol\epsilon_i\rVert_2 \approx 1.6\,\sigma \ (\times 30\ \text{cm}).$$
#
# The x axis is not $\sigma$ but the input's measured mean NOCS error in cm on the shoe test
# views (the metric of `02_nocs`), so the NOCS network of `02_nocs` can be marked on the same
# axis: that model fed the network's NOCS, and the LFM-3D trained with the network's NOCS (the
# paper's recipe) fed the same. The finetuned 2D matcher (no signal) is the level LFM-3D must
# beat. Match precision / recall are pooled as in `05_pr_curves`, Acc@N as in `06_relative_pose`.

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

from lfm3d import plots, report
from lfm3d.experiments import sections, tables

rows, baseline = tables.signal_noise_curve(S, seed=seed)
plots.save_figure(plots.noise_curve_figure(rows, baseline=baseline), out / "signal_noise.png")

# %%
table = tables.signal_noise_markdown(rows, baseline)
(out / "signal_noise.md").write_text(table)
records = tables.signal_noise_records(rows, S.name, seed)
report.update_results(out / "results.json", records)
display(Markdown(table))

# %% [markdown]
# ## Against the paper
#
# Read from the records above: the match precision of the rendered-NOCS LFM-3D as its input's
# error grows, and where the NOCS network of `02_nocs` puts it on that curve.

# %%
Markdown(sections.against_the_paper(out / "results.json", "09"))
