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
# # 10 · Match your own photos
#
# Two pictures of an object, the pretrained 2D matcher beside LFM-3D on the same pair, with the
# 3D signal LFM-3D used. By default two real temple photographs 98° apart (offline); set
# `image0`, `image1` to your own, the object by a mask (`mask0/1`, non-zero = object) or a box
# (`box0/1` = x0, y0, x1, y1, turned into a mask by GrabCut), and the intrinsics (`K0/1`: 9
# numbers or a focal length in pixels) to also get the relative rotation. The same as
# `python -m lfm3d match IMAGE0 IMAGE1 --out matches.png ...`.

# %% tags=["parameters"]
scale = "release"   # "small": every model trained from scratch; "smoke": seconds
seed = 0
output_dir = "figures"   # relative paths are taken from the repository root
image0 = "data/templeSparseRing/templeSR0001.png"
image1 = "data/templeSparseRing/templeSR0004.png"
mask0 = None
mask1 = None
box0 = [120, 40, 560, 440]
box1 = [120, 40, 560, 440]
K0 = [1520.4, 0, 302.32, 0, 1525.9, 246.87, 0, 0, 1]   # the temple's calibration
K1 = [1520.4, 0, 302.32, 0, 1525.9, 246.87, 0, 0, 1]
model = "lfm3d-depth"
max_keypoints = 1024

# %%
from lfm3d.experiments.notebook import notebook_setup
S, out = notebook_setup(scale, output_dir, seed)
assert S.name == scale

# %%
from lfm3d import matching, plots
from lfm3d.experiments import photos
from lfm3d.experiments.cache import REPO_ROOT

# relative paths are taken from the repository root
(rgb0, m0, k0), (rgb1, m1, k1) = (matching.load_view(REPO_ROOT / image, mask and REPO_ROOT / mask, box, K)
                                  for image, mask, box, K in ((image0, mask0, box0, K0), (image1, mask1, box1, K1)))

# %% [markdown]
# ## The pretrained 2D matcher, then LFM-3D

# %%
for name in dict.fromkeys(("pretrained", model)):
    match, source = photos.photo_matcher(name, S)
    result = matching.match_images(rgb0, rgb1, match, mask0=m0, mask1=m1, K0=k0, K1=k1,
                                   max_keypoints=max_keypoints, source=source)
    print(f"{name}: {result['message']}")
    plots.save_figure(plots.photo_matches_figure(rgb0, rgb1, result, name), out / f"10_photos_{name}.png")
