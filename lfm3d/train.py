"""Training of the LFM-3D matcher (paper Sec. 3.2 "Multi-stage training" and Sec. 4.2):
the NLL of the ground-truth partial assignment, Adam with the paper's schedule shape, a loop over
cached feature pairs with exact resume, and the glue that turns rendered pairs into them.

A feature pair (what the loop reads; numpy arrays or tensors):
    keypoints0 (N0, 2) float32 pixels, scores0 (N0,), descriptors0 (N0, C), signal0 (N0, V)
    (3D variants), image_size0 (2,) (width, height), gt_matches0 (N0,) int64 (index of the match
    in view 1, -1 unmatched, -2 ignored), and the same with 1.

For the notebooks: `paper_variants()` lists the stage-2 models (2D finetuned, +3D without PE,
LFM-3D; NOCS or inverse depth; class-specific or generic), `ensure_variant(scale, variant)`
trains one (after `ensure_stage1`, cached under runs/<scale>/matcher/) and returns its
checkpoint, `load_trained(path)` the model, `pair_matcher(model, source)` the callable that
`lfm3d.evaluate` takes, and `plots.training_curves_figure` draws the saved histories.

Multi-GPU: `torchrun --nproc_per_node=K -m lfm3d.train --pairs pairs.npz --out DIR ...`
(DDP; each rank takes its share of every batch; gloo on CPU, NCCL on CUDA).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from . import io
from .groundtruth import labels_params
from .matcher import Matcher, MaskedBatchNorm1d, MatcherConfig, config_from_dict, load_matcher_state

PAIR_FIELDS = ("keypoints", "scores", "descriptors", "signal", "image_size", "gt_matches")
TRAINABLE = ("all", "3d_top")
CHECKPOINT = "checkpoint.pt"
# what `train_matcher` needs of a checkpoint to resume it
RESUME_KEYS = ("matcher_config", "train_config", "model", "optimizer", "scheduler", "step", "rng", "history")
HISTORY = "history.json"


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1000
    batch_size: int = 8
    lr: float = 1e-4
    # The paper (Sec. 4.2): constant 8e-5 for 65k of 750k iterations, then x0.999995 per
    # iteration. Scaled: constant for the same fraction, then decay to the same final factor.
    constant_fraction: float = 65_000 / 750_000
    final_lr_factor: float = 0.999995 ** (750_000 - 65_000)
    trainable: str = "all"          # "all" | "3d_top": the 3D branch + the top layers only
    top_layers: int = 1             # layer pairs trained with "3d_top" (plus the assignment head)
    signal_lr_factor: float = 1.0   # the 3D branch's lr relative to `lr` (the paper: 1)
    grad_clip: float = 0.0          # clip the gradient's global norm to this (0: no clipping)
    val_every: int = 100
    checkpoint_every: int = 100
    seed: int = 0

    def __post_init__(self):
        if self.trainable not in TRAINABLE:
            raise ValueError(f"trainable must be one of {TRAINABLE}, got {self.trainable!r}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")


def train_config_from_scale(scale, stage: str, **overrides) -> TrainConfig:
    """TrainConfig of a `lfm3d.scales` preset for `stage` in {"homography", "stage1", "stage2"}."""
    from .scales import get_scale

    t = get_scale(scale).train
    steps = {"homography": t.homography_steps, "stage1": t.stage1_steps, "stage2": t.stage2_steps}
    if stage not in steps:
        raise ValueError(f"stage must be one of {sorted(steps)}, got {stage!r}")
    base = dict(steps=steps[stage], batch_size=t.batch_size, lr=t.lr if stage == "stage2" else t.stage1_lr,
                signal_lr_factor=t.signal_lr_factor, grad_clip=t.grad_clip,
                trainable=t.stage2_trainable if stage == "stage2" else "all", top_layers=t.top_layers,
                val_every=t.val_every, checkpoint_every=t.val_every, seed=get_scale(scale).seed)
    return TrainConfig(**{**base, **overrides})


# ---------------------------------------------------------------------------------------------
# Loss, schedule, metrics


def assignment_nll(log_assignment: torch.Tensor, gt_matches0: torch.Tensor,
                   gt_matches1: torch.Tensor) -> torch.Tensor:
    """Negative log-likelihood of the ground-truth partial assignment (SuperGlue Eq. 10): the
    log-assignment of every true match (i, j), of the dustbin for every unmatched keypoint of
    either image; ignored (-2) keypoints are skipped. The matched and the unmatched terms are
    averaged separately and weighted equally (as glue-factory does).

    log_assignment: (B, M+1, N+1); gt_matches0 (B, M), gt_matches1 (B, N) int -> (B,)."""
    m, n = gt_matches0.shape[1], gt_matches1.shape[1]
    matched = gt_matches0 >= 0
    unmatched0, unmatched1 = gt_matches0 == -1, gt_matches1 == -1
    log_true = log_assignment[:, :m, :n].gather(2, gt_matches0.clamp(min=0)[..., None]).squeeze(-1)
    zero = log_assignment.new_zeros(())
    nll_matched = -torch.where(matched, log_true, zero).sum(-1) / matched.sum(-1).clamp(min=1)
    nll_unmatched = -(torch.where(unmatched0, log_assignment[:, :m, n], zero).sum(-1)
                      + torch.where(unmatched1, log_assignment[:, m, :n], zero).sum(-1))
    nll_unmatched = nll_unmatched / (unmatched0.sum(-1) + unmatched1.sum(-1)).clamp(min=1)
    return 0.5 * nll_matched + 0.5 * nll_unmatched


def lr_factor(step: int, config: TrainConfig) -> float:
    """The paper's schedule shape (Sec. 4.2), scaled to `config.steps`: 1 for the first
    `constant_fraction` of the steps, then an exponential decay reaching `final_lr_factor`."""
    start = int(round(config.constant_fraction * config.steps))
    if step < start:
        return 1.0
    rate = math.log(config.final_lr_factor) / max(config.steps - start, 1)
    return math.exp(rate * (step - start))


def match_counts(matches0: torch.Tensor, gt_matches0: torch.Tensor) -> dict[str, int]:
    """Counts behind precision / recall: predicted matches on labelled keypoints, correct ones,
    true matches. matches0, gt_matches0: (B, M) int."""
    predicted = (matches0 >= 0) & (gt_matches0 != -2)
    correct = predicted & (matches0 == gt_matches0)
    return {"predicted": int(predicted.sum()), "correct": int(correct.sum()),
            "true": int((gt_matches0 >= 0).sum())}


def precision_recall(counts: dict[str, int]) -> tuple[float, float]:
    return counts["correct"] / max(counts["predicted"], 1), counts["correct"] / max(counts["true"], 1)


# ---------------------------------------------------------------------------------------------
# Data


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


# ---------------------------------------------------------------------------------------------
# Cached feature pairs from rendered and homography pairs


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
    from .features import sample_map

    values, ok = sample_map(np.where(valid[..., None], signal_map, 0.0), keypoints, valid)
    h, w = valid.shape
    ix = np.clip(np.rint(keypoints[:, 0]).astype(int), 0, w - 1)
    iy = np.clip(np.rint(keypoints[:, 1]).astype(int), 0, h - 1)
    nearest = np.where(valid[iy, ix, None], signal_map[iy, ix], 0.0)
    return np.where(ok[:, None], values, nearest).astype(np.float32)


def _signal_sources(signal_fn) -> dict[str, object]:
    if signal_fn is None:
        return {}
    return dict(signal_fn) if isinstance(signal_fn, dict) else {"": signal_fn}


def feature_pair_from_rendered(pair: dict, extractor: str, max_keypoints: int, signal_fn=None, **options) -> dict:
    """One cached feature pair from a rendered pair dict: features inside each view's mask
    (`features.extract`), ground-truth labels (`groundtruth.match_labels`), and the 3D signal of
    each source at the keypoints. `signal_fn` is a source (`view -> (map, valid)`, lfm3d.signals),
    stored as `signal0/1`, or a dict name -> source, stored as `signal_<name>0/1`."""
    from .features import extract
    from .groundtruth import match_labels
    from .signals import pair_views

    views = pair_views(pair)
    out: dict = {}
    for side, view in zip("01", views):
        feats = extract(view["rgb"], view.get("mask"), extractor, max_keypoints, **options)
        h, w = view["rgb"].shape[:2]
        out.update({f"{k}{side}": v for k, v in feats.items()})
        out[f"image_size{side}"] = np.array([w, h], np.float32)
        for name, source in _signal_sources(signal_fn).items():
            values, valid = source(view)
            out[f"signal{'_' + name if name else ''}{side}"] = keypoint_signal(values, valid, feats["keypoints"])
    out["gt_matches0"], out["gt_matches1"] = match_labels(out["keypoints0"], out["keypoints1"], pair)
    for key in ("category", "instance", "angle"):
        if key in pair:
            out[key] = np.asarray(pair[key])
    return out


def feature_pair_from_homography(item: dict, extractor: str, max_keypoints: int, **options) -> dict:
    """One cached feature pair from a homography pair (image0, image1, H): whole-image features
    and `groundtruth.homography_labels` (2D only: no signal)."""
    from .features import extract
    from .groundtruth import homography_labels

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


def build_feature_pairs(pair_dataset, extractor: str, signal_fn=None, max_keypoints: int = 512,
                        progress: bool = True, **options) -> list[dict]:
    """Cached-feature pairs with ground truth for every rendered pair of `pair_dataset` (any
    sequence of pair dicts, e.g. `data.PairDataset`); see `feature_pair_from_rendered`."""
    from tqdm.auto import tqdm

    return [feature_pair_from_rendered(pair_dataset[i], extractor, max_keypoints, signal_fn, **options)
            for i in tqdm(range(len(pair_dataset)), desc="features", disable=not progress, leave=False)]


def build_homography_feature_pairs(dataset, extractor: str, max_keypoints: int = 512, progress: bool = True,
                                   **options) -> list[dict]:
    """The same for homography pairs (`data.ensure_homography_pairs`)."""
    from tqdm.auto import tqdm

    return [feature_pair_from_homography(dataset[i], extractor, max_keypoints, **options)
            for i in tqdm(range(len(dataset)), desc="features", disable=not progress, leave=False)]


def with_signal(pairs: list[dict], name: str | None) -> list[dict]:
    """Views of `pairs` whose `signal0/1` is the stored `signal_<name>0/1` (None: no signal)."""
    out = []
    for pair in pairs:
        view = {k: v for k, v in pair.items() if not k.startswith("signal")}
        if name is not None:
            for side in "01":
                key = f"signal_{name}{side}"
                if key not in pair:
                    raise KeyError(f"feature pairs have no {key!r}; stored: "
                                   f"{sorted(k for k in pair if k.startswith('signal'))}")
                view["signal" + side] = pair[key]
        out.append(view)
    return out


def cached_feature_pairs(path: str | Path, build) -> list[dict]:
    """`load_feature_pairs(path)` if it exists, else `build()` saved there first."""
    path = Path(path)
    if path.exists():
        return load_feature_pairs(path)
    pairs = build()
    save_feature_pairs(path, pairs)
    return pairs


# ---------------------------------------------------------------------------------------------
# Which parameters train


def top_modules(model: Matcher, top_layers: int) -> list[torch.nn.Module]:
    """The 3D branch and the layers nearest the output: the last `top_layers` self/cross pairs
    and the assignment head."""
    if model.config.backbone == "superglue":
        modules = list(model.gnn.layers[-2 * top_layers:]) + [model.final_proj]
    else:
        modules = list(model.transformers[-top_layers:]) + [model.assignment]
    if model.config.uses_signal:
        modules.append(model.signal_encoder)
    return modules


def set_trainable(model: Matcher, config: TrainConfig) -> list[torch.nn.Parameter]:
    """Freeze what `config.trainable` leaves out; returns the parameters that train."""
    if config.trainable == "all":
        for p in model.parameters():
            p.requires_grad_(True)
        return list(model.parameters())
    for p in model.parameters():
        p.requires_grad_(False)
    chosen = [p for module in top_modules(model, config.top_layers) for p in module.parameters()]
    if model.config.backbone == "superglue":
        chosen.append(model.bin_score)
    for p in chosen:
        p.requires_grad_(True)
    return chosen


def parameter_groups(model: Matcher, params: list[torch.nn.Parameter], config: TrainConfig) -> list[dict]:
    """Adam groups: the 3D branch at `signal_lr_factor` x lr, the rest at lr."""
    branch = {id(p) for p in model.signal_encoder.parameters()} if model.config.uses_signal else set()
    groups = [{"params": [p for p in params if id(p) not in branch], "lr": config.lr},
              {"params": [p for p in params if id(p) in branch], "lr": config.lr * config.signal_lr_factor}]
    return [g for g in groups if g["params"]]


def train_mode(model: Matcher) -> None:
    """Training mode, except frozen BatchNorms: their running statistics stay fixed."""
    model.train()
    for module in model.modules():
        if isinstance(module, MaskedBatchNorm1d) and not any(p.requires_grad for p in module.parameters()):
            module.eval()


# ---------------------------------------------------------------------------------------------
# Loop


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def batch_indices(step: int, count: int, batch_size: int, seed: int) -> np.ndarray:
    """The pair indices of `step`: consecutive slices of a per-epoch permutation seeded by
    (seed, epoch), so the data order depends on the step alone (exact resume for free)."""
    per_epoch = max(count // batch_size, 1)
    epoch, k = divmod(step, per_epoch)
    order = np.random.default_rng([seed, epoch]).permutation(count)
    picked = order[k * batch_size:(k + 1) * batch_size]
    return picked if len(picked) == batch_size else order[:batch_size]


@torch.no_grad()
def evaluate(model: Matcher, pairs: list[dict], batch_size: int = 8,
             device: str | torch.device | None = None) -> dict[str, float]:
    """Mean loss, match precision and recall (pooled over `pairs`)."""
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    losses, counts = [], {"predicted": 0, "correct": 0, "true": 0}
    for start in range(0, len(pairs), batch_size):
        batch = collate_pairs(pairs[start:start + batch_size], device)
        out = model(batch)
        losses.append(assignment_nll(out["log_assignment"], batch["gt_matches0"], batch["gt_matches1"]))
        for key, value in match_counts(out["matches0"], batch["gt_matches0"]).items():
            counts[key] += value
    model.train(was_training)
    precision, recall = precision_recall(counts)
    return {"loss": float(torch.cat(losses).mean()), "precision": precision, "recall": recall, **counts}


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(_as_tuple(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _as_tuple(value):
    return tuple(_as_tuple(v) for v in value) if isinstance(value, (list, tuple)) else value


def _distributed() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def train_matcher(model: Matcher, train_pairs: list[dict], out_dir: str | Path, config: TrainConfig,
                  val_pairs: list[dict] | None = None, device: str | torch.device | None = None,
                  resume: bool = True, stop_at: int | None = None, progress: bool = True) -> dict:
    """Train `model` on cached feature pairs, writing `out_dir/checkpoint.pt` (everything to
    resume exactly: model, optimizer, scheduler, step, RNG states, history) every
    `checkpoint_every` steps and at the end, `out_dir/history.json` (train loss and lr per step,
    validation loss / precision / recall every `val_every` steps) for plotting. An existing
    checkpoint is resumed, if it was written with the same `config` and matcher config (else
    ValueError naming the fields that differ: another run needs another `out_dir`). `stop_at`
    ends the run early at that step (an interruption). Returns the history."""
    from tqdm.auto import tqdm

    out_dir = Path(out_dir)
    device = torch.device(device) if device is not None else default_device()
    rank, world = _distributed()
    if config.batch_size % world:
        raise ValueError(f"batch_size {config.batch_size} is not divisible by the world size {world}")
    if len(train_pairs) == 0:
        raise ValueError("no training pairs")
    torch.manual_seed(config.seed)
    random.seed(config.seed)
    model.to(device)
    params = set_trainable(model, config)
    optimizer = torch.optim.Adam(parameter_groups(model, params, config))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config))
    history: dict = {"train": [], "val": []}
    step = 0
    checkpoint_path = out_dir / CHECKPOINT
    if resume and checkpoint_path.exists():
        state = io.load_checkpoint(checkpoint_path, RESUME_KEYS)
        io.check_same_config(checkpoint_path, state["train_config"], asdict(config), "train config")
        io.check_same_config(checkpoint_path, state["matcher_config"], asdict(model.config), "matcher config")
        load_matcher_state(model, state["model"], source=str(checkpoint_path), source_config=state["matcher_config"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, history = int(state["step"]), state["history"]
        _set_rng_state(state["rng"])
    net = model
    if world > 1 or (torch.distributed.is_available() and torch.distributed.is_initialized()):
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)

    def save():
        if rank != 0:
            return
        io.save_checkpoint(checkpoint_path, {
            "matcher_config": asdict(model.config), "train_config": asdict(config),
            "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "step": step, "rng": _rng_state(), "history": history})
        io.write_json(out_dir / HISTORY, history)

    end = config.steps if stop_at is None else min(stop_at, config.steps)
    bar = tqdm(total=config.steps, initial=step, disable=not progress or rank != 0, desc="train", leave=False)
    if val_pairs and rank == 0 and step == 0 and not history["val"]:   # the starting point of the curves
        history["val"].append({"step": 0, **evaluate(model, val_pairs, config.batch_size, device)})
    train_mode(model)
    while step < end:
        picked = batch_indices(step, len(train_pairs), config.batch_size, config.seed)[rank::world]
        batch = collate_pairs([train_pairs[i] for i in picked], device)
        out = net(batch)
        loss = assignment_nll(out["log_assignment"], batch["gt_matches0"], batch["gt_matches1"]).mean()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss {float(loss)} at step {step} (pairs {picked.tolist()})")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
        optimizer.step()
        history["train"].append({"step": step, "loss": float(loss.detach()), "lr": optimizer.param_groups[0]["lr"]})
        scheduler.step()
        step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        if val_pairs and rank == 0 and (step % config.val_every == 0 or step == config.steps):
            history["val"].append({"step": step, **evaluate(model, val_pairs, config.batch_size, device)})
            train_mode(model)
        if step % config.checkpoint_every == 0 or step == end:
            save()
    bar.close()
    if step == end:
        save()
    return history


def load_trained(path: str | Path, allow_2d_into_3d: bool = False, config: MatcherConfig | None = None) -> Matcher:
    """A matcher from a checkpoint written by `train_matcher` (its own config unless `config`
    names another variant to load it into)."""
    state = io.load_checkpoint(path, ("matcher_config", "model"))
    saved = config_from_dict(state["matcher_config"])
    model = Matcher(config or saved, pretrained=False)
    load_matcher_state(model, state["model"], allow_2d_into_3d=allow_2d_into_3d, source=str(path),
                       source_config=state["matcher_config"])
    return model.eval()


# ---------------------------------------------------------------------------------------------
# The paper's variants, trained and cached under runs/<scale>/matcher/ (for the notebooks)


@dataclass(frozen=True)
class Variant:
    """One matcher of the paper's comparison (Sec. 4.3): its 3D input and its stage-2 data."""

    name: str
    signal_encoding: str = "none"        # "none" (SG-Finetuned), "raw" (SG + 3D), "pe" (LFM-3D)
    signal: str | None = None            # "nocs" | "inverse_depth"
    category: str | None = None          # class-specific; None: generic (every seen category)
    source: str | None = None            # lfm3d.signals.make_source spec; None: the estimator
                                         # ("nocs_net" / "depth_net"), as the paper trains

    @property
    def source_spec(self) -> str | None:
        if self.signal is None:
            return None
        return self.source or ("nocs_net" if self.signal == "nocs" else "depth_net")


