"""Evaluation metrics: match precision/recall (paper Sec. 4.3; the PR curves of Fig. 4 are in
`lfm3d.statistics`), relative
pose from matches with known intrinsics, Acc@N (paper Table 1), pose AUC (SuperGlue's
convention) and 95% bootstrap intervals, including paired differences between two methods.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from . import geometry

FAILED_DEG = 180.0


# ----------------------------------------------------------------------- precision / recall
def match_counts(matches0: np.ndarray, gt0: np.ndarray) -> dict[str, int]:
    """Counts of predicted matches (matches0 (N0,) int, -1 unmatched) against labels gt0 (N0,)
    (index / -1 / -2): `predicted` excludes predictions from ignored keypoints, `correct` are
    those equal to the label, `gt` is the number of ground-truth matches."""
    matches0, gt0 = np.asarray(matches0), np.asarray(gt0)
    if matches0.shape != gt0.shape:
        raise ValueError(f"matches0 {matches0.shape} and gt0 {gt0.shape} differ in shape")
    pred = (matches0 >= 0) & (gt0 != -2)
    return {"predicted": int(pred.sum()), "correct": int((pred & (matches0 == gt0)).sum()),
            "gt": int((gt0 >= 0).sum())}


def pooled_precision_recall(counts: dict[str, int]) -> tuple[float, float]:
    """(precision, recall) of `match_counts` (of one pair, or summed over pairs). The one
    convention of the project: precision = correct / predicted is undefined, NaN, when nothing
    is predicted; recall = correct / gt is NaN when there is no ground-truth match."""
    precision = counts["correct"] / counts["predicted"] if counts["predicted"] else float("nan")
    recall = counts["correct"] / counts["gt"] if counts["gt"] else float("nan")
    return precision, recall


def precision_recall(matches0: np.ndarray, gt0: np.ndarray) -> tuple[float, float]:
    """`pooled_precision_recall` of one pair's matches0 (N0,) against its labels gt0 (N0,)."""
    return pooled_precision_recall(match_counts(matches0, gt0))


# ------------------------------------------------------------------------------ relative pose
@dataclass(frozen=True)
class PoseConfig:
    """Essential-matrix RANSAC settings, and when its answer is trusted: at least `min_inliers`
    inliers (noise-free scenes with 5-7 matches give 15-150 deg errors, the 5-point solver's
    solutions being ambiguous; from 8 on they are exact: 10 leaves a margin), spread in both
    images by at least `min_spread` (`inlier_spread`, in normalized coordinates, i.e. units of
    the focal length: 0.01 is 3 px at f = 300 px; collinear points give a confident wrong pose).
    Otherwise the estimate is a pose failure (None, an error of 180 deg)."""
    threshold_px: float = 1.0     # inlier threshold in pixels (converted with the mean focal)
    confidence: float = 0.99999
    max_iters: int = 10000
    min_matches: int = 5
    min_inliers: int = 10
    min_spread: float = 0.01


def check_intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    """K (3,3) float64 with positive focal lengths and last row (0,0,1), else ValueError."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"{name} must be a finite (3,3) matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"{name} is not an intrinsic matrix: {K.tolist()}")
    return K


def normalize_points(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N,2) -> normalized image coordinates (N,2) = K^-1 [u v 1]."""
    pts = geometry.check_points(pts, "pts")
    p = np.concatenate([pts, np.ones((len(pts), 1))], 1) @ np.linalg.inv(K).T
    return p[:, :2] / p[:, 2:]


def inlier_spread(points: np.ndarray) -> float:
    """How far points (N,2) are from lying on a line: the smaller singular value of the centred
    points over sqrt(N), their RMS distance to the best-fitting line (0 for N < 3)."""
    points = geometry.check_points(points, "points")
    if len(points) < 3:
        return 0.0
    return float(np.linalg.svd(points - points.mean(0), compute_uv=False)[-1] / np.sqrt(len(points)))


