"""Match two photographs of an object (the library call behind `lfm3d match` and notebook
`10_your_photos`): features inside each object mask, a matcher, and with intrinsics the
relative pose.

    rgb0, rgb1 = read_image("a.jpg"), read_image("b.jpg")
    mask0, mask1 = mask_from_box(rgb0, (40, 30, 600, 420)), mask_from_box(rgb1, (10, 50, 580, 470))
    match = train.pair_matcher(model, source)            # or baselines via evaluation's callables
    out = match_images(rgb0, rgb1, match, mask0=mask0, mask1=mask1, K0=intrinsics(1500, rgb0.shape),
                       K1=intrinsics(1500, rgb1.shape), source=source)
    out["matches"], out["confidence"], out["R"], out["num_inliers"]

Inputs are checked first, each error one line naming the input (an unreadable image, a mask or
box that does not fit its image, an empty mask, bad intrinsics).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from . import features, geometry, metrics, realdata
from .metrics import PoseConfig


MIN_IMAGE_SIDE = 16          # smaller images hold no features worth matching
MATCH_LONGER_SIDE = 1024     # photos are matched at most this long (the models' regime), unless told
MAX_MATCH_PIXELS = 4_200_000 # above this (e.g. 2400 x 1800) matching needs many GB: refused


def read_image(path: str | Path) -> np.ndarray:
    """(H,W,3) uint8 RGB of a whole image file at least MIN_IMAGE_SIDE pixels a side (EXIF
    orientation applied), or ValueError naming it."""
    rgb = cv2.cvtColor(realdata.imread(path), cv2.COLOR_BGR2RGB)
    if min(rgb.shape[:2]) < MIN_IMAGE_SIDE:
        raise ValueError(f"image {path} is {rgb.shape[1]}x{rgb.shape[0]} pixels: at least {MIN_IMAGE_SIDE} a side "
                         "are needed")
    return rgb


def read_mask(path: str | Path, shape: tuple[int, ...], name: str = "mask") -> np.ndarray:
    """(H,W) bool of a mask image (non-zero = object) that must match the image `shape` and
    hold some object, or ValueError naming it."""
    mask = realdata.imread(path, cv2.IMREAD_GRAYSCALE, name)
    return check_mask(mask > 0, shape, f"{name} {path}")


def check_image(rgb: np.ndarray, name: str = "image") -> np.ndarray:
    """`rgb` as an (H,W,3) uint8 array, or ValueError naming it."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{name} must be (H,W,3) uint8, got {rgb.dtype} {rgb.shape}")
    return rgb


def check_mask(mask: np.ndarray, shape: tuple[int, ...], name: str = "mask") -> np.ndarray:
    """`mask` as (H,W) bool of the image's size with at least one object pixel."""
    mask = np.asarray(mask)
    if mask.shape != tuple(shape[:2]):
        raise ValueError(f"{name} is {mask.shape[1::-1] if mask.ndim >= 2 else mask.shape} (width, height), "
                         f"its image {tuple(shape[1::-1])}: they must be the same size")
    if not mask.any():
        raise ValueError(f"{name} is empty: no object pixel")
    return mask.astype(bool)


def check_box(box, shape: tuple[int, ...], name: str = "box") -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) of a box inside an image of `shape` (H,W,...), else ValueError naming it."""
    h, w = shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box)
    if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
        raise ValueError(f"{name} {tuple(box)} does not fit the image ({w} x {h}): need 0 <= x0 < x1 <= width, "
                         "0 <= y0 < y1 <= height")
    return x0, y0, x1, y1


def mask_from_box(rgb: np.ndarray, box: tuple[float, float, float, float], iterations: int = 5,
                  name: str = "box") -> np.ndarray:
    """An object mask (H,W) bool from a box (x0, y0, x1, y1) in pixels by OpenCV's GrabCut
    (the box's outside is background); the whole box if GrabCut finds nothing in it."""
    h, w = rgb.shape[:2]
    x0, y0, x1, y1 = check_box(box, rgb.shape, name)
    rect = (int(x0), int(y0), max(1, int(round(x1 - x0))), max(1, int(round(y1 - y0))))
    mask = np.zeros((h, w), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR), mask, rect, bgd, fgd, iterations,
                    cv2.GC_INIT_WITH_RECT)
    except cv2.error:       # too little outside the box to learn the background from
        mask[:] = cv2.GC_BGD
    out = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    if not out.any():
        out[rect[1]:rect[1] + rect[3], rect[0]:rect[0] + rect[2]] = True
    return out