def paper_variants(nocs_class: str = "shoe", depth_class: str = "camera") -> tuple[Variant, ...]:
    """The stage-2 models of Fig. 4 and Table 1: 2D finetuned (class-specific x2, generic), +3D
    without PE and LFM-3D for a NOCS class and a depth class, generic LFM-3D with depth."""
    return (Variant(f"SG-Finetuned ({nocs_class})", category=nocs_class),
            Variant(f"SG-Finetuned ({depth_class})", category=depth_class),
            Variant("SG-Finetuned (generic)"),
            Variant(f"SG + NOCS ({nocs_class})", "raw", "nocs", nocs_class),
            Variant(f"LFM-3D NOCS ({nocs_class})", "pe", "nocs", nocs_class),
            Variant(f"SG + MDE ({depth_class})", "raw", "inverse_depth", depth_class),
            Variant(f"LFM-3D MDE ({depth_class})", "pe", "inverse_depth", depth_class),
            Variant("LFM-3D MDE (generic)", "pe", "inverse_depth", None))


def reference_variants(nocs_class: str = "shoe") -> tuple[Variant, ...]:
    """Beyond the paper: LFM-3D trained and evaluated with the rendered (exact) NOCS, the upper
    bound of what the 3D input can add, and the model of the signal-noise curve."""
    return (Variant(f"LFM-3D NOCS ({nocs_class}, rendered NOCS)", "pe", "nocs", nocs_class, source="oracle_nocs"),)


