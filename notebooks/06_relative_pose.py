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
# # 06 · Relative pose across wide baselines — paper Table 1, appendix Tables 2 and 3
#
# **What the paper does.** Matches are judged by the pose they give. On Objectron pairs whose
# optical axes are 90–120° apart, the essential matrix $E$ is estimated from the matches with the
# known intrinsics, the relative rotation $\hat R$ recovered from it, and its error to the ground
# truth $R$ measured by Rodrigues' formula; Table 1 reports the share of pairs within $N$ degrees:
#
# $$e_R = \arccos\frac{\mathrm{tr}(\hat R^\top R) - 1}{2}, \qquad
#   \mathrm{Acc@}N = \frac{100}{K}\sum_{k=1}^{K} [\, e_{R,k} < N^\circ ], \quad N \in \{5, 10, 15\}.$$
#
# Its claims: classical matching fails at this baseline; finetuning SuperGlue on renders
# beats SG-MegaDepth by a wide margin; the NOCS LFM-3D beats SG-Finetuned on shoes (+8.6 Acc@15)
# and NOCS + PnP; depth LFM-3D helps a little on cameras and, generic, on unseen classes.
#
# **The pose pipeline here** (`lfm3d.metrics.estimate_relative_pose`): pixels normalised by
# $K^{-1}$, OpenCV's USAC-MAGSAC essential matrix (inlier threshold 1 px at the mean focal
# length, confidence 0.99999, up to 10 000 iterations), `recoverPose`'s cheirality check over
# every returned solution. Fewer than 10 inliers, or inliers (nearly) collinear in either image,
# is a pose failure, which counts as $e_R = 180^\circ$ (as does a pair with no estimate), so a
# failure never makes an accuracy undefined. Pose AUC@5/10/20 (SuperGlue's convention, the
# area under the cumulative error curve) sits beside.
#
# **Intervals and paired differences** (`lfm3d.statistics`). Pairs of one object instance are
# not independent, so the 95% intervals come from a cluster bootstrap: each of the 1000
# resamples draws as many instances as there are, with replacement, and takes all their pairs
# (a real photograph pair is its own cluster); the interval is the 2.5–97.5 percentiles of the
# statistic. Two methods on the same pairs are compared by the paired difference, resampling
# the *same* clusters $b$ for both:
#
# $$\Delta = \mathrm{Acc}_A - \mathrm{Acc}_B, \qquad
#   \Delta^{*}_b = \mathrm{Acc}_A(\text{resample}_b) - \mathrm{Acc}_B(\text{resample}_b),$$
#
# and a claim "A beats B" holds here when the interval of $\Delta^{*}$ lies above 0.
#
# **What this notebook runs.** The classical and pretrained rows run on rendered held-out 90–120° pairs (shoe, camera, unseen categories) and on real photographs (the
# Middlebury temple, in the 90–120° band and easier bands): SIFT and ALIKED (standing in for
# SuperPoint) with mutual nearest neighbours and Lowe's ratio test, pretrained LightGlue
# (standing in for SG-MegaDepth), and NOCS + sparse / dense PnP with the rendered NOCS (an
# oracle upper bound) and, for shoes as in the paper, with the trained NOCS network of 02.
# Pose AUC@5/10/20 (SuperGlue's convention) and 95% intervals from a bootstrap over object
# instances (the cluster bootstrap; a real pair is its own cluster) sit beside. An upper-bound
# row, ALIKED with *all* its ground-truth matches, says whether this regime (image size,
# keypoints) can resolve a pose at all. Then the
# learned rows (pretrained 2D matcher, 2D finetuned, LFM-3D), LFM-3D minus the finetuned 2D
# matcher on the same pairs, Table 2 (NOCS filtering), Table 3 (per unseen class) and the
# learned generic models on the temple photographs.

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
from lfm3d.experiments import paper, rows, sections, tables

summaries = tables.first_results_table(S, out, seed=seed, network_nocs=True)

# %% [markdown]
# ## Rendered 90–120° pairs, beside the paper's Objectron numbers

