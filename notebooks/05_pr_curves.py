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
# # 05 · Match precision / recall — paper Fig. 4
#
# **What the paper does.** On rendered 90–120° Google Scanned Objects pairs, class-specific
# matchers (shoe with NOCS, camera with inverse depth) are compared at the level of single
# matches: SG-MegaDepth (the pretrained 2D matcher), SG-Finetuned (finetuned on renders),
# SG + NOCS/MDE (Eq. 2, no positional encoding) and LFM-3D (Eq. 3). A predicted match is kept
# when its confidence is at least $\tau$; sweeping $\tau$ over $[0, 1]$ traces a
# precision / recall curve. The paper claims that LFM-3D's largest gain is in **maximum
# recall** (+6.2 points over SG-Finetuned for shoes), that at SG-Finetuned's maximum recall
# (44.3 %) LFM-3D is 28.9 points more precise, that the positional encoding matters (LFM-3D
# above SG + MDE) and that finetuning on renders matters (everything above SG-MegaDepth).
#
# **What this notebook computes** (`lfm3d.statistics`). On the rendered held-out 90–120° test
# pairs, for each method, with $C_k(\tau)$ the correct and $N_k(\tau)$ the predicted matches of
# pair $k$ with confidence $\ge \tau$ (keypoints the ground truth marks as ignored left out) and
# $G_k$ its ground-truth matches, the pooled curve over the pairs, at
# $\tau \in \{0, 0.01, \dots, 1\}$:
#
# $$\mathrm{P}(\tau) = \frac{\sum_k C_k(\tau)}{\sum_k N_k(\tau)}, \qquad
#   \mathrm{R}(\tau) = \frac{\sum_k C_k(\tau)}{\sum_k G_k} .$$
#
# The two numbers of the paper's text, for a method against the reference $b$ (SG-Finetuned):
# the maximum recall $R^{\max} = \max_\tau \mathrm R(\tau)$, its gain $R^{\max} - R_b^{\max}$, and the
# precision at the reference's maximum recall, read at the highest recall both curves reach,
# $R^\ast = \min(R^{\max}, R_b^{\max})$ (the reference's maximum recall itself unless the
# method's curve stops short of it, so the number is defined for every method and cannot vanish
# by one match), interpolated as the best precision among the thresholds that still reach it,
#
# $$\mathrm P @ R^\ast = \max_{\tau:\ \mathrm R(\tau) \ge R^\ast} \mathrm P(\tau), \qquad
#   \text{gain} = \mathrm P @ R^\ast - \mathrm P_b @ R^\ast .$$
#
# Each comes with a 95% interval from a cluster bootstrap over object instances (the same
# resampled instances for the method and the reference). On shoes the LFM-3D trained and
# tested with the rendered NOCS is added: the upper bound of what the 3D input can give.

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
from lfm3d.experiments import rows, sections, tables

fig4 = tables.fig4_experiment(S, seed=seed)
plots.save_figure(plots.pr_curves_figure({split: r["curves"] for split, r in fig4.items()}), out / "fig4_pr_curves.png")

# %%
records = [rec for split, r in fig4.items() for rec in report.pr_records(r["rows"], "fig4", split, S.name, seed)]
report.update_results(out / "results.json", records)
table = "# Fig. 4: match precision / recall statistics\n\n" + "\n".join(
    f"## {split}\n\n" + tables.pr_markdown({split: r["rows"]}, rows.FIG4_SPLITS[split][0]) for split, r in fig4.items())
(out / "fig4.md").write_text(table)
display(Markdown(table))

# %% [markdown]
# ## Against the paper
#
# Read from the records above. The paper gives no intervals; here a gain holds only when its 95%
# interval, from the bootstrap over the test instances of one class, lies above 0, and for the
# release matchers trained at several seeds only when every seed agrees. The reference differs
# too: every finetuned matcher here (at every scale but `paper`) starts from the pretrained ALIKED LightGlue (a later matcher
# than SG-MegaDepth), so finetuning and the 3D term have a stronger 2D model to improve on.

# %%
Markdown(sections.against_the_paper(out / "results.json", "05"))