def all_variants() -> tuple[Variant, ...]:
    """Every stage-2 model `make figures` trains: `paper_variants()` + `reference_variants()`."""
    return paper_variants() + reference_variants()


def category_features(scale, split: str, category: str, progress: bool = True) -> list[dict]:
    """Feature pairs with ground truth (no signal) of the data engine's `split` pairs of
    `category`, `scale.train.max_keypoints` per image for "train" and
    `scale.features.max_keypoints` for "test"; cached under runs/<scale>/matcher/features/."""
    from . import data
    from .scales import get_scale, run_dir

    S = get_scale(scale)
    config = data.pair_config(S, split, [category])
    keypoints = S.train.max_keypoints if split == "train" else S.features.max_keypoints
    key = io.params_key({"pairs": config.params(), "extractor": S.features.extractor, "max_keypoints": keypoints,
                         "labels": labels_params()})
    path = run_dir(S, "matcher", "features") / f"{split}-{category}-{key}.npz"
    return cached_feature_pairs(path, lambda: build_feature_pairs(
        data.ensure_pairs(S, split, [category], progress=progress), S.features.extractor, None, keypoints, progress))


def category_signals(scale, split: str, category: str, spec: str, progress: bool = True) -> list[dict]:
    """`signal0/1` at the keypoints of `category_features` from the source `spec`
    (`signals.make_source`, e.g. "nocs_net", "depth_net", "oracle_nocs"); cached."""
    from . import data, signals
    from .scales import get_scale, run_dir

    S = get_scale(scale)
    pairs = category_features(S, split, category, progress)
    source = signals.make_source(spec, S, category)
    config = data.pair_config(S, split, [category])
    key = io.params_key({"pairs": config.params(), "features": len(pairs), "spec": spec,
                         "keypoints": S.train.max_keypoints if split == "train" else S.features.max_keypoints,
                         "source": str(getattr(source, "folder", repr(source)))})
    path = run_dir(S, "matcher", "signals") / f"{split}-{category}-{spec}-{key}.npz"

    def build():
        from tqdm.auto import tqdm

        dataset = data.ensure_pairs(S, split, [category], progress=progress)
        out = []
        for i in tqdm(range(len(pairs)), desc=f"signals {spec}", disable=not progress, leave=False):
            views = signals.pair_views(dataset[i])
            out.append({f"signal{side}": keypoint_signal(*source(view), pairs[i][f"keypoints{side}"])
                        for side, view in zip("01", views)})
        return out

    return cached_feature_pairs(path, build)


