"""Ground-truth correspondences between the keypoints of two views.

Labels per keypoint (the project's convention): the index of its match in the other view,
-1 unmatched (it has no correspondence: its reprojection is farther than `unmatched_px` from
every keypoint of the other view, leaves the other image, or lies clearly behind the other
view's depth surface — occluded), -2 ignored (no depth under it, or ambiguous: the
reprojection falls between the two thresholds or is not a mutual nearest neighbour).

Occluded points are unmatched, not ignored: rendered depth is exact, and at 90-120 deg most
keypoints of one view are hidden in the other, so the dustbin must learn them (ignoring them
left 65-75% of training keypoints without supervision).

Rendered pairs (paper Sec. 4.1): keypoints are lifted to 3D with their view's depth, projected
into the other view, checked against the other view's depth (occlusion), then matched by mutual
nearest neighbour in reprojected pixel space under `match_px` (3 px).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry
from .features import check_keypoints, sample_map


@dataclass(frozen=True)
class GTConfig:
    match_px: float = 3.0          # mutual nearest neighbours closer than this are matches
    unmatched_px: float = 5.0      # farther than this from every keypoint: unmatched
    depth_rel_tol: float = 0.05    # |z_reprojected - depth_other| / depth_other above this: occluded


def _reproject(kp: np.ndarray, depth: np.ndarray, mask: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
               depth_other: np.ndarray, K_other: np.ndarray, cam_other: np.ndarray, cfg: GTConfig):
    """Pixels (N,2) of kp in the other view, has_depth (N,), inside (N,) the other image,
    visible (N,) (inside and consistent with the other view's depth), occluded (N,) (inside,
    and farther than the other view's object surface by more than the tolerance)."""
    h, w = depth.shape
    z, has_depth = sample_map(depth, check_keypoints(kp, h, w), valid_mask=mask & (depth > 0))
    z = z[:, 0]
    X = geometry.unproject(K, cam_from_world, kp.astype(np.float64), np.where(has_depth, z, 1.0))
    uv, z_other = geometry.project(K_other, cam_other, X)
    ho, wo = depth_other.shape
    inside = has_depth & (z_other > 0) & np.isfinite(uv).all(1) \
        & (uv[:, 0] >= -0.5) & (uv[:, 0] < wo - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < ho - 0.5)
    ix = np.clip(np.rint(np.nan_to_num(uv[:, 0])).astype(int), 0, wo - 1)
    iy = np.clip(np.rint(np.nan_to_num(uv[:, 1])).astype(int), 0, ho - 1)
    d_other = depth_other[iy, ix]
    tol = cfg.depth_rel_tol * np.maximum(d_other, 1e-9)
    visible = inside & (d_other > 0) & (np.abs(z_other - d_other) <= tol)
    occluded = inside & (d_other > 0) & (z_other - d_other > tol)
    uv[~has_depth] = np.nan
    return uv, has_depth, inside, visible, occluded


def _labels_from_reprojections(kp0, kp1, uv01, uv10, usable0, usable1, visible0, visible1, cfg: GTConfig,
                               occluded0=None, occluded1=None):
    """Mutual-NN labelling shared by depth and homography pairs (see module docstring).
    uv01 (N0,2): kp0 reprojected into view 1 (NaN where unknown); usable0: has a reprojection;
    visible0: that reprojection is a true, unoccluded view-1 location; occluded0: it is hidden
    (unmatched whatever lies near)."""
    n0, n1 = len(kp0), len(kp1)
    gt0, gt1 = np.full(n0, -2, np.int64), np.full(n1, -2, np.int64)
    if n0 == 0 or n1 == 0:
        gt0[usable0] = -1
        gt1[usable1] = -1
        return gt0, gt1
    d01 = np.linalg.norm(uv01[:, None] - kp1[None], axis=-1)      # (N0,N1) reprojected 0 -> 1
    d10 = np.linalg.norm(kp0[:, None] - uv10[None], axis=-1)      # reprojected 1 -> 0
    d01 = np.where(usable0[:, None], d01, np.inf)
    d10 = np.where(usable1[None], d10, np.inf)
    dist = np.maximum(d01, d10)
    dist = np.where(visible0[:, None] & visible1[None], dist, np.inf)
    nn01, nn10 = dist.argmin(1), dist.argmin(0)
    mutual = nn10[nn01] == np.arange(n0)
    pos0 = mutual & (dist[np.arange(n0), nn01] < cfg.match_px)
    far0 = usable0 & (d01.min(1) > cfg.unmatched_px)
    far1 = usable1 & (d10.min(0) > cfg.unmatched_px)
    # leaving the other image means no correspondence, whatever lies near the border (both views)
    far0 |= usable0 & ~np.isfinite(d01.min(1))
    far1 |= usable1 & ~np.isfinite(d10.min(0))
    if occluded0 is not None:
        far0 |= occluded0
        far1 |= occluded1
    gt0[far0] = -1
    gt1[far1] = -1
    gt0[pos0] = nn01[pos0]
    gt1[nn01[pos0]] = np.flatnonzero(pos0)
    return gt0, gt1


def match_labels(kp0: np.ndarray, kp1: np.ndarray, pair: dict, cfg: GTConfig = GTConfig()
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth labels gt0 (N0,) and gt1 (N1,) int64 of keypoints kp0 (N0,2), kp1 (N1,2)
    of a rendered pair (the project's pair dict: depth0/1, mask0/1, K0/1, cam_from_world0/1).
    gt0[i] = j >= 0 iff gt1[j] = i. Keypoints that are not finite (N,2) arrays are a ValueError."""
    kp0, kp1 = geometry.check_points(kp0, "kp0"), geometry.check_points(kp1, "kp1")
    m0 = pair.get("mask0", pair["depth0"] > 0)
    m1 = pair.get("mask1", pair["depth1"] > 0)
    uv01, has0, in0, vis0, occ0 = _reproject(kp0, pair["depth0"], m0, pair["K0"], pair["cam_from_world0"],
                                       pair["depth1"], pair["K1"], pair["cam_from_world1"], cfg)
    uv10, has1, in1, vis1, occ1 = _reproject(kp1, pair["depth1"], m1, pair["K1"], pair["cam_from_world1"],
                                       pair["depth0"], pair["K0"], pair["cam_from_world0"], cfg)
    uv01 = np.where(in0[:, None], uv01, np.nan)    # leaving the image: no location to compare
    uv10 = np.where(in1[:, None], uv10, np.nan)
    return _labels_from_reprojections(kp0, kp1, uv01, uv10, has0, has1, vis0, vis1, cfg, occ0, occ1)


def homography_labels(kp0: np.ndarray, kp1: np.ndarray, H: np.ndarray, image_size1: tuple[int, int],
                      image_size0: tuple[int, int] | None = None, cfg: GTConfig = GTConfig()
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Labels of a homography pair: H (3,3) maps image-0 pixels to image-1 pixels; image sizes are
    (width, height) as in the matcher's `image_size` (image_size0 None: view-1 keypoints are
    never out of view 0). A point warped outside the other image is unmatched (-1)."""
    kp0, kp1 = geometry.check_points(kp0, "kp0"), geometry.check_points(kp1, "kp1")

    def inside(uv, size):
        if size is None:
            return np.isfinite(uv).all(1)
        w, h = size
        return np.isfinite(uv).all(1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < w - 0.5) \
            & (uv[:, 1] >= -0.5) & (uv[:, 1] < h - 0.5)

    uv01 = geometry.apply_homography(H, kp0)
    uv10 = geometry.apply_homography(np.linalg.inv(H), kp1)
    in0, in1 = inside(uv01, image_size1), inside(uv10, image_size0)
    uv01[~in0], uv10[~in1] = np.nan, np.nan
    usable0, usable1 = np.ones(len(kp0), bool), np.ones(len(kp1), bool)
    return _labels_from_reprojections(kp0, kp1, uv01, uv10, usable0, usable1, in0, in1, cfg)
