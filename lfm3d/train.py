"""Training of the LFM-3D matcher (paper Sec. 3.2 "Multi-stage training" and Sec. 4.2):
the NLL of the ground-truth partial assignment, Adam with the paper's schedule shape, and a loop
over feature pairs (`lfm3d.featurepairs`) with exact resume; `load_trained(path)` reads a
trained model and `pair_matcher(model, source)` makes it the callable `lfm3d.evaluation` takes.
The paper's variants and their caches are in `lfm3d.experiments.matchers`.

Multi-GPU: `torchrun --nproc_per_node=K -m lfm3d.train --pairs pairs.npz --out DIR ...`
(DDP; each rank takes its share of every batch; gloo on CPU, NCCL on CUDA).
"""
from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from . import io, metrics
from .featurepairs import collate_pairs, keypoint_signal, load_feature_pairs, pair_views
from .matcher import MaskedBatchNorm1d, Matcher, MatcherConfig, autocast, config_from_dict, load_matcher_state

TRAINABLE = ("all", "3d_top")
CHECKPOINT = "checkpoint.pt"
MODEL = "model.pt"              # the trained model `main` writes: {"matcher_config", "model", "history"}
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
    bf16: bool = False              # forward in bfloat16 autocast (`matcher.autocast`; the loss in float32)
    # Stop at the validation plateau: after `patience` validations in a row without a new lowest
    # validation loss the run ends, and the model takes the weights of that lowest one (the
    # schedule stays the one of `steps`). 0: every step, the last weights.
    patience: int = 0

    def __post_init__(self):
        if self.trainable not in TRAINABLE:
            raise ValueError(f"trainable must be one of {TRAINABLE}, got {self.trainable!r}")
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.patience < 0:
            raise ValueError(f"patience must be >= 0, got {self.patience}")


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


# ---------------------------------------------------------------------------------------------
# Data


# ---------------------------------------------------------------------------------------------
# Cached feature pairs from rendered and homography pairs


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
def validate(model: Matcher, pairs: list[dict], batch_size: int = 8,
             device: str | torch.device | None = None, bf16: bool = False) -> dict[str, float]:
    """Mean loss, match precision and recall pooled over `pairs` (`metrics.pooled_precision_recall`
    of the pooled counts: precision NaN when nothing is predicted); `bf16`: the forward in
    bfloat16 autocast."""
    device = device or next(model.parameters()).device
    was_training = model.training
    model.eval()
    losses, counts = [], {"predicted": 0, "correct": 0, "gt": 0}
    for start in range(0, len(pairs), batch_size):
        batch = collate_pairs(pairs[start:start + batch_size], device)
        with autocast(device, bf16):
            out = model(batch)
        losses.append(assignment_nll(out["log_assignment"], batch["gt_matches0"], batch["gt_matches1"]))
        c = metrics.match_counts(out["matches0"].cpu().numpy().ravel(), batch["gt_matches0"].cpu().numpy().ravel())
        for key, value in c.items():     # padded keypoints are labelled -2: not counted
            counts[key] += value
    model.train(was_training)
    precision, recall = metrics.pooled_precision_recall(counts)
    return {"loss": float(torch.cat(losses).mean()), "precision": precision, "recall": recall, **counts}


def lowest_validation(val: list[dict]) -> dict | None:
    """The validation record of lowest loss (the first of equals); None when there is none."""
    return min(val, key=lambda v: v["loss"]) if val else None


def plateaued(val: list[dict], patience: int) -> bool:
    """Whether the last `patience` validations of `val` brought no new lowest loss (never for
    patience 0)."""
    best = lowest_validation(val)
    return patience > 0 and best is not None and len(val) - 1 - val.index(best) >= patience