def variant_pairs(scale, variant: Variant, split: str = "train", progress: bool = True) -> list[dict]:
    """The feature pairs a variant trains (or is evaluated) on, with its signal."""
    from .shapes import SEEN_CATEGORIES

    out = []
    for category in [variant.category] if variant.category else list(SEEN_CATEGORIES):
        pairs = category_features(scale, split, category, progress)
        if variant.signal is not None:
            sig = category_signals(scale, split, category, variant.source_spec, progress)
            pairs = [{**p, **q} for p, q in zip(pairs, sig)]
        out += pairs
    return out


def holdout(pairs: list[dict], fraction: float = 0.05, seed: int = 0) -> tuple[list[dict], list[dict]]:
    """(train, validation): a fixed random `fraction` of the training pairs held out for the
    validation curves (never the test pairs)."""
    order = np.random.default_rng(seed).permutation(len(pairs))
    n_val = max(1, int(round(fraction * len(pairs)))) if len(pairs) > 1 else 0
    return [pairs[i] for i in sorted(order[n_val:])], [pairs[i] for i in sorted(order[:n_val])]


def _train_cached(scale, name: str, config: MatcherConfig, train_config: TrainConfig, pairs: list[dict],
                  params: dict, init: str | Path | None, progress: bool) -> Path:
    """Train (or resume, or reuse) one model under runs/<scale>/matcher/<name>-<key>/."""
    from .scales import run_dir

    key = io.params_key({**params, "matcher": asdict(config), "train": asdict(train_config),
                         "labels": labels_params(), "init": str(init) if init else None})
    folder = run_dir(scale, "matcher", f"{name}-{key}")
    done = folder / "model.pt"
    if done.exists():
        return done
    torch.manual_seed(train_config.seed)
    model = Matcher(config)
    if init is not None:
        state = io.load_checkpoint(init, ("matcher_config", "model"))
        load_matcher_state(model, state["model"], allow_2d_into_3d=True, source=str(init),
                           source_config=state["matcher_config"])
    train, val = holdout(pairs, seed=train_config.seed)
    history = train_matcher(model, train, folder, train_config, val, progress=progress)
    io.save_checkpoint(done, {"matcher_config": asdict(config), "model": model.cpu().state_dict(),
                              "history": history, "params": params})
    return done


