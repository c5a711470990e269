"""The networks behind the 3D signal estimators (paper Sec. 4.2): a U-Net in the spirit of
Imagen's, its losses (masked L1 for NOCS, the scale-and-shift-invariant loss of MiDaS for
inverse depth) and a resumable training loop over crops (`signaldata.render_crops`, or
`signals.training_crops` of views you have).
`signals.NetworkSource` turns a trained net into a signal source.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from tqdm.auto import tqdm

from .io import check_same_config, load_checkpoint, save_checkpoint


@dataclass(frozen=True)
class UNetConfig:
    """A convolutional U-Net in the spirit of Imagen's (residual blocks, GroupNorm, SiLU, self-
    attention at the coarsest level). width: base channels; mults: channel multiplier per level
    (len(mults)-1 downsamplings); blocks: residual blocks per level; heads: attention heads
    at the bottleneck (0 = none); out_channels: V (+1 with a mask head); mask_input: the
    background of the crop (outside the given mask) is replaced by grey before the network
    (a mask head then only matters for views given without a mask); coord_input: two channels of
    the pixel's position in the crop (x, y in [-0.5, 0.5]) are added to the input (CoordConv)."""

    out_channels: int = 3
    width: int = 16
    mults: tuple[int, ...] = (1, 2, 4)
    blocks: int = 1
    heads: int = 0
    mask_head: bool = False
    mask_input: bool = False
    coord_input: bool = False


def _norm(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c) if c % min(8, c) == 0 else 1, c)


class ResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.body = nn.Sequential(_norm(c_in), nn.SiLU(), nn.Conv2d(c_in, c_out, 3, padding=1),
                                  _norm(c_out), nn.SiLU(), nn.Conv2d(c_out, c_out, 3, padding=1))
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1)

    def forward(self, x):
        return self.skip(x) + self.body(x)


class SelfAttention(nn.Module):
    def __init__(self, c: int, heads: int):
        super().__init__()
        self.norm, self.attn = _norm(c), nn.MultiheadAttention(c, heads, batch_first=True)

    def forward(self, x):
        B, C, H, W = x.shape
        t = self.norm(x).flatten(2).transpose(1, 2)             # (B, HW, C)
        return x + self.attn(t, t, t, need_weights=False)[0].transpose(1, 2).reshape(B, C, H, W)


