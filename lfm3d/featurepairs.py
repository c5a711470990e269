"""Feature pairs: what the matcher trains and is evaluated on, with their ground truth.

A feature pair (numpy arrays or tensors):
    keypoints0 (N0, 2) float32 pixels, scores0 (N0,), descriptors0 (N0, C), signal0 (N0, V)
    (3D variants), image_size0 (2,) (width, height), gt_matches0 (N0,) int64 (index of the match
    in view 1, -1 unmatched, -2 ignored), and the same with 1.

Built from rendered pairs (`feature_pair_from_rendered`) or homography pairs
(`feature_pair_from_homography`), stored in one deterministic npz (`save_feature_pairs`; the
experiments store theirs in shards, `experiments.datasets.ensure_features`),
batched with padding and a mask (`collate_pairs`); `synthetic_pairs` plants a known answer.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import io
from .features import extract, sample_map
from .groundtruth import homography_labels, match_labels

PAIR_FIELDS = ("keypoints", "scores", "descriptors", "signal", "image_size", "gt_matches")


def collate_pairs(pairs: list[dict], device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Stack feature pairs into a batch, padding each side to its longest pair; padded entries
    are zeros (gt -2) and `keypoint_mask0/1` (B, N) marks the real keypoints."""
    batch: dict[str, torch.Tensor] = {}
    for side in "01":
        counts = [len(p["keypoints" + side]) for p in pairs]
        longest = max(counts)
        batch["keypoint_mask" + side] = torch.tensor(
            [[i < c for i in range(longest)] for c in counts], dtype=torch.bool).reshape(len(pairs), longest)
        for field in PAIR_FIELDS:
            key = field + side
            if key not in pairs[0]:
                continue
            values = [torch.as_tensor(np.asarray(p[key])) for p in pairs]
            if field == "image_size":
                batch[key] = torch.stack(values).float()
                continue
            fill = -2 if field == "gt_matches" else 0
            dtype = torch.long if field == "gt_matches" else torch.float32
            out = torch.full((len(pairs), longest, *values[0].shape[1:]), fill, dtype=dtype)
            for b, value in enumerate(values):   # copying into the padded batch, not per-pair compute
                out[b, : len(value)] = value.to(dtype)
            batch[key] = out
    return {k: v.to(device) for k, v in batch.items()}


def save_feature_pairs(path: str | Path, pairs: list[dict]) -> Path:
    """All pairs in one deterministic npz (`io.save_npz`), keys `<index>/<field><side>`."""
    arrays = {"count": np.array(len(pairs))}
    for i, pair in enumerate(pairs):
        for key, value in pair.items():
            arrays[f"{i:06d}/{key}"] = np.asarray(value)
    return io.save_npz(path, arrays)


def load_feature_pairs(path: str | Path) -> list[dict]:
    arrays = io.load_npz(path)
    pairs: list[dict] = [{} for _ in range(int(arrays.pop("count")))]
    for key, value in arrays.items():
        index, name = key.split("/", 1)
        pairs[int(index)][name] = value
    return pairs