def ensure_stage1(scale, progress: bool = True) -> Path | None:
    """Stage 1 (Sec. 3.2, "Multi-stage training"): the 2D matcher trained from scratch on
    homography pairs, then on rendered pairs of every seen category (our stand-in for
    SG-MegaDepth). The `lightglue` backbone has it for free (its pretrained weights): None.
    Returns the checkpoint path (cached)."""
    from . import data
    from .matcher import matcher_config_from_scale
    from .scales import get_scale, run_dir
    from .shapes import SEEN_CATEGORIES

    S = get_scale(scale)
    config = matcher_config_from_scale(S)
    if config.backbone == "lightglue":
        return None
    homography = data.ensure_homography_pairs(S, progress=progress)
    h_key = io.params_key({"pairs": homography.params, "extractor": S.features.extractor, "labels": labels_params(),
                           "max_keypoints": S.train.max_keypoints})
    h_pairs = cached_feature_pairs(run_dir(S, "matcher", "features") / f"homography-{h_key}.npz",
                                   lambda: build_homography_feature_pairs(homography, S.features.extractor,
                                                                          S.train.max_keypoints, progress))
    homography_ckpt = _train_cached(S, "stage1-homography", config, train_config_from_scale(S, "homography"),
                                    h_pairs, {"pairs": h_key}, None, progress)
    rendered = [p for c in SEEN_CATEGORIES for p in category_features(S, "train", c, progress)]
    return _train_cached(S, "stage1-rendered", config, train_config_from_scale(S, "stage1"), rendered,
                         {"categories": list(SEEN_CATEGORIES)}, homography_ckpt, progress)


