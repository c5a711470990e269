"""3D signal sources (paper Sec. 3.2 and 4.2): a view -> dense per-pixel 3D signal + validity.

Every source is called the same way, `source(view) -> (signal (H,W,V) float32, valid (H,W) bool)`,
where `view` is a dict (or an object with attributes) holding `rgb (H,W,3) uint8`, optionally
`mask (H,W) bool`, and for the oracles the rendered `nocs (H,W,3)` / `depth (H,W)` maps (the
pair-dict convention without the 0/1 suffix; `featurepairs.pair_views(pair)` splits a pair). Outside `valid`
the signal is 0 (never NaN, so bilinear sampling at keypoints near the silhouette stays finite).

Sources (`source.signal` is "nocs", V=3, or "inverse_depth", V=1):
- `Oracle(signal)`: exactly the renderer's maps; inverse depth is 1/depth on the mask.
- `NoisyOracle(signal, sigma, outlier_fraction, seed)`: the oracle + N(0, sigma^2) on every
  valid value + a fraction of valid pixels replaced by uniform outliers (NOCS: U[0,1]^3; inverse
  depth: U[min, max] of that view's values). Deterministic per view (seeded by seed + image).
- `NetworkSource(net, signal, image_size)`: a U-Net (lfm3d.signalnet) on a tight square crop
  around the mask, resized to `image_size` (with `mask_input`, the background outside the given
  mask greyed out first), its output pasted back at the input resolution: a class-specific NOCS
  regressor or a class-agnostic inverse-depth net (up to scale and shift).
  `lfm3d.experiments.estimators` trains and caches them for the experiments.
- `ExternalDepth(fn)`: any callable `fn(rgb (H,W,3) uint8) -> inverse depth (h,w)` at any
  resolution, resampled to the image size. To use DPT/MiDaS weights from disk, wrap the model:

      model = torch.hub.load("/path/to/MiDaS", "DPT_Large", source="local", pretrained=False)
      model.load_state_dict(torch.load("/path/to/dpt_large.pt", map_location="cpu"))
      def dpt(rgb):  # resize to 384, normalize as MiDaS does, return the raw inverse depth
          x = torch.from_numpy(cv2.resize(rgb, (384, 384))).permute(2, 0, 1)[None] / 255.0
          return model((x - 0.5) / 0.5)[0].detach().numpy()
      source = ExternalDepth(dpt)

  Nothing is downloaded: the user supplies the code and the weights.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import cv2
import numpy as np
import torch
from scipy.ndimage import distance_transform_edt

from .signalnet import UNet, align_scale_shift, network_input

NOCS_EXTENT_CM = 30.0  # objects are normalized to a 30 cm longest side (shapes.EXTENT)
SIGNAL_DIMS = {"nocs": 3, "inverse_depth": 1}


# ----------------------------------------------------------------------------- views


def _field(view: Any, name: str):
    if isinstance(view, dict):
        return view.get(name)
    return getattr(view, name, None)


def check_image(rgb: Any, mask: Any = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Validate a view's image (H,W,3) uint8 and optional mask (H,W) bool; clear errors otherwise."""
    if not isinstance(rgb, np.ndarray):
        raise TypeError(f"image must be a numpy array (H,W,3) uint8, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise TypeError(f"image must be uint8 (H,W,3), got dtype {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise ValueError(f"image must have shape (H,W,3) with H,W >= 8, got {rgb.shape}")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != bool:
            raise TypeError(f"mask must be bool (H,W), got dtype {mask.dtype}")
        if mask.shape != rgb.shape[:2]:
            raise ValueError(f"mask shape {mask.shape} does not match image shape {rgb.shape[:2]}")
    return rgb, mask


def oracle_map(view: Any, signal: str) -> tuple[np.ndarray, np.ndarray]:
    """The rendered signal of a view: NOCS (H,W,3) or inverse depth 1/depth (H,W,1), valid where
    the mask is set and the rendered value is finite (and depth > 0)."""
    rgb, mask = check_image(_field(view, "rgb"), _field(view, "mask"))
    H, W = rgb.shape[:2]
    if signal == "nocs":
        nocs = _field(view, "nocs")
        if nocs is None or np.shape(nocs) != (H, W, 3):
            raise ValueError(f"oracle NOCS needs a rendered nocs map (H,W,3)=({H},{W},3), got "
                             f"{None if nocs is None else np.shape(nocs)}")
        nocs = np.asarray(nocs, np.float32)
        valid = np.isfinite(nocs).all(-1)
        values = nocs
    elif signal == "inverse_depth":
        depth = _field(view, "depth")
        if depth is None or np.shape(depth) != (H, W):
            raise ValueError(f"oracle inverse depth needs a rendered depth map (H,W)=({H},{W}), got "
                             f"{None if depth is None else np.shape(depth)}")
        depth = np.asarray(depth, np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        values = np.zeros((H, W, 1), np.float32)
        values[valid, 0] = 1.0 / depth[valid]
    else:
        raise ValueError(f"unknown signal {signal!r}; choose one of {sorted(SIGNAL_DIMS)}")
    if mask is not None:
        valid &= mask
    out = np.where(valid[..., None], values, 0).astype(np.float32)
    return out, valid


# ----------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class Oracle:
    """The rendered maps themselves (upper bound for every estimator)."""

    signal: str = "nocs"

    def __call__(self, view) -> tuple[np.ndarray, np.ndarray]:
        return oracle_map(view, self.signal)


@dataclass(frozen=True)
class NoisyOracle:
    """Oracle + Gaussian noise of std `sigma` (signal units: NOCS in [0,1], inverse depth in
    1/m) on every valid value, then `outlier_fraction` of the valid pixels replaced by uniform
    outliers. The noise is a fixed function of (seed, image bytes): same view, same noise."""

    signal: str = "nocs"
    sigma: float = 0.0
    outlier_fraction: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.sigma < 0 or not 0 <= self.outlier_fraction <= 1:
            raise ValueError(f"need sigma >= 0 and 0 <= outlier_fraction <= 1, got "
                             f"{self.sigma}, {self.outlier_fraction}")

    def __call__(self, view) -> tuple[np.ndarray, np.ndarray]:
        clean, valid = oracle_map(view, self.signal)
        rng = np.random.default_rng([self.seed, zlib.crc32(np.ascontiguousarray(_field(view, "rgb")).tobytes())])
        values = clean[valid]                                   # (N, V)
        noisy = values + rng.normal(0.0, self.sigma, values.shape).astype(np.float32)
        n_out = int(round(self.outlier_fraction * len(values)))
        if n_out:
            idx = rng.choice(len(values), n_out, replace=False)
            lo, hi = (0.0, 1.0) if self.signal == "nocs" else (values.min(), values.max())
            noisy[idx] = rng.uniform(lo, hi, (n_out, values.shape[1]))
        out = np.zeros_like(clean)
        out[valid] = noisy
        return out, valid


@dataclass(frozen=True)
class ExternalDepth:
    """Slot for any monocular depth model: `fn(rgb (H,W,3) uint8) -> inverse depth (h,w)` or
    (h,w,1), any resolution, resampled bilinearly to (H,W). Valid where the mask is set (all
    pixels without a mask) and the output is finite."""

    fn: Callable[[np.ndarray], Any]
    signal: str = "inverse_depth"

    def __call__(self, view) -> tuple[np.ndarray, np.ndarray]:
        rgb, mask = check_image(_field(view, "rgb"), _field(view, "mask"))
        H, W = rgb.shape[:2]
        out = self.fn(rgb)
        if isinstance(out, torch.Tensor):
            out = out.detach().cpu().numpy()
        out = np.asarray(out, np.float32).squeeze()
        if out.ndim != 2:
            raise ValueError(f"external depth model must return an (h,w) inverse depth map, got shape {out.shape}")
        out = cv2.resize(out, (W, H), interpolation=cv2.INTER_LINEAR)
        valid = np.isfinite(out) if mask is None else (mask & np.isfinite(out))
        return np.where(valid, out, 0).astype(np.float32)[..., None], valid


# ----------------------------------------------------------------------------- crops


def square_box(mask: np.ndarray | None, shape: tuple[int, int], margin: float = 0.05) -> tuple[float, float, float]:
    """Tight square box (x0, y0, side) in continuous pixel coordinates (pixel i spans [i, i+1))
    around the mask's bounding box, enlarged by `margin`; the whole image's square without mask."""
    H, W = shape
    if mask is None:
        x_lo, x_hi, y_lo, y_hi, margin = 0, W, 0, H, 0.0
    else:
        ys, xs = np.nonzero(mask)
        x_lo, x_hi, y_lo, y_hi = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x_hi - x_lo, y_hi - y_lo) * (1 + margin)
    return (x_lo + x_hi - side) / 2, (y_lo + y_hi - side) / 2, side


def crop_affine(box: tuple[float, float, float], size: int) -> np.ndarray:
    """(2,3) affine from image pixel indices to crop pixel indices (centre convention of OpenCV):
    crop pixel u covers image [x0 + u*side/size, x0 + (u+1)*side/size)."""
    x0, y0, side = box
    s = size / side
    return np.array([[s, 0, s * (0.5 - x0) - 0.5], [0, s, s * (0.5 - y0) - 0.5]], np.float64)


def crop(array: np.ndarray, box, size: int, nearest: bool = False) -> np.ndarray:
    """Resample `array (H,W[,C])` into the (size,size[,C]) square `box`; outside the image is 0."""
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA if box[2] > size else cv2.INTER_LINEAR
    out = cv2.warpAffine(array, crop_affine(box, size), (size, size), flags=flags,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape((size, size) + array.shape[2:])


def uncrop(array: np.ndarray, box, shape: tuple[int, int]) -> np.ndarray:
    """Paste a (S,S[,C]) crop back into an (H,W[,C]) image by bilinear resampling (inverse of `crop`)."""
    S = array.shape[0]
    out = cv2.warpAffine(array, crop_affine(box, S), (shape[1], shape[0]),
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(tuple(shape) + array.shape[2:])


def view_crop(view, signal: str, size: int, margin: float = 0.05) -> dict[str, np.ndarray]:
    """Network training sample of a view: rgb (S,S,3) uint8, target (S,S,V) float32 (oracle),
    mask (S,S) bool (target valid), all in the tight square crop around the mask."""
    target, valid = oracle_map(view, signal)
    box = square_box(valid, valid.shape, margin) if valid.any() else square_box(None, valid.shape)
    return {"rgb": crop(np.ascontiguousarray(_field(view, "rgb")), box, size),
            "target": crop(target, box, size, nearest=True).reshape(size, size, -1),
            "mask": crop(valid.astype(np.uint8), box, size, nearest=True).astype(bool)}


def nocs_errors_cm(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """||pred - gt|| at each `valid` pixel (K,), in cm for objects of 30 cm extent (paper: 1.4 cm
    mean on unseen shoes). pred, gt: (H,W,3) NOCS; valid: (H,W) bool."""
    return np.linalg.norm(pred[valid] - gt[valid], axis=-1) * NOCS_EXTENT_CM


def nocs_error_cm(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    """The mean of `nocs_errors_cm` (NaN without a valid pixel)."""
    errors = nocs_errors_cm(pred, gt, valid)
    return float(errors.mean()) if len(errors) else float("nan")


def depth_metrics(pred_inv: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """AbsRel = mean |d - d*| / d*, delta<1.25 = mean[max(d/d*, d*/d) < 1.25] and rmse_cm =
    sqrt(mean (d - d*)^2) in cm (depth in metres) over `valid`,
    after aligning the predicted inverse depth to 1/d* by per-image least-squares scale and shift
    (the aligned inverse depth is clamped at 1/(10 max d*) before inverting)."""
    if not valid.any():
        return {"absrel": float("nan"), "delta1": float("nan"), "rmse_cm": float("nan")}
    gt_inv = 1.0 / gt_depth[valid]
    p = torch.from_numpy(np.asarray(pred_inv[valid], np.float64))[None, :, None]
    t = torch.from_numpy(gt_inv.astype(np.float64))[None, :, None]
    s, sh = align_scale_shift(p, t, torch.ones_like(p, dtype=torch.bool))
    aligned = (s * p + sh).numpy().ravel()
    d = 1.0 / np.maximum(aligned, 1.0 / (10 * gt_depth[valid].max()))
    g = gt_depth[valid]
    return {"absrel": float(np.mean(np.abs(d - g) / g)),
            "delta1": float(np.mean(np.maximum(d / g, g / d) < 1.25)),
            "rmse_cm": float(np.sqrt(np.mean((d - g) ** 2)) * 100)}


# ----------------------------------------------------------------------------- network sources


class NetworkSource:
    """A trained U-Net as a signal source. The view is cropped to a tight square around its mask
    (the whole image without a mask), resized to `image_size`, and the prediction pasted back at
    the input resolution. With a mask, the crop's background outputs (never supervised) are replaced
    by the nearest object pixel's before the bilinear paste-back, so they never leak into object
    pixels near the silhouette. valid = the mask (or, without a mask, the mask head's
    prediction if the net has one, else every pixel). An empty mask gives an all-invalid map."""

    def __init__(self, net: UNet, signal: str, image_size: int, margin: float = 0.05):
        if signal not in SIGNAL_DIMS:
            raise ValueError(f"unknown signal {signal!r}; choose one of {sorted(SIGNAL_DIMS)}")
        if image_size % net.factor:
            raise ValueError(f"image_size {image_size} must be divisible by {net.factor}")
        self.net, self.signal, self.image_size, self.margin = net.eval(), signal, image_size, margin
        self.dim = SIGNAL_DIMS[signal]

    @torch.no_grad()
    def predict_crops(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """rgb (B,S,S,3) uint8, mask (B,S,S) bool or None -> (B,S,S,V[+1]) float32: NOCS clamped
        to [0,1] or raw inverse depth, then the mask probability when the net has a mask head."""
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float() / 255.0
        if mask is not None:
            x = network_input(self.net, x, torch.from_numpy(mask))
        y = self.net.eval()(x)
        sig = y[:, : self.dim].clamp(0, 1) if self.signal == "nocs" else y[:, : self.dim]
        out = torch.cat([sig, torch.sigmoid(y[:, self.dim:])], 1) if self.net.cfg.mask_head else sig
        return out.permute(0, 2, 3, 1).numpy()

    def __call__(self, view) -> tuple[np.ndarray, np.ndarray]:
        rgb, mask = check_image(_field(view, "rgb"), _field(view, "mask"))
        H, W = rgb.shape[:2]
        if mask is not None and not mask.any():
            return np.zeros((H, W, self.dim), np.float32), np.zeros((H, W), bool)
        box = square_box(mask, (H, W), self.margin)
        crop_mask = None if mask is None else crop(mask.astype(np.uint8), box, self.image_size, nearest=True)[None] > 0
        pred = self.predict_crops(crop(np.ascontiguousarray(rgb), box, self.image_size)[None], crop_mask)[0]
        if crop_mask is not None and crop_mask.any():   # background outputs -> nearest object pixel's
            iy, ix = distance_transform_edt(~crop_mask[0], return_distances=False, return_indices=True)
            pred[..., : self.dim] = pred[iy, ix, : self.dim]
        full = uncrop(np.ascontiguousarray(pred), box, (H, W)).reshape(H, W, -1)
        if mask is not None:
            valid = mask.copy()
        elif self.net.cfg.mask_head:
            valid = full[..., self.dim] > 0.5
        else:
            valid = np.ones((H, W), bool)
        return np.where(valid[..., None], full[..., : self.dim], 0).astype(np.float32), valid


@dataclass(frozen=True)
class ConstantSource:
    """Trivial baseline: the same value at every valid (mask) pixel, e.g. the mean training NOCS,
    or a constant inverse depth (which scale-and-shift alignment turns into the mean)."""

    value: tuple[float, ...]
    signal: str = "nocs"

    def __call__(self, view) -> tuple[np.ndarray, np.ndarray]:
        rgb, mask = check_image(_field(view, "rgb"), _field(view, "mask"))
        valid = np.ones(rgb.shape[:2], bool) if mask is None else mask.copy()
        out = np.zeros(rgb.shape[:2] + (len(self.value),), np.float32)
        out[valid] = np.asarray(self.value, np.float32)
        return out, valid


def training_crops(views: Iterable, signal: str, size: int, margin: float = 0.05) -> dict[str, np.ndarray]:
    """Stack `view_crop` of every view with a non-empty mask: rgb (N,S,S,3) uint8,
    target (N,S,S,V) float32, mask (N,S,S) bool."""
    crops = [view_crop(v, signal, size, margin) for v in views]
    crops = [c for c in crops if c["mask"].any()]
    if not crops:
        raise ValueError("no training view has a visible object")
    return {k: np.stack([c[k] for c in crops]) for k in ("rgb", "target", "mask")}


# ----------------------------------------------------------------------------- evaluation


def crop_predictions(source: "NetworkSource", rgb: np.ndarray, mask: np.ndarray, batch: int = 64) -> np.ndarray:
    """`source.predict_crops` over crops rgb (N,S,S,3) uint8, mask (N,S,S) bool in batches:
    (N,S,S,V) float32 (the signal channels only)."""
    out = [source.predict_crops(rgb[i:i + batch], mask[i:i + batch])[..., : source.dim]
           for i in range(0, len(rgb), batch)]
    return np.concatenate(out)


def crop_error(source: "NetworkSource", crops: dict[str, np.ndarray], signal: str) -> float:
    """Validation error of a network on crops (`signaldata.render_crops`) at the crops' own
    pixels: NOCS: mean L2 error in cm over all mask pixels; inverse depth: RMSE in cm of depth
    after per-crop scale-and-shift alignment of inverse depth (`depth_metrics`), pooled."""
    pred = crop_predictions(source, crops["rgb"], crops["mask"])
    if signal == "nocs":
        return float(nocs_errors_cm(pred, crops["target"], crops["mask"]).mean())
    per_crop = [(depth_metrics(p[..., 0], np.where(m, 1.0 / np.maximum(t[..., 0], 1e-9), 0.0), m)["rmse_cm"],
                 int(m.sum())) for p, t, m in zip(pred, crops["target"], crops["mask"]) if m.any()]
    return pooled_rmse_cm(*zip(*per_crop)) if per_crop else float("nan")


def pooled_rmse_cm(rmse_cm, pixels) -> float:
    """The RMSE over all pixels of images whose own RMSEs (K,) over `pixels` (K,) are given."""
    rmse, n = np.asarray(rmse_cm, float), np.asarray(pixels, float)
    return float(np.sqrt(np.sum(rmse ** 2 * n) / n.sum()))



def evaluate_source(source, views: Iterable, signal: str) -> dict[str, float]:
    """Metrics of `source` against the rendered truth on `views`, over the pixels valid in both.
    NOCS: `nocs_cm` = mean error in cm over all such pixels of all views. Inverse depth: `absrel`
    and `delta1` per image after scale-and-shift alignment (`depth_metrics`), averaged over views."""
    errors, count, per_view = 0.0, 0, []
    for view in views:
        gt, gt_valid = oracle_map(view, signal)
        pred, valid = source(view)
        valid = valid & gt_valid
        if not valid.any():
            continue
        if signal == "nocs":
            errors += float(nocs_errors_cm(pred, gt, valid).sum())
            count += int(valid.sum())
        else:
            per_view.append(depth_metrics(pred[..., 0], np.asarray(_field(view, "depth")), valid))
    if signal == "nocs":
        return {"nocs_cm": errors / count if count else float("nan"), "pixels": count}
    return {"absrel": float(np.mean([m["absrel"] for m in per_view])) if per_view else float("nan"),
            "delta1": float(np.mean([m["delta1"] for m in per_view])) if per_view else float("nan"),
            "views": len(per_view)}


# ----------------------------------------------------------------------------- reports


def example_maps(source, view, signal: str) -> dict[str, np.ndarray]:
    """What a figure shows of one view: rgb, mask, pred and (when the view has it) gt as (H,W,3)
    NOCS or (H,W) inverse depth with NaN off the valid pixels, and error: NOCS error in cm, or
    |d - d*| / d* after scale-and-shift alignment. A depth prediction without ground truth is
    shown min-max normalized on its valid pixels."""
    rgb = _field(view, "rgb")
    pred, valid = source(view)
    out = {"rgb": rgb, "mask": valid}
    has_gt = _field(view, "nocs" if signal == "nocs" else "depth") is not None
    gt, gt_valid = oracle_map(view, signal) if has_gt else (None, valid)
    both = valid & gt_valid
    nan = np.full(valid.shape, np.nan, np.float32)
    if signal == "nocs":
        out["pred"] = np.where(valid[..., None], pred, np.nan)
        if has_gt:
            out["gt"] = np.where(gt_valid[..., None], gt, np.nan)
            err = nan.copy()
            err[both] = nocs_errors_cm(pred, gt, both)
            out["error"] = err
        return out
    p = pred[..., 0]
    if has_gt and both.any():
        s, t = align_scale_shift(torch.from_numpy(p.astype(np.float64))[None], torch.from_numpy(gt[..., 0].astype(np.float64))[None],
                                 torch.from_numpy(both)[None])
        aligned = float(s) * p + float(t)
        out["pred"] = np.where(both, aligned, np.nan)
        out["gt"] = np.where(gt_valid, gt[..., 0], np.nan)
        d = 1.0 / np.maximum(aligned, 1e-6)
        depth = np.asarray(_field(view, "depth"))
        err = nan.copy()
        err[both] = np.abs(d[both] - depth[both]) / depth[both]
        out["error"] = err
    else:
        lo, hi = (p[valid].min(), p[valid].max()) if valid.any() else (0.0, 1.0)
        out["pred"] = np.where(valid, (p - lo) / max(hi - lo, 1e-9), np.nan)
    return out


def memoized_source(source, keep: int = 2):
    """`source` remembering its maps for the last `keep` views (keyed by the identity of their
    rgb array, which it holds): a matcher and a figure of the same pair share one evaluation."""
    memo: list[tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]] = []

    def cached(view) -> tuple[np.ndarray, np.ndarray]:
        rgb = _field(view, "rgb")
        for held, maps in memo:
            if held is rgb:
                return maps
        maps = source(view)
        memo.append((rgb, maps))
        del memo[:-keep]
        return maps

    return cached