def synthetic_pairs(count: int, keypoints: int = 64, descriptor_dim: int = 32, signal_dim: int = 3,
                    matched_fraction: float = 0.6, noise: float = 0.3, seed: int = 0,
                    image_size: tuple[int, int] = (256, 192), count_jitter: float = 0.25) -> list[dict]:
    """Random feature pairs with a planted answer: view 1 holds a random similarity transform of
    a subset of view 0's points (in a random order), descriptors equal to view 0's plus noise
    and the same 3D signal; the other points of both views are random. Keypoint counts vary
    per pair and side (down by up to `count_jitter`). For tests, training smoke runs and
    benchmarks."""
    rng = np.random.default_rng(seed)
    size = np.array(image_size, dtype=np.float32)
    pairs = []
    for _ in range(count):
        n0, n1 = (keypoints - int(rng.integers(0, int(count_jitter * keypoints) + 1)) for _ in range(2))
        k = int(matched_fraction * min(n0, n1))
        kp0 = rng.uniform(0, 1, (n0, 2)) * size
        angle, scale = rng.uniform(-0.5, 0.5), rng.uniform(0.8, 1.2)
        rot = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        moved = (kp0[:k] - size / 2) @ rot.T + size / 2 + rng.uniform(-10, 10, 2)
        kp1 = np.concatenate([np.clip(moved, 0, size - 1), rng.uniform(0, 1, (n1 - k, 2)) * size])
        desc0 = rng.normal(size=(n0, descriptor_dim))
        desc1 = np.concatenate([desc0[:k] + noise * rng.normal(size=(k, descriptor_dim)),
                                rng.normal(size=(n1 - k, descriptor_dim))])
        sig0 = rng.uniform(0, 1, (n0, signal_dim))
        sig1 = np.concatenate([sig0[:k], rng.uniform(0, 1, (n1 - k, signal_dim))])
        order = rng.permutation(n1)             # view-1 index j holds point order[j]
        gt0 = np.full(n0, -1, np.int64)
        gt0[order[order < k]] = np.nonzero(order < k)[0]
        gt1 = np.where(order < k, order, -1).astype(np.int64)
        unit = lambda d: (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
        pairs.append({
            "keypoints0": kp0.astype(np.float32), "keypoints1": kp1[order].astype(np.float32),
            "scores0": rng.uniform(0.2, 1, n0).astype(np.float32),
            "scores1": rng.uniform(0.2, 1, n1).astype(np.float32),
            "descriptors0": unit(desc0), "descriptors1": unit(desc1)[order],
            "signal0": sig0.astype(np.float32), "signal1": sig1[order].astype(np.float32),
            "image_size0": size.copy(), "image_size1": size.copy(),
            "gt_matches0": gt0, "gt_matches1": gt1})
    return pairs


def keypoint_signal(signal_map: np.ndarray, valid: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """The 3D signal at keypoints (paper Sec. 3.2: bilinear look-up of the dense map), (N, V)
    float32. A keypoint whose bilinear neighbourhood leaves the valid region takes its nearest
    pixel's value (0 outside the region, as the sources write), so the result is always finite.
    A one-channel signal (inverse depth, known up to scale and shift) is min-max normalized to
    [0, 1] over the valid pixels of its view, the range the positional encoding expects."""
    signal_map = np.asarray(signal_map, np.float32)
    if signal_map.ndim == 2:
        signal_map = signal_map[..., None]
    valid = np.asarray(valid, bool) & np.isfinite(signal_map).all(-1)
    if signal_map.shape[-1] == 1 and valid.any():
        lo, hi = float(signal_map[valid].min()), float(signal_map[valid].max())
        signal_map = np.where(valid[..., None], (signal_map - lo) / max(hi - lo, 1e-12), 0.0).astype(np.float32)
    values, ok = sample_map(np.where(valid[..., None], signal_map, 0.0), keypoints, valid)
    h, w = valid.shape
    ix = np.clip(np.rint(keypoints[:, 0]).astype(int), 0, w - 1)
    iy = np.clip(np.rint(keypoints[:, 1]).astype(int), 0, h - 1)
    nearest = np.where(valid[iy, ix, None], signal_map[iy, ix], 0.0)
    return np.where(ok[:, None], values, nearest).astype(np.float32)


def feature_pair_from_rendered(pair: dict, extractor: str, max_keypoints: int, **options) -> dict:
    """One feature pair from a rendered pair dict: features inside each view's mask
    (`features.extract`) and ground-truth labels (`groundtruth.match_labels`); the 3D signal at
    the keypoints is added separately (`keypoint_signal`)."""
    views = pair_views(pair)
    out: dict = {}
    for side, view in zip("01", views):
        feats = extract(view["rgb"], view.get("mask"), extractor, max_keypoints, **options)
        h, w = view["rgb"].shape[:2]
        out.update({f"{k}{side}": v for k, v in feats.items()})
        out[f"image_size{side}"] = np.array([w, h], np.float32)
    out["gt_matches0"], out["gt_matches1"] = match_labels(out["keypoints0"], out["keypoints1"], pair)
    for key in ("category", "instance", "angle"):
        if key in pair:
            out[key] = np.asarray(pair[key])
    return out


def feature_pair_from_homography(item: dict, extractor: str, max_keypoints: int, **options) -> dict:
    """One cached feature pair from a homography pair (image0, image1, H): whole-image features
    and `groundtruth.homography_labels` (2D only: no signal)."""
    out: dict = {}
    for side in "01":
        image = item[f"image{side}"]
        feats = extract(image, None, extractor, max_keypoints, **options)
        out.update({f"{k}{side}": v for k, v in feats.items()})
        out[f"image_size{side}"] = np.array([image.shape[1], image.shape[0]], np.float32)
    sizes = [tuple(int(v) for v in out[f"image_size{s}"]) for s in "01"]
    out["gt_matches0"], out["gt_matches1"] = homography_labels(out["keypoints0"], out["keypoints1"], item["H"],
                                                               sizes[1], sizes[0])
    return out


def pair_views(pair: dict) -> list[dict]:
    """The two views of a pair dict (`rgb0, mask0, depth0, nocs0, K0, ...`) as suffix-free dicts."""
    views = []
    for i in "01":
        views.append({k[:-1]: v for k, v in pair.items() if k.endswith(i) and k[:-1] in
                      ("rgb", "mask", "depth", "nocs", "K", "cam_from_world")})
        views[-1]["category"] = pair.get("category")
        views[-1]["instance"] = pair.get("instance")
    return views