def ensure_variant(scale, variant: Variant, progress: bool = True) -> Path:
    """Stage 2: `variant` finetuned from stage 1 on its class (or every seen class), with its
    3D branch starting at zero. Returns the checkpoint path (cached); `load_trained` reads it."""
    from .matcher import matcher_config_from_scale
    from .signals import SIGNAL_DIMS

    S = scale
    signal_dim = SIGNAL_DIMS[variant.signal] if variant.signal else 3
    config = matcher_config_from_scale(S, signal_encoding=variant.signal_encoding, signal_dim=signal_dim)
    init = ensure_stage1(S, progress)
    pairs = variant_pairs(S, variant, "train", progress)
    slug = "".join(c if c.isalnum() else "-" for c in variant.name.lower()).strip("-")
    return _train_cached(S, f"stage2-{slug}", config, train_config_from_scale(S, "stage2"), pairs,
                         {"variant": asdict(variant)}, init, progress)


def stage1_or_pretrained(scale, progress: bool = True) -> Matcher:
    """The 2D model before finetuning ("SG-MegaDepth" stand-in): stage 1, or the pretrained
    LightGlue for the lightglue backbone."""
    from .matcher import matcher_config_from_scale

    path = ensure_stage1(scale, progress)
    return Matcher(matcher_config_from_scale(scale)).eval() if path is None else load_trained(path)


