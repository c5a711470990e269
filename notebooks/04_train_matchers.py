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
# # 04 · Training the matchers — Eq. 1–3, stage 1 and stage 2 (paper Sec. 3.2, 4.3)
#
# **What the paper does.** LFM-3D is SuperGlue with a 3D term in its keypoint encoder. A local
# feature $i$ has its position and confidence $\mathbf p_i = (x, y, c)_i$, its descriptor
# $\mathbf d_i \in \mathbb R^D$ and the 3D signal $\mathbf n_i \in \mathbb R^V$ looked up bilinearly in
# the dense map at the keypoint (NOCS, $V = 3$; inverse depth, $V = 1$). SuperGlue's encoder
# (Eq. 1), the naive 3D extension (Eq. 2, "SG + NOCS/MDE") and LFM-3D (Eq. 3) are
#
# $$\mathbf x_i = \mathbf d_i + \mathrm{MLP}_{2D}(\mathbf p_i), \qquad
#   \mathbf x'_i = \mathbf x_i + \mathrm{MLP}_{3D}(\mathbf n_i), \qquad
#   \hat{\mathbf x}_i = \mathbf x_i + \mathrm{MLP}_{3D}(\mathrm{PE}(\mathbf n_i)),$$
#
# with the NeRF positional encoding of 10 frequencies, applied to each of the $V$ channels
# (`matcher.positional_encoding`; the input is kept beside its sines and cosines, so
# $\mathrm{PE}(\mathbf n) \in \mathbb R^{21V}$):
#
# $$\mathrm{PE}(\mathbf n) = \big(\mathbf n,\ \sin(2^0\pi \mathbf n), \cos(2^0\pi \mathbf n),\ \dots,\
#   \sin(2^{9}\pi \mathbf n), \cos(2^{9}\pi \mathbf n)\big),$$
#
# and $\mathrm{MLP}_{3D}$ of widths $[64, 64, 128, 128, D]$. The sum (not a concatenation) lets a
# 2D matcher pretrained without any 3D data start the 3D model. **Multi-stage training:** stage
# 1 trains $\mathrm{MLP}_{2D}$ and the GNN on homographies and MegaDepth; stage 2 adds
# $\mathrm{MLP}_{3D}$ and finetunes every layer jointly on object renders with the (frozen) 3D
# estimator's signal. Both stages minimise the negative log-likelihood of the ground-truth
# partial assignment $\mathcal M$ (matches) with the unmatched keypoints $\mathcal I, \mathcal J$ of
# each image sent to the dustbin ($m{+}1$, $n{+}1$) of the log-assignment $\log P$
# (`train.assignment_nll`; the two terms averaged separately and weighted equally, as
# glue-factory does):
#
# $$\mathcal L = -\frac{1}{2|\mathcal M|} \sum_{(i,j) \in \mathcal M} \log P_{ij}
#   - \frac{1}{2(|\mathcal I| + |\mathcal J|)} \Big( \sum_{i \in \mathcal I} \log P_{i,n+1}
#   + \sum_{j \in \mathcal J} \log P_{m+1,j} \Big).$$
#
# **What this project does** (`lfm3d.matcher`). Two backbones share the 3D branch. `superglue`
# (written here, the paper's): $\mathrm{MLP}_{2D}$, self/cross attention, and $P$ from
# log-space Sinkhorn with a learned dustbin score. `lightglue` (the default at every scale but
# `paper`): the pretrained ALIKED LightGlue is stage 1 (no stage-1 training here); it encodes
# positions by rotary embeddings inside attention, so there is no $\mathrm{MLP}_{2D}$ and the 3D
# term is added to the projected descriptor, and $P$ is LightGlue's double softmax of the
# similarity $S_{ij}$ times the matchabilities $\sigma_i, \sigma_j$:
#
# $$\log P_{ij} = \log\mathrm{softmax}_j(S_{ij}) + \log\mathrm{softmax}_i(S_{ij}) + \log\sigma_i + \log\sigma_j,
#   \qquad \log P_{i,n+1} = \log(1 - \sigma_i).$$
#
# With `signal_gate` (the default) the 3D term is bounded and starts at zero, so stage 2 begins
# exactly at the 2D matcher: $\hat{\mathbf x}_i = \mathbf x_i + \mathbf g \odot
# \mathrm{LayerNorm}(\mathrm{MLP}_{3D}(\mathrm{PE}(\mathbf n_i)))$ with a per-channel gate $\mathbf g$
# initialised to 0 (without it, $\mathrm{MLP}_{3D}$'s last layer is zero-initialised). Stage 2
# finetunes per variant: 2D finetuned (class-specific, generic), +3D without PE (Eq. 2) and
# LFM-3D (Eq. 3) with NOCS for shoes and inverse depth for cameras, generic LFM-3D with depth.
#
# At scale `release` every variant is a committed release matcher (`make train`, `models/`; the
# shoe headline rows at two training seeds): their stored curves are drawn and they are
# retrained only with `retrain = True`. At `small` the variants are trained here on first use
# and cached under `runs/<scale>/matcher/` (`release.matcher_histories`).

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
retrain = False     # train the release matchers here and write them to models/ (`make train` does it; hours on 2 cores)
output_dir = "figures"   # relative paths are taken from the repository root

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from IPython.display import Markdown, display

from lfm3d import plots
from lfm3d.experiments import release

histories, sources = release.matcher_histories(S, retrain=retrain)
print("\n".join(sources))

# %% [markdown]
# ## Loss and validation curves
#
# Validation, for every stage-2 matcher: 90–120° pairs of held-out training-range instances
# (`TrainScale.val_instances`; never a test pair, never a test instance).

# %%
plots.save_figure(plots.training_curves_figure(histories, smooth=10), out / "training_curves.png")
table = release.training_summary(histories)
(out / "training_summary.md").write_text(table)
display(Markdown(table))