def _rng_state() -> dict:
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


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
    ends the run early at that step (an interruption). With `config.patience` the run also ends
    at the validation plateau (`plateaued`), and `model` ends with the weights of the lowest
    validation loss (kept in the checkpoint beside the last ones). Returns the history. Torch's random
    generator runs seeded by `config.seed` inside and is restored after: the caller's random
    state is left as it was."""
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(config.seed)
        return _train_matcher(model, train_pairs, Path(out_dir), config, val_pairs, device, resume, stop_at, progress)


def _train_matcher(model: Matcher, train_pairs: list[dict], out_dir: Path, config: TrainConfig,
                   val_pairs: list[dict] | None, device, resume: bool, stop_at: int | None, progress: bool) -> dict:
    """`train_matcher` inside its seeded random state."""
    device = torch.device(device) if device is not None else default_device()
    rank, world = _distributed()
    if config.batch_size % world:
        raise ValueError(f"batch_size {config.batch_size} is not divisible by the world size {world}")
    if len(train_pairs) == 0:
        raise ValueError("no training pairs")
    if config.patience and not val_pairs:
        raise ValueError(f"patience {config.patience} stops at the validation plateau: give validation pairs")
    model.to(device)
    params = set_trainable(model, config)
    optimizer = torch.optim.Adam(parameter_groups(model, params, config))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, config))
    history: dict = {"train": [], "val": []}
    step, best = 0, None        # best: the weights of the lowest validation loss (with a patience)
    checkpoint_path = out_dir / CHECKPOINT
    if resume and checkpoint_path.exists():
        state = io.load_checkpoint(checkpoint_path, RESUME_KEYS)
        io.check_same_config(checkpoint_path, state["train_config"], asdict(config), "train config")
        io.check_same_config(checkpoint_path, state["matcher_config"], asdict(model.config), "matcher config")
        load_matcher_checkpoint(model, checkpoint_path, state=state)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, history = int(state["step"]), state["history"]
        best = state.get("best")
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
            "scheduler": scheduler.state_dict(), "step": step, "rng": _rng_state(), "history": history,
            **({"best": best} if best is not None else {})})
        io.write_json(out_dir / HISTORY, history)

    def validated() -> bool:
        """Validate (rank 0); with a patience, every rank keeps its weights at a new lowest loss.
        Returns whether the plateau is reached (the same answer on every rank)."""
        nonlocal best
        if rank == 0:
            history["val"].append({"step": step, **validate(model, val_pairs, config.batch_size, device, config.bf16)})
        flags = torch.tensor([int(rank == 0 and lowest_validation(history["val"]) is history["val"][-1]),
                              int(rank == 0 and plateaued(history["val"], config.patience))], device=device)
        if world > 1:
            torch.distributed.broadcast(flags, 0)
        if config.patience and flags[0]:
            best = {k: v.detach().clone() for k, v in model.state_dict().items()}
        return bool(flags[1])

    end = config.steps if stop_at is None else min(stop_at, config.steps)
    stopped = plateaued(history["val"], config.patience)    # a resumed run that had stopped
    if stopped:
        end = step
    bar = tqdm(total=config.steps, initial=step, disable=not progress or rank != 0, desc="train", leave=False)
    if val_pairs and step == 0 and not history["val"] and validated():   # the starting point of the curves
        end, stopped = step, True
    train_mode(model)
    while step < end:
        picked = batch_indices(step, len(train_pairs), config.batch_size, config.seed)[rank::world]
        batch = collate_pairs([train_pairs[i] for i in picked], device)
        with autocast(device, config.bf16):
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
        if val_pairs and (step % config.val_every == 0 or step == config.steps):
            if validated():
                end, stopped = step, True
            train_mode(model)
        if step % config.checkpoint_every == 0 or step == end:
            save()
    bar.close()
    if step == end:
        save()
    if config.patience and (step == config.steps or stopped):
        load_matcher_state(model, best, source=f"{checkpoint_path} (best)", source_config=asdict(model.config))
    return history


def save_trained(path: str | Path, model: Matcher, history: dict, **extra) -> Path:
    """Write a trained matcher as `load_trained` reads it: {"matcher_config", "model" (on the CPU),
    "history", **extra}."""
    return io.save_checkpoint(path, {"matcher_config": asdict(model.config), "model": model.cpu().state_dict(),
                                     "history": history, **extra})


def load_trained(path: str | Path, allow_2d_into_3d: bool = False, config: MatcherConfig | None = None) -> Matcher:
    """A matcher from a checkpoint written by `train_matcher` (its own config unless `config`
    names another variant to load it into)."""
    state = io.load_checkpoint(path, ("matcher_config", "model"))
    model = Matcher(config or config_from_dict(state["matcher_config"]), pretrained=False)
    load_matcher_checkpoint(model, path, allow_2d_into_3d, state)
    return model.eval()


def load_matcher_checkpoint(model: Matcher, path: str | Path, allow_2d_into_3d: bool = False,
                            state: dict | None = None) -> dict:
    """Load the weights of a checkpoint (`train_matcher`'s or a finished model's: {"model",
    "matcher_config", ...}; `state` when already read) into `model`, checked against its config
    (`matcher.load_matcher_state`); returns the checkpoint dict. The one way a checkpoint
    enters a model."""
    state = state if state is not None else io.load_checkpoint(path, ("model", "matcher_config"))
    load_matcher_state(model, state["model"], allow_2d_into_3d=allow_2d_into_3d, source=str(path),
                       source_config=state["matcher_config"])
    return state


def pair_matcher(model: Matcher, source=None, device: str | torch.device = "cpu", bf16: bool = False):
    """The matcher as `lfm3d.evaluation`'s callable `match(pair, feats0, feats1) -> (matches0,
    matching_scores0)` (numpy); `source` is the 3D signal source of a 3D model
    (`lfm3d.signals`, view -> (map, valid)), looked up at the keypoints like in training;
    `bf16`: the forward in bfloat16 autocast."""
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
        with autocast(device, bf16):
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
            load_matcher_checkpoint(model, args.init, allow_2d_into_3d=True)
        val = load_feature_pairs(args.val_pairs) if args.val_pairs else None
        history = train_matcher(model, load_feature_pairs(args.pairs), args.out, train_config, val, device=device,
                                progress=not distributed)
        if _distributed()[0] == 0:      # the model as trained: with a patience, the lowest validation loss's weights
            save_trained(Path(args.out) / MODEL, model, history)
    finally:
        if distributed:
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