def pair_matcher(model: Matcher, source=None, device: str | torch.device = "cpu"):
    """The matcher as `evaluate`'s callable `match(pair, feats0, feats1) -> (matches0,
    matching_scores0)` (numpy); `source` is the 3D signal source of a 3D model
    (`lfm3d.signals`, view -> (map, valid)), looked up at the keypoints like in training."""
    from .signals import pair_views

    model = model.eval().to(device)
    if model.config.uses_signal and source is None:
        raise ValueError(f"the matcher uses a {model.config.signal_encoding!r} 3D signal: give its source")

    @torch.no_grad()
    def match(pair: dict, feats0: dict, feats1: dict):
        item = {}
        views = pair_views(pair)
        for side, feats, view in zip("01", (feats0, feats1), views):
            item.update({f"{k}{side}": v for k, v in feats.items() if k in ("keypoints", "scores", "descriptors")})
            h, w = view["rgb"].shape[:2]
            item[f"image_size{side}"] = np.array([w, h], np.float32)
            if model.config.uses_signal:
                item[f"signal{side}"] = keypoint_signal(*source(view), feats["keypoints"])
        out = model(collate_pairs([item], device))
        return out["matches0"][0].cpu().numpy(), out["matching_scores0"][0].cpu().numpy()

    return match