def intrinsics(values, shape: tuple[int, ...], name: str = "K") -> np.ndarray:
    """K (3,3) from 9 numbers (row-major) or one focal length in pixels (principal point at the
    image centre) for an image of `shape` (H,W,...), plausible for it (`realdata.check_fits`);
    ValueError naming `name` otherwise."""
    v = np.asarray(values, np.float64).ravel()
    if v.size == 1:
        h, w = shape[:2]
        v = np.array([v[0], 0, (w - 1) / 2, 0, v[0], (h - 1) / 2, 0, 0, 1])
    if v.size != 9:
        raise ValueError(f"{name} needs 9 numbers (row-major 3x3) or one focal length in pixels, got {v.size}")
    return realdata.check_fits(metrics.check_intrinsics(v.reshape(3, 3), name), shape, name)


def load_view(image: str | Path | np.ndarray, mask: str | Path | np.ndarray | None = None, box=None, K=None,
              resize: int | None = None, names: tuple[str, ...] = ("mask", "box", "K", "resize")) -> tuple:
    """(rgb, mask or None, K or None) of one photo (a file, or an (H,W,3) uint8 array), to match
    (`view_to_match`)."""
    return load_photo(image, mask, box, K, resize, names)[1]


def load_photo(image: str | Path | np.ndarray, mask: str | Path | np.ndarray | None = None, box=None, K=None,
               resize: int | None = None, names: tuple[str, ...] = ("mask", "box", "K", "resize")) -> tuple:
    """(photo (H,W,3) uint8, its `load_view` view) of a file or an array."""
    path = None if isinstance(image, np.ndarray) else image
    rgb = check_image(image) if path is None else read_image(path)
    return rgb, view_to_match(rgb, mask, box, K, resize, names, path)


def view_to_match(rgb: np.ndarray, mask: str | Path | np.ndarray | None = None, box=None, K=None,
                  resize: int | None = None, names: tuple[str, ...] = ("mask", "box", "K", "resize"),
                  image: str | Path | None = None) -> tuple:
    """(rgb, mask or None, K or None) of the photo `rgb` (H,W,3) (read from the file `image`, if
    any) at the `matching_side` of `resize` (`resize_view`): the object from a mask (a file, or an
    (H,W) array) or a box (GrabCut on the resized view), not both; K from 9 numbers, a 3x3 or a
    focal length. `names` are the inputs' names in the errors (e.g. the CLI's "--mask0")."""
    if mask is not None and box is not None:
        raise ValueError(f"give {names[0]} or {names[1]}, not both")
    K = None if K is None else intrinsics(K, rgb.shape, names[2])
    side = matching_side(rgb.shape, resize, names[3])
    m = None
    if isinstance(mask, np.ndarray):
        m = check_mask(mask, rgb.shape, names[0])
    elif mask:
        try:
            m = read_mask(mask, rgb.shape, names[0])
        except ValueError as e:
            raise ValueError(f"{e} (the image is turned by its EXIF orientation, the mask must be turned too)"
                             if "same size" in str(e) and image and realdata.exif_rotated(image) else str(e)) from None
    view = (rgb, m, K) if side is None else resize_view(rgb, m, K, side)
    if box is not None:
        scale = np.tile(np.array(view[0].shape[1::-1], np.float64) / rgb.shape[1::-1], 2)   # (sx, sy, sx, sy)
        view = (view[0], mask_from_box(view[0], np.array(check_box(box, rgb.shape, names[1])) * scale,
                                       name=names[1]), view[2])
    return view


def in_original_pixels(out: dict, shapes: list[tuple[int, ...]]) -> dict:
    """`match_images`' result on resized views with its keypoints and image sizes in the pixels
    of the images of `shapes` ((H,W,...) each; pixel centres at integers, as `resize_view`);
    signal maps stay at the matched size."""
    out = dict(out)
    for i, shape in enumerate(shapes):
        scale = np.asarray(out[f"image_size{i}"], np.float64) / shape[1::-1]     # (sx, sy)
        out[f"keypoints{i}"] = ((out[f"keypoints{i}"] + 0.5) / scale - 0.5).astype(out[f"keypoints{i}"].dtype)
        out[f"image_size{i}"] = np.array(shape[1::-1])
    return out


def matching_side(shape: tuple[int, ...], resize: int | None = None, name: str = "resize") -> int | None:
    """The longer side (pixels) to match an image of `shape` (H,W,...) at: `resize` when given,
    else MATCH_LONGER_SIDE for a longer image; None to match it as it is. ValueError naming
    `name` for a side under MIN_IMAGE_SIDE or one giving more than MAX_MATCH_PIXELS."""
    h, w = shape[:2]
    if resize is None:
        return MATCH_LONGER_SIDE if max(h, w) > MATCH_LONGER_SIDE else None
    if resize < MIN_IMAGE_SIDE:
        raise ValueError(f"{name} must be at least {MIN_IMAGE_SIDE} pixels, got {resize}")
    pixels = resize * resize * min(h, w) / max(h, w)
    if pixels > MAX_MATCH_PIXELS:
        raise ValueError(f"{name} {resize} makes the {w}x{h} image {pixels / 1e6:.1f} megapixels; at most "
                         f"{MAX_MATCH_PIXELS / 1e6:.1f} are matched (more needs many GB of memory)")
    return resize


