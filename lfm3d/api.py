"""The library entry point: the photo models by name and one call that matches two photos.

    import lfm3d
    m = lfm3d.load_matcher("lfm3d-depth")      # pretrained | finetuned | lfm3d-depth | lfm3d-nocs
    out = lfm3d.match_images("a.jpg", "b.jpg", m, box0=(40, 30, 600, 420), box1=(10, 50, 580, 470),
                             K0=1500, K1=1500)
    out["matches"], out["R"], out["pose_warnings"]

Models are read from `experiments.models.models_dir()`: `LFM3D_MODELS`, else the checkout's
models/, else the copy `pip install .` puts under `<prefix>/share/lfm3d/models`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from . import geometry, matching

# The pose-trust rule (`pose_warnings`), measured on rendered shoe pairs with known poses
# (studies/pose_trust.py, docs/photos.md).
MIN_TRUSTED_INLIERS = 30      # fewer inliers than this: the pose is not to be trusted
MIN_INLIER_SPREAD = 0.15      # inliers' convex hull / all keypoints' hull, in the smaller of the two images
NEAR_IDENTITY_DEG = 20.0      # a rotation below this ...
MIN_NEAR_IDENTITY_RATIO = 0.5 # ... with fewer inliers among the matches than this


@dataclass(frozen=True)
class PhotoMatcher:
    """A photo model by name: `match(pair, feats0, feats1) -> (matches0, scores0)` (the callable
    `matching.match_images` takes) and the 3D signal `source` it was built with (None for a 2D
    matcher); calling it calls `match`."""
    name: str
    match: Callable
    source: Callable | None = None

    def __call__(self, pair: dict, feats0: dict, feats1: dict):
        return self.match(pair, feats0, feats1)


def load_matcher(name: str = "lfm3d-depth", scale: str = "release") -> PhotoMatcher:
    """The photo model `name` (`experiments.photos.MODELS`): at scale `release` the released
    models, at another scale that scale's, trained on first use. An unknown name: ValueError."""
    from .experiments import photos           # the experiment layer, imported only here
    match, source = photos.photo_matcher(name, scale)
    return PhotoMatcher(name, match, source)


def match_images(image0, image1, matcher: PhotoMatcher | Callable | str = "lfm3d-depth", *, mask0=None, mask1=None,
                 box0=None, box1=None, K0=None, K1=None, resize: int | None = None, max_keypoints: int = 1024,
                 **options) -> dict:
    """Match two photos: files or (H,W,3) uint8 arrays, with `matcher` (a `load_matcher` model,
    its name, or any `match(pair, feats0, feats1)` callable). The object of each from a mask
    ((H,W) array or PNG file) or a box (x0, y0, x1, y1) in pixels; intrinsics as a 3x3, 9 numbers
    or a focal length in pixels. Photos with a longer side over `matching.MATCH_LONGER_SIDE` are
    matched at that size unless `resize` says otherwise; keypoints come back in the photos' own
    pixels. `options` go to `matching.match_images` (extractor, source, pose_config).

    Returns `matching.match_images`' fields (keypoints0/1, matches (M,2), confidence (M,), R,
    t, inliers, num_inliers, message, ...) and `pose_warnings` (`pose_warnings`: why the pose is
    not to be trusted; empty when it is, or when there is no pose)."""
    loaded = [matching.load_photo(image, mask, box, K, resize, (f"mask{i}", f"box{i}", f"K{i}", "resize"))
              for i, (image, mask, box, K) in enumerate(((image0, mask0, box0, K0), (image1, mask1, box1, K1)))]
    return match_loaded(loaded, load_matcher(matcher) if isinstance(matcher, str) else matcher,
                        max_keypoints=max_keypoints, **options)


def match_loaded(loaded: list[tuple[np.ndarray, tuple]], matcher: Callable, **options) -> dict:
    """`match_images` on two photos and their `matching.view_to_match` views [(rgb, view)] * 2 (the CLI's inputs,
    checked before a model is loaded): `matching.match_images` on the views, its keypoints in the
    photos' pixels, and `pose_warnings`."""
    (rgb0, view0), (rgb1, view1) = loaded
    options.setdefault("source", getattr(matcher, "source", None))
    out = matching.match_images(view0[0], view1[0], matcher, mask0=view0[1], mask1=view1[1], K0=view0[2],
                                K1=view1[2], **options)
    out = matching.in_original_pixels(out, [rgb0.shape, rgb1.shape])
    out["pose_warnings"] = pose_warnings(out)
    return out


def hull_area(points: np.ndarray) -> float:
    """Area of the convex hull of `points` (N,2) (0 for fewer than 3 or collinear ones)."""
    import cv2
    points = np.asarray(points, np.float32).reshape(-1, 2)
    return 0.0 if len(points) < 3 else float(cv2.contourArea(cv2.convexHull(points)))


def inlier_spread(out: dict) -> float:
    """How widely the pose's inliers cover the matched object: the area of their convex hull over
    that of all keypoints of the image, the smaller of the two images' (0..1)."""
    pairs = out["matches"][np.asarray(out["inliers"], bool)]
    spreads = []
    for side in (0, 1):
        everything = hull_area(out[f"keypoints{side}"])
        spreads.append(hull_area(out[f"keypoints{side}"][pairs[:, side]]) / everything if everything > 0 else 0.0)
    return min(spreads)


def pose_warnings(out: dict) -> list[str]:
    """Why the relative pose of a `match_images` result is not to be trusted, one phrase each:
    too few inliers, inliers concentrated in a small part of the object, or a near-identity
    rotation backed by a low inlier ratio (at wide baselines most wrong estimates are
    near-identity ones). Empty when the pose passes, or when there is no pose."""
    if out.get("R") is None:
        return []
    reasons = []
    inliers, matched = int(out["num_inliers"]), max(1, len(out["matches"]))
    if inliers < MIN_TRUSTED_INLIERS:
        reasons.append(f"only {inliers} inliers (fewer than {MIN_TRUSTED_INLIERS})")
    spread = inlier_spread(out)
    if spread < MIN_INLIER_SPREAD:
        reasons.append(f"the inliers cover {100 * spread:.0f} % of the matched area (under "
                       f"{100 * MIN_INLIER_SPREAD:.0f} %)")
    rotation, ratio = geometry.rotation_error_deg(np.eye(3), out["R"]), inliers / matched
    if rotation < NEAR_IDENTITY_DEG and ratio < MIN_NEAR_IDENTITY_RATIO:
        reasons.append(f"a near-identity rotation ({rotation:.1f} deg) from {100 * ratio:.0f} % inliers among the "
                       f"matches (under {100 * MIN_NEAR_IDENTITY_RATIO:.0f} %)")
    return reasons