# %%
records = report.summary_records(summaries["rendered"], "table1", S.name, seed)
report.update_results(out / "results.json", records)
display(Markdown(report.records_table(records, paper.ACC, ("shoe", "camera", "unseen"), paper.TABLE1, rows.PAPER_ROWS)))

# %%
display(Markdown((out / "table1_rendered.md").read_text()))

# %% [markdown]
# ## Temple photographs by optical-axis band

# %%
report.update_results(out / "results.json", report.summary_records(summaries["temple"], "temple", S.name, seed))
display(Markdown((out / "table1_temple.md").read_text()))

# %% [markdown]
# ## The learned rows of Table 1: pretrained 2D matcher, 2D finetuned, LFM-3D
#
# The 2D matcher before finetuning, finetuned class-specific and generic, LFM-3D
# class-specific with NOCS (shoe) or inverse depth (camera), generic with inverse depth, on the
# same rendered 90–120° test pairs (trained in `04_train_matchers`, or here on first use).
# Rows the project cannot produce are listed with why.

# %%
learned = tables.learned_tables(S, out, seed=seed)
records = report.summary_records(learned["table1"], "table1", S.name, seed)
report.update_results(out / "results.json", records + report.difference_records(learned["differences"], "table1",
                                                                                 S.name, seed))
display(Markdown(report.records_table(records, paper.ACC, ("shoe", "camera", "unseen"), paper.TABLE1, rows.LEARNED_PAPER_ROWS)))
for row, why in rows.UNAVAILABLE_ROWS.items():
    print(f"not produced: {row}: {why}")

# %% [markdown]
# ### Paired differences on the same pairs: LFM-3D minus the finetuned 2D matcher, the finetuned minus the pretrained one

# %%
display(Markdown((out / "table1_lfm3d_vs_2d.md").read_text()))

# %% [markdown]
# ## Table 2: NOCS filtering of the finetuned 2D matcher's matches (shoe)

# %%
records = report.summary_records(learned["table2"], "table2", S.name, seed)
report.update_results(out / "results.json", records)
display(Markdown(report.records_table(records, paper.ACC, ("shoe",), paper.TABLE2, rows.TABLE2_PAPER_ROWS)))
display(Markdown((out / "table2.md").read_text()))

# %% [markdown]
# ## Table 3: per unseen category

# %%
records = report.summary_records(learned["table3"], "table3", S.name, seed)
report.update_results(out / "results.json", records)
display(Markdown(report.records_table(records, paper.ACC, tuple(learned["table3"]), paper.TABLE3, rows.LEARNED_PAPER_ROWS)))

# %% [markdown]
# ## The learned generic models on the temple photographs

# %%
report.update_results(out / "results.json", report.summary_records(learned["temple"], "temple", S.name, seed))
display(Markdown((out / "table1_temple_learned.md").read_text()))

# %% [markdown]
# ## Acc@15 by the angle between the views (beyond the paper)
#
# Shoe pairs of the test instances, as many in each 30° band from 0 to 150° (5% co-visible
# pixels suffice; 150–180° pairs sharing that much are too rare to render): where 2D matching
# breaks, and how far the 3D signal (estimated or rendered NOCS) carries LFM-3D beyond it.

# %%
band_rows = tables.angle_band_experiment(S, seed=seed)
plots.save_figure(plots.angle_band_figure(band_rows), out / "angle_bands.png")
table = tables.angle_band_markdown(band_rows, S, seed)
(out / "angle_bands.md").write_text(table)
report.update_results(out / "results.json", [
    report.Record("angle_bands", r["method"], r["band"], "acc@15", r["Acc@15"], report.finite_or_none(r["Acc@15_lo"]),
                  report.finite_or_none(r["Acc@15_hi"]), S.name, seed) for r in band_rows])
display(Markdown(table))

# %% [markdown]
# ## Against the paper
#
# Read from the records above. A pose claim holds when the paired difference's interval lies
# above 0; the release shoe matchers must agree at every training seed. The upper-bound rows
# (all ground-truth matches, LFM-3D with the rendered NOCS) separate what this regime can resolve
# from what the estimated signals give: `09_signal_noise` shows how fast LFM-3D's gain falls with
# the NOCS error.

# %%
Markdown(sections.against_the_paper(out / "results.json", "06"))