def resize_view(rgb: np.ndarray, mask: np.ndarray | None, K: np.ndarray | None, longer_side: int
                ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The view scaled so that its longer side is `longer_side` pixels, the mask (nearest) and
    the intrinsics with it (pixel centres at integer coordinates, as OpenCV)."""
    matching_side(rgb.shape, longer_side)
    h, w = rgb.shape[:2]
    s = longer_side / max(h, w)
    size = (max(1, int(round(w * s))), max(1, int(round(h * s))))
    out = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    m = None if mask is None else cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    if K is not None:
        sx, sy = size[0] / w, size[1] / h
        A = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
        K = A @ K
    return out, m, K


def match_images(image0: np.ndarray, image1: np.ndarray, match: Callable, *, mask0: np.ndarray | None = None,
                 mask1: np.ndarray | None = None, K0: np.ndarray | None = None, K1: np.ndarray | None = None,
                 extractor: str = "aliked", max_keypoints: int = 1024, source=None,
                 pose_config: PoseConfig = PoseConfig()) -> dict:
    """Match two views (H,W,3) uint8 with `match(pair, feats0, feats1) -> (matches0, scores0)`
    (e.g. `train.pair_matcher(model, source)`), features of `extractor` inside the masks (the
    whole image without one). `source` (the 3D signal source of `lfm3d.signals` the matcher was
    built with; pass both the same `signals.memoized_source` to evaluate it once a view) gives
    the maps returned for display.

    Returns the field's names: keypoints0 (N0,2), keypoints1 (N1,2), matches0 (N0,) (-1
    unmatched), matching_scores0 (N0,), matches (M,2) index pairs, confidence (M,),
    image_size0/1 (width, height), signal0/1 ((H,W,V) with NaN off the valid pixels, or None),
    and with both intrinsics R (3,3) and t (3,) (cam1_from_cam0, t a unit direction), inliers
    (M,) bool, num_inliers; R and t are None when no pose is found, and `message` says why."""
    views = []
    for i, (rgb, mask) in enumerate(((image0, mask0), (image1, mask1))):
        rgb = check_image(rgb, f"image{i}")
        views.append((rgb, None if mask is None else check_mask(mask, rgb.shape, f"mask{i}")))
    (rgb0, m0), (rgb1, m1) = views
    pair = {"rgb0": rgb0, "rgb1": rgb1, "mask0": m0, "mask1": m1}
    out: dict = {"image_size0": np.array(rgb0.shape[1::-1]), "image_size1": np.array(rgb1.shape[1::-1]),
                 "signal0": None, "signal1": None}
    if source is not None:
        maps = [source({"rgb": rgb, "mask": m}) for rgb, m in views]
        for i, (values, valid) in enumerate(maps):
            out[f"signal{i}"] = np.where(valid[..., None], values, np.nan)
    f0, f1 = (features.extract(rgb, m, extractor, max_keypoints) for rgb, m in views)
    matches0, scores0 = match(pair, f0, f1)
    matches0, scores0 = np.asarray(matches0, np.int64), np.asarray(scores0, np.float32)
    ok = np.flatnonzero(matches0 >= 0)
    out.update(keypoints0=f0["keypoints"], keypoints1=f1["keypoints"], matches0=matches0, matching_scores0=scores0,
               matches=np.stack([ok, matches0[ok]], 1).reshape(-1, 2), confidence=scores0[ok],
               R=None, t=None, inliers=None, num_inliers=0, message=f"{len(ok)} matches")
    if K0 is None or K1 is None:
        out["message"] += "; no intrinsics given: matches only"
        return out
    if len(ok) < pose_config.min_inliers:                      # no pose could be trusted
        out["message"] += f"; fewer than {pose_config.min_inliers}: no relative pose"
        return out
    shift = np.linalg.norm(f0["keypoints"][ok] - f1["keypoints"][matches0[ok]], axis=1)
    if np.median(shift) < 0.5:
        out["message"] += ("; no relative pose: the matched points do not move between the images (the same view "
                           "twice?), a zero baseline has no translation direction")
        return out
    est = metrics.estimate_relative_pose(f0["keypoints"][ok], f1["keypoints"][matches0[ok]], K0, K1, pose_config)
    if est is None:
        out["message"] += (f"; no relative pose: fewer than {pose_config.min_inliers} well-spread inliers "
                           "agree on one")
        return out
    R, t, inliers = est
    out.update(R=R, t=t, inliers=inliers, num_inliers=int(inliers.sum()),
               message=out["message"] + f"; relative pose from {int(inliers.sum())} inliers, rotation "
               f"{geometry.rotation_error_deg(np.eye(3), R):.1f} deg")
    return out