def seed_solver_rng(*arrays: np.ndarray) -> None:
    """Seed OpenCV's process-wide random generator (which its robust estimators may draw from)
    with a hash of the bytes of a solve's inputs `arrays` (as float64), right before the solve:
    its answer then depends on its inputs alone, never on what ran before it in the process
    (the order of evaluation, the other methods, a resumed run). OpenCV 5.1's USAC_MAGSAC and
    RANSAC PnP were measured to be deterministic in their inputs already; this keeps them so
    where a version or a method does use that generator."""
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a, np.float64).tobytes() for a in arrays)).digest()
    cv2.setRNGSeed(int.from_bytes(digest[:4], "little") & 0x7FFFFFFF)


def estimate_relative_pose(pts0: np.ndarray, pts1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                           cfg: PoseConfig = PoseConfig()) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """cam1_from_cam0 rotation R (3,3), unit translation t (3,) and inlier mask (N,) from
    matched pixels pts0, pts1 (N,2): essential matrix with OpenCV USAC_MAGSAC on normalized
    coordinates, then the cheirality check of recoverPose. None (a pose failure) when fewer than
    `min_matches`, no estimate, fewer than `min_inliers` inliers, or inliers spread less than
    `min_spread` in either image (see `PoseConfig`). Points that are not finite (N,2) arrays
    are a ValueError. The same inputs give the same answer (`seed_solver_rng`); note that
    RANSAC's sampling does depend on the order of the matches."""
    K0, K1 = check_intrinsics(K0, "K0"), check_intrinsics(K1, "K1")
    pts0, pts1 = geometry.check_points(pts0, "pts0"), geometry.check_points(pts1, "pts1")
    if len(pts0) != len(pts1):
        raise ValueError(f"pts0 ({len(pts0)}) and pts1 ({len(pts1)}) must be matched point lists")
    if len(pts0) < max(cfg.min_matches, cfg.min_inliers):
        return None
    n0, n1 = normalize_points(pts0, K0), normalize_points(pts1, K1)
    f = np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    seed_solver_rng(n0, n1, [cfg.threshold_px / f, cfg.confidence, cfg.max_iters])
    try:
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), method=cv2.USAC_MAGSAC, prob=cfg.confidence,
                                       threshold=cfg.threshold_px / f, maxIters=cfg.max_iters)
    except cv2.error:
        return None
    if E is None or mask is None:
        return None
    best = None
    for Ei in np.split(E, len(E) // 3):       # OpenCV may return several stacked solutions
        n_in, R, t, m = cv2.recoverPose(Ei, n0, n1, np.eye(3), mask=mask.copy())
        if best is None or n_in > best[0]:
            best = (n_in, R, t[:, 0], m.ravel() > 0)
    if best is None or best[0] < max(cfg.min_inliers, 1):
        return None
    inliers = best[3]
    if min(inlier_spread(n0[inliers]), inlier_spread(n1[inliers])) < cfg.min_spread:
        return None   # (nearly) collinear inliers in an image: the pose is not determined
    return best[1], best[2], inliers


def translation_angle_deg(t_gt: np.ndarray, t_est: np.ndarray | None) -> float:
    """Angle between translation directions, sign-agnostic (essential-matrix translations
    have no sign): min(a, 180 - a); 180 for a failure or a zero ground truth."""
    if t_est is None or not np.all(np.isfinite(t_est)):
        return FAILED_DEG
    n = np.linalg.norm(t_gt) * np.linalg.norm(t_est)
    if n < 1e-12:
        return FAILED_DEG
    a = float(np.degrees(np.arccos(np.clip(np.dot(t_gt, t_est) / n, -1.0, 1.0))))
    return min(a, 180.0 - a)


# ------------------------------------------------------------------------------- aggregates
def failures_as_180(errors: np.ndarray) -> np.ndarray:
    """Errors (degrees) as floats with every non-finite one (NaN, inf: a pose that could not be
    scored) set to `FAILED_DEG`, the project's rule for a pose failure: it counts as an error of
    180 deg, so it never makes an Acc or AUC NaN."""
    errors = np.array(errors, float)
    errors[~np.isfinite(errors)] = FAILED_DEG
    return errors


def accuracy_at(errors: np.ndarray, threshold_deg: float) -> float:
    """Acc@N (paper Table 1): percentage of pairs with error below N degrees (a non-finite error
    is a failure, 180 deg)."""
    errors = failures_as_180(errors)
    return 100.0 * float(np.mean(errors < threshold_deg)) if len(errors) else float("nan")


def pose_auc(errors: np.ndarray, threshold_deg: float) -> float:
    """Area under the cumulative error curve up to `threshold_deg`, normalized to [0,1] and
    reported in percent (SuperGlue's evaluation: trapezoidal integral through the points
    (0,0), (e_k, k/n) of the sorted errors, closed at the threshold). A non-finite error is a
    failure (180 deg)."""
    errors = np.sort(failures_as_180(errors))
    if len(errors) == 0:
        return float("nan")
    recall = np.r_[0.0, np.arange(1, len(errors) + 1) / len(errors)]
    errors = np.r_[0.0, errors]
    last = int(np.searchsorted(errors, threshold_deg))
    r = np.r_[recall[:last], recall[last - 1]]
    e = np.r_[errors[:last], threshold_deg]
    return 100.0 * float(np.trapezoid(r, x=e) / threshold_deg)


def bootstrap_indices(n: int, n_boot: int = 1000, seed: int | np.random.Generator = 0,
                      clusters: np.ndarray | None = None) -> np.ndarray | list[np.ndarray]:
    """(n_boot, n) row indices of the percentile bootstrap's resamples of n pairs, fixed by
    `seed` (or drawn from a Generator, which advances) so that tables are reproducible. With
    `clusters (n,)` (a label per pair, e.g. its object instance) the cluster bootstrap: a
    resample draws as many clusters as there are, with replacement, and takes every pair of
    each: a list of n_boot index arrays (their lengths vary). The one resampler of the project."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    if clusters is None:
        return rng.integers(0, n, size=(n_boot, n))
    labels = np.asarray(clusters)
    if len(labels) != n:
        raise ValueError(f"clusters: {len(labels)} labels for {n} pairs")
    _, inverse = np.unique(labels, return_inverse=True)
    members = [np.flatnonzero(inverse == c) for c in range(inverse.max() + 1 if n else 0)]
    draws = rng.integers(0, len(members), size=(n_boot, len(members)))
    return [np.concatenate([members[c] for c in d]) if len(d) else np.zeros(0, int) for d in draws]


def in_band(values, lo: float, hi: float, closed: bool = False) -> np.ndarray:
    """lo <= values < hi, or <= hi when `closed` (the last of a run of bands): bool, values' shape."""
    v = np.asarray(values, float)
    return (v >= lo) & ((v <= hi) if closed else (v < hi))


def percentile_interval(stats: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    """The central `level` interval of bootstrap statistics (B,), ignoring NaN (undefined
    resamples); (NaN, NaN) when every resample is undefined."""
    stats = np.asarray(stats, float)
    if np.isnan(stats).all():
        return float("nan"), float("nan")
    q = (1 - level) / 2
    return float(np.nanquantile(stats, q)), float(np.nanquantile(stats, 1 - q))


def cluster_bootstrap_mean(sums: np.ndarray, counts: np.ndarray, n_boot: int = 1000, seed: int = 0,
                           level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pooled mean over clusters with its cluster-bootstrap interval: cluster i (an object
    instance) contributes `sums (I,K)` (K statistics summed over its pixels) and `counts (I,)`
    pixels; the mean is sum(sums) / sum(counts); a resample draws I clusters with replacement
    (`bootstrap_indices`) and pools their pixels. Returns (mean (K,), low (K,), high (K,))."""
    sums = np.asarray(sums, np.float64).reshape(len(counts), -1)
    counts = np.asarray(counts, np.float64)
    mean = sums.sum(0) / max(counts.sum(), 1e-300)
    idx = bootstrap_indices(len(counts), n_boot, seed)                     # (B, I)
    with np.errstate(invalid="ignore", divide="ignore"):
        boot = sums[idx].sum(1) / counts[idx].sum(1)[:, None]             # (B, K)
    lo, hi = np.array([percentile_interval(boot[:, k], level) for k in range(sums.shape[1])]).T
    return mean, lo, hi


def bootstrap_ci(values: np.ndarray, statistic: Callable[[np.ndarray], float], n_boot: int = 1000,
                 seed: int = 0, level: float = 0.95, clusters: np.ndarray | None = None) -> tuple[float, float, float]:
    """(statistic(values), low, high): percentile bootstrap over pairs (rows of `values`), or
    over their `clusters` (`bootstrap_indices`)."""
    values = np.asarray(values)
    est = statistic(values)
    if len(values) == 0:
        return est, float("nan"), float("nan")
    stats = [statistic(values[i]) for i in bootstrap_indices(len(values), n_boot, seed, clusters)]
    return (float(est), *percentile_interval(stats, level))


def paired_bootstrap_diff(values_a: np.ndarray, values_b: np.ndarray, statistic: Callable[[np.ndarray], float],
                          n_boot: int = 1000, seed: int = 0, level: float = 0.95,
                          clusters: np.ndarray | None = None) -> tuple[float, float, float]:
    """statistic(a) - statistic(b) with a 95% interval from resampling the SAME pairs (or the
    same `clusters` of pairs, `bootstrap_indices`) for both methods (paired bootstrap): the
    interval excludes 0 when the difference is resolved."""
    a, b = np.asarray(values_a), np.asarray(values_b)
    if a.shape != b.shape:
        raise ValueError(f"paired bootstrap needs the same pairs: {a.shape} vs {b.shape}")
    est = statistic(a) - statistic(b)
    if len(a) == 0:
        return est, float("nan"), float("nan")
    diffs = [statistic(a[i]) - statistic(b[i]) for i in bootstrap_indices(len(a), n_boot, seed, clusters)]
    return (float(est), *percentile_interval(diffs, level))


ACC_THRESHOLDS = (5.0, 10.0, 15.0)
AUC_THRESHOLDS = (5.0, 10.0, 20.0)


def pose_auc_rows(errors: np.ndarray, threshold_deg: float) -> np.ndarray:
    """`pose_auc` of every row of errors (B,n) at once -> (B,): with the m errors below the
    threshold sorted, area = sum_k (e_k - e_(k-1)) (2k-1)/(2n) + (t - e_m) m/n. A non-finite
    error is a failure (180 deg)."""
    E = np.sort(failures_as_180(errors), axis=1)
    n = E.shape[1]
    below = E < threshold_deg
    widths = np.diff(np.concatenate([np.zeros((len(E), 1)), E], 1), axis=1) * below
    heights = (2 * np.arange(1, n + 1) - 1) / (2 * n)
    m = below.sum(1)
    area = widths @ heights + (threshold_deg - widths.sum(1)) * m / n
    return 100.0 * area / threshold_deg


def pose_summary(errors: np.ndarray, n_boot: int = 1000, seed: int = 0, level: float = 0.95,
                 clusters: np.ndarray | None = None) -> dict[str, tuple[float, float, float]]:
    """Acc@5/10/15 and AUC@5/10/20 of per-pair errors (degrees), each (value, low, high), with
    the percentile bootstrap of `bootstrap_ci` (same resampled pairs, vectorized; over the
    pairs' `clusters` when given). A non-finite error (NaN, inf) is a pose failure and counts
    as 180 deg (`failures_as_180`)."""
    errors = failures_as_180(errors)
    stats = {f"Acc@{t:g}": (lambda e, t=t: 100.0 * np.mean(e < t, axis=-1)) for t in ACC_THRESHOLDS}
    stats.update({f"AUC@{t:g}": (lambda e, t=t: pose_auc_rows(np.atleast_2d(e), t)) for t in AUC_THRESHOLDS})
    if len(errors) == 0:
        return {k: (float("nan"),) * 3 for k in stats}
    idx = bootstrap_indices(len(errors), n_boot, seed, clusters)
    boot = ({name: fn(errors[idx]) for name, fn in stats.items()} if clusters is None else
            {name: np.array([np.ravel(fn(errors[i][None]))[0] for i in idx]) for name, fn in stats.items()})
    return {name: (float(np.ravel(fn(errors[None]))[0]), *percentile_interval(boot[name], level))
            for name, fn in stats.items()}


def relative_pose_error(cam1_from_cam0_gt: np.ndarray, R_est: np.ndarray | None, t_est: np.ndarray | None
                        ) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees; failures are 180."""
    R_gt, t_gt = cam1_from_cam0_gt[:3, :3], cam1_from_cam0_gt[:3, 3]
    return geometry.rotation_error_deg(R_gt, R_est), translation_angle_deg(t_gt, t_est)