class UNet(nn.Module):
    """image (B,3,S,S) float in [0,1] -> (B, out_channels, S, S); S divisible by 2^(levels-1)."""

    def __init__(self, cfg: UNetConfig):
        super().__init__()
        self.cfg = cfg
        chans = [cfg.width * m for m in cfg.mults]
        self.stem = nn.Conv2d(3 + 2 * cfg.coord_input, chans[0], 3, padding=1)
        self.down, self.pool = nn.ModuleList(), nn.ModuleList()
        c = chans[0]
        for i, ch in enumerate(chans):
            self.down.append(nn.Sequential(*[ResBlock(c if b == 0 else ch, ch) for b in range(cfg.blocks)]))
            c = ch
            if i < len(chans) - 1:
                self.pool.append(nn.Conv2d(ch, ch, 3, stride=2, padding=1))
        mid = [ResBlock(c, c)] + ([SelfAttention(c, cfg.heads)] if cfg.heads else []) + [ResBlock(c, c)]
        self.mid = nn.Sequential(*mid)
        self.up = nn.ModuleList()
        for i in reversed(range(len(chans) - 1)):
            ch = chans[i]
            self.up.append(nn.ModuleDict({
                "conv": nn.Conv2d(c, ch, 3, padding=1),
                "blocks": nn.Sequential(*[ResBlock(2 * ch if b == 0 else ch, ch) for b in range(cfg.blocks)])}))
            c = ch
        self.head = nn.Sequential(_norm(c), nn.SiLU(), nn.Conv2d(c, cfg.out_channels + cfg.mask_head, 1))

    @property
    def factor(self) -> int:
        return 2 ** (len(self.cfg.mults) - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x - 0.5
        if self.cfg.coord_input:
            B, _, H, W = x.shape
            ys = torch.linspace(-0.5, 0.5, H, dtype=x.dtype, device=x.device)[:, None].expand(H, W)
            xs = torch.linspace(-0.5, 0.5, W, dtype=x.dtype, device=x.device)[None, :].expand(H, W)
            x = torch.cat([x, torch.stack([xs, ys]).expand(B, 2, H, W)], 1)
        x = self.stem(x)
        skips = []
        for i, block in enumerate(self.down):
            x = block(x)
            if i < len(self.pool):
                skips.append(x)
                x = self.pool[i](x)
        x = self.mid(x)
        for up in self.up:
            x = up["conv"](F.interpolate(x, scale_factor=2, mode="nearest"))
            x = up["blocks"](torch.cat([x, skips.pop()], 1))
        return self.head(x)


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def align_scale_shift(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image least squares (s, t) = argmin sum_mask (s*pred + t - target)^2 (Ranftl et al.,
    MiDaS, Eq. 4). pred, target: (B,H,W); mask: (B,H,W) bool -> s, t: (B,). A constant prediction
    gets s = 0, t = mean(target)."""
    m = mask.to(pred.dtype)
    n = m.sum((1, 2)).clamp_min(1)
    mp, mt = (m * pred).sum((1, 2)) / n, (m * target).sum((1, 2)) / n
    dp, dt = (pred - mp[:, None, None]) * m, (target - mt[:, None, None]) * m
    var = (dp * dp).sum((1, 2))
    s = torch.where(var > 1e-12 * n, (dp * dt).sum((1, 2)) / var.clamp_min(1e-30), torch.zeros_like(var))
    return s, mt - s * mp


def ssi_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Scale-and-shift-invariant loss for inverse depth (MiDaS, Ranftl et al. 2020): the target is
    normalized per image (minus its masked median, divided by its mean absolute deviation), the
    prediction aligned to it by least squares (`align_scale_shift`), then the masked mean squared
    residual. pred, target: (B,H,W); mask: (B,H,W) bool -> scalar."""
    m = mask.to(pred.dtype)
    n = m.sum((1, 2)).clamp_min(1)
    med = torch.stack([t[k].median() if k.any() else t.new_zeros(()) for t, k in zip(target, mask)])
    scale = ((target - med[:, None, None]).abs() * m).sum((1, 2)) / n
    tn = (target - med[:, None, None]) / scale.clamp_min(1e-6)[:, None, None]
    s, t = align_scale_shift(pred, tn.detach(), mask)
    res = (s[:, None, None] * pred + t[:, None, None] - tn) * m
    return (res * res).sum() / m.sum().clamp_min(1)


def nocs_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, kind: str = "l1") -> torch.Tensor:
    """Masked NOCS regression loss. pred, target: (B,3,H,W); mask (B,H,W) bool -> scalar.
    kind "l1": mean |pred - target| per channel; "l2": mean Euclidean distance per pixel (the
    evaluated error itself)."""
    m = mask[:, None].to(pred.dtype)
    diff = (pred - torch.nan_to_num(target)) * m
    if kind == "l1":
        return diff.abs().sum() / (3 * m.sum()).clamp_min(1)
    if kind == "l2":
        return (diff.square().sum(1) + 1e-8).sqrt().mul(m[:, 0]).sum() / m.sum().clamp_min(1)
    raise ValueError(f"unknown NOCS loss {kind!r}; choose 'l1' or 'l2'")


@dataclass(frozen=True)
class NetTrainConfig:
    steps: int = 2000
    batch_size: int = 16
    lr: float = 2e-3                 # AdamW, cosine decay to 5% over `steps`
    weight_decay: float = 1e-4
    mask_weight: float = 0.2         # BCE weight of the optional mask head
    color_jitter: float = 0.2        # random per-image brightness/contrast (+-) during training
    channel_jitter: float = 0.1      # random per-channel gain (+-): colour casts
    loss: str = "l1"                 # NOCS loss (`nocs_loss`); inverse depth always `ssi_loss`
    checkpoint_every: int = 200
    seed: int = 0


def network_input(net: UNet, rgb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """rgb (B,3,S,S) in [0,1], mask (B,S,S) bool -> the net's input: grey (0.5) outside the mask
    when the net was built with `mask_input`, else rgb unchanged."""
    if not net.cfg.mask_input:
        return rgb
    return torch.where(mask[:, None], rgb, torch.full_like(rgb, 0.5))


def signal_loss(net: UNet, signal: str, rgb: torch.Tensor, target: torch.Tensor, mask: torch.Tensor,
                mask_weight: float = 0.2, nocs_kind: str = "l1") -> torch.Tensor:
    """Loss of a batch: rgb (B,3,S,S) in [0,1], target (B,V,S,S), mask (B,S,S) bool. NOCS: masked
    `nocs_loss` of `nocs_kind`; inverse depth: `ssi_loss`; plus BCE of the mask head when there is one."""
    y = net(network_input(net, rgb, mask))
    V = net.cfg.out_channels                    # the signal's channels (a mask head adds one more)
    loss = nocs_loss(y[:, :V], target, mask, nocs_kind) if signal == "nocs" else ssi_loss(y[:, 0], target[:, 0], mask)
    if net.cfg.mask_head:
        loss = loss + mask_weight * F.binary_cross_entropy_with_logits(y[:, V], mask.float())
    return loss


def _lr_at(step: int, cfg: NetTrainConfig) -> float:
    return float(cfg.lr * (0.05 + 0.95 * 0.5 * (1 + np.cos(np.pi * min(step, cfg.steps) / max(cfg.steps, 1)))))


def train_network(net: UNet, signal: str, data: dict[str, np.ndarray], cfg: NetTrainConfig,
                  checkpoint: str | Path | None = None, progress: bool = True,
                  until: int | None = None) -> list[float]:
    """Train `net` on `data` (from `training_crops`) for `cfg.steps` AdamW steps of random batches.
    With `checkpoint`, saves {model, optimizer, step, rng, losses} every `checkpoint_every` steps
    and at the end, and resumes from it when it exists (an interrupted run continues exactly;
    a checkpoint written with another `cfg` is a ValueError naming the fields that differ).
    `until` stops early at that step (a run split in parts). Returns the loss of every step so far."""
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng, gen = np.random.default_rng(cfg.seed), torch.Generator().manual_seed(cfg.seed)
    step, losses = 0, []
    if checkpoint is not None and Path(checkpoint).exists():
        state = load_checkpoint(checkpoint, ("model", "optimizer", "step", "losses", "rng", "config"))
        check_same_config(checkpoint, state["config"], asdict(cfg), "train config")
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        step, losses = int(state["step"]), list(state["losses"])
        rng.bit_generator.state = state["rng"]["numpy"]
        gen.set_state(state["rng"]["torch"])

    def save():
        if checkpoint is not None:
            save_checkpoint(checkpoint, {"model": net.state_dict(), "optimizer": opt.state_dict(),
                                         "step": step, "losses": losses, "config": asdict(cfg),
                                         "rng": {"numpy": rng.bit_generator.state, "torch": gen.get_state()}})

    rgb_all = torch.from_numpy(data["rgb"]).permute(0, 3, 1, 2)          # (N,3,S,S) uint8
    tgt_all = torch.from_numpy(data["target"]).permute(0, 3, 1, 2)       # (N,V,S,S)
    msk_all = torch.from_numpy(data["mask"])
    device = next(net.parameters()).device      # batches go where the net is (CPU or CUDA)
    net.train()
    bar = tqdm(total=cfg.steps, initial=step, desc=f"train {signal}", disable=not progress, mininterval=2)
    stop = cfg.steps if until is None else min(until, cfg.steps)
    while step < stop:
        idx = torch.from_numpy(rng.integers(0, len(rgb_all), cfg.batch_size))
        x = rgb_all[idx].to(device).float() / 255.0
        if cfg.color_jitter:
            j = cfg.color_jitter
            gain = 1 + (torch.rand(len(x), 1, 1, 1, generator=gen).to(device) * 2 - 1) * j
            bias = (torch.rand(len(x), 1, 1, 1, generator=gen).to(device) * 2 - 1) * j / 2
            x = ((x - 0.5) * gain + 0.5 + bias).clamp(0, 1)
        if cfg.channel_jitter:
            x = (x * (1 + (torch.rand(len(x), 3, 1, 1, generator=gen).to(device) * 2 - 1) * cfg.channel_jitter)).clamp(0, 1)
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, cfg)
        loss = signal_loss(net, signal, x, tgt_all[idx].to(device), msk_all[idx].to(device), cfg.mask_weight, cfg.loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        losses.append(float(loss.detach()))
        bar.update(1)
        bar.set_postfix(loss=f"{losses[-1]:.4f}", refresh=False)
        if step % cfg.checkpoint_every == 0 or step == stop:
            save()
    bar.close()
    net.eval()
    return losses