# ---------------------------------------------------------------------------------------------
# Command line (torchrun)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Train the LFM-3D matcher on cached feature pairs.")
    parser.add_argument("--pairs", required=True, help="npz written by save_feature_pairs")
    parser.add_argument("--val-pairs", default=None)
    parser.add_argument("--out", required=True)
    parser.add_argument("--matcher", default="{}", help="MatcherConfig fields as JSON")
    parser.add_argument("--train", default="{}", help="TrainConfig fields as JSON")
    parser.add_argument("--init", default=None, help="checkpoint to start from (a 2D one into a 3D model is allowed)")
    parser.add_argument("--device", default=None)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1 or "LOCAL_RANK" in os.environ
    device = torch.device(args.device) if args.device else default_device()
    if distributed:
        backend = "nccl" if device.type == "cuda" else "gloo"
        torch.distributed.init_process_group(backend)
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
            torch.cuda.set_device(device)
    try:
        matcher_config = config_from_dict(json.loads(args.matcher))
        train_config = replace(TrainConfig(), **json.loads(args.train))
        torch.manual_seed(train_config.seed)        # the same initial weights on every rank
        model = Matcher(matcher_config)
        if args.init:
            state = io.load_checkpoint(args.init, ("matcher_config", "model"))
            load_matcher_state(model, state["model"], allow_2d_into_3d=True, source=args.init,
                               source_config=state["matcher_config"])
        val = load_feature_pairs(args.val_pairs) if args.val_pairs else None
        train_matcher(model, load_feature_pairs(args.pairs), args.out, train_config, val, device=device,
                      progress=not distributed)
    finally:
        if distributed:
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
