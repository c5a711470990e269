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
# # 01 · Data — procedural objects and wide-baseline rendered pairs (paper Sec. 4, "Google Scanned Objects")
#
# The paper renders pairs of Google Scanned Objects models "with random poses, image dimensions,
# aspect ratios, focal lengths, and crops", each frame with its camera matrices and depth, and
# evaluates on pairs whose optical axes are 90–120° apart. GSO cannot be downloaded here, so the
# objects are procedural textured categories in a canonical frame (`lfm3d.shapes`); the pairs come
# from `lfm3d.data` (pyrender offscreen, exact depth, mask and float NOCS; co-visibility checked
# with depth). This notebook shows a gallery of instances, one evaluation pair with its ground
# truth, and the distribution of pair angles of the training and evaluation sets.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root
gallery_instances = 6

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import data, plots, shapes
from lfm3d.experiments import datasets
from lfm3d.experiments.cache import runs_root

print("seen (training) categories:", shapes.SEEN_CATEGORIES)
print("unseen categories:", shapes.UNSEEN_CATEGORIES)
print(S.data)

# %% [markdown]
# ## Gallery: instances per category (one canonical viewpoint, front-left-above)

# %%
n_shown = min(gallery_instances, S.data.train_instances + S.data.test_instances)  # instances the datasets use
views = data.gallery_views(shapes.CATEGORIES, range(n_shown), image_size=128)
plots.save_figure(plots.gallery_figure(views), out / "01_gallery.png")

# %% [markdown]
# ## One evaluation pair (held-out instance, 90–120°): rgb, depth, mask and NOCS

# %%
test = datasets.ensure_pairs(S, "test", shapes.SEEN_CATEGORIES)
train = datasets.ensure_pairs(S, "train", shapes.SEEN_CATEGORIES)
pair = test[seed % len(test)]
plots.save_figure(plots.pair_figure(pair), out / "01_pair.png")

# %% [markdown]
# ## Pair angles of the generated sets

# %%
angles = {"train": train.column("angle"), "test": test.column("angle")}
bands = {"train": S.data.train_angle, "test": S.data.test_angle}
for name, a in angles.items():
    lo, hi = bands[name]
    assert ((a >= lo) & (a <= hi)).all(), f"{name} pairs outside their band"
    root = (train if name == "train" else test).root
    print(f"{name}: {len(a)} pairs, angle {a.min():.1f}-{a.max():.1f} deg (band {lo}-{hi}), in runs/{root.relative_to(runs_root())}")
plots.save_figure(plots.angle_histogram(angles, bands), out / "01_pair_angles.png")
