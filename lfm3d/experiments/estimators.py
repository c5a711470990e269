"""The 3D signal estimators of a scale preset: the class-specific NOCS network and the
class-agnostic inverse-depth network (U-Nets of lfm3d.signalnet, sources of lfm3d.signals), trained once on the training instances'
views and cached as `Artefact`s; the sources by name; their evaluation against rendered truth.
"""
from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from lfm3d.io import load_checkpoint, load_npz, save_npz, write_json
from lfm3d.shapes import SEEN_CATEGORIES, UNSEEN_CATEGORIES
from lfm3d.signalnet import NetTrainConfig, UNet, UNetConfig, count_parameters, train_network
from lfm3d.signals import (SIGNAL_DIMS, ConstantSource, NetworkSource, NoisyOracle, Oracle, evaluate_source,
                           training_crops)

from .cache import Artefact, seeded
from .datasets import pairs_artefact, split_views
from .scales import Scale, get_scale

NETWORK_CODE = ("signals", "signalnet", "experiments.estimators", "experiments.datasets")


def net_config(scale: str | Scale, signal: str) -> UNetConfig:
    """The U-Net of a scale: `paper` is the paper's 28M-parameter class (NOCS, width 104)."""
    sig = get_scale(scale).signals
    return UNetConfig(out_channels=SIGNAL_DIMS[signal],
                      width=sig.nocs_width if signal == "nocs" else sig.depth_width,
                      mults=tuple(sig.mults), blocks=sig.blocks, heads=sig.heads,
                      mask_head=sig.mask_head and signal == "nocs", mask_input=sig.mask_input)


def train_config(scale: str | Scale) -> NetTrainConfig:
    S = get_scale(scale)
    sig = S.signals
    return NetTrainConfig(steps=sig.steps, batch_size=sig.batch_size, lr=sig.lr, seed=S.seed,
                       checkpoint_every=max(1, min(200, sig.steps)))


def network_artefact(scale: str | Scale, signal: str, categories: list[str]) -> Artefact:
    """The `signal` network trained on the training views of `categories`."""
    S = get_scale(scale)
    categories = list(categories)              # in training order: the pair set `split_views` reads
    params = {"signal": signal, "categories": categories, "net": asdict(net_config(S, signal)),
              "train": asdict(train_config(S)), "views": S.signals.train_views, "crop": S.signals.image_size,
              "seed": S.seed}
    name = f"{signal}-{'-'.join(categories) if signal == 'nocs' else 'seen'}"
    return Artefact(S.name, "signals", name, params, (pairs_artefact(S, "train", categories),), NETWORK_CODE)


def ensure_network(scale: str | Scale, signal: str, categories: list[str], progress: bool = True) -> NetworkSource:
    """Train (resuming a partial run) or reuse the `signal` network of `network_artefact`: its
    folder holds net.pt (checkpoint), crops.npz (training crops), mean_target.npy (NOCS: the
    mean-NOCS baseline), train.json (time, final loss)."""
    S = get_scale(scale)
    folder = network_artefact(S, signal, categories).folder
    with seeded(S.seed):
        net = UNet(net_config(S, signal))
    cfg = train_config(S)
    ckpt = folder / "net.pt"
    if ckpt.exists() and int(load_checkpoint(ckpt)["step"]) >= cfg.steps:
        state = load_checkpoint(ckpt)
        net.load_state_dict(state["model"])
        if not (folder / "train.json").exists():       # interrupted between the last save and the log
            write_json(folder / "train.json", {"seconds": None, "steps": int(state["step"]),
                                               "final_loss": float(np.mean(state["losses"][-20:])),
                                               "parameters": count_parameters(net), "note": "log rewritten on reuse"})
        return NetworkSource(net, signal, S.signals.image_size)
    crops_path = folder / "crops.npz"
    if crops_path.exists():
        data = load_npz(crops_path)
    else:
        views = split_views(S, "train", categories, S.signals.train_views, S.seed)
        data = training_crops(views, signal, S.signals.image_size)
        save_npz(crops_path, data)
    if signal == "nocs":
        np.save(folder / "mean_target.npy", np.nanmean(data["target"][data["mask"]], axis=0).astype(np.float32))
    t0 = time.perf_counter()
    losses = train_network(net, signal, data, cfg, ckpt, progress=progress)
    write_json(folder / "train.json", {"seconds": time.perf_counter() - t0, "views": len(data["rgb"]),
                                       "final_loss": float(np.mean(losses[-20:])), "steps": len(losses),
                                       "parameters": count_parameters(net)})
    return NetworkSource(net, signal, S.signals.image_size)


def ensure_nocs_net(scale: str | Scale, category: str = "shoe", progress: bool = True) -> NetworkSource:
    """The class-specific NOCS regressor of `category` (trained on its training instances)."""
    return ensure_network(scale, "nocs", [category], progress)


def ensure_depth_net(scale: str | Scale, progress: bool = True) -> NetworkSource:
    """The class-agnostic inverse-depth network (trained on every SEEN category)."""
    return ensure_network(scale, "inverse_depth", list(SEEN_CATEGORIES), progress)


def mean_nocs_baseline(scale: str | Scale, category: str = "shoe") -> ConstantSource:
    """The trivial NOCS baseline of a class's network: its training crops' mean NOCS everywhere."""
    ensure_nocs_net(scale, category, progress=False)
    folder = network_artefact(scale, "nocs", [category]).folder
    return ConstantSource(tuple(float(v) for v in np.load(folder / "mean_target.npy")), "nocs")


def source_artefact(spec: str, scale: str | Scale, category: str = "shoe") -> Artefact | None:
    """The artefact behind a source spec of `make_source` (None for the oracles)."""
    if spec == "nocs_net":
        return network_artefact(scale, "nocs", [category])
    if spec == "depth_net":
        return network_artefact(scale, "inverse_depth", list(SEEN_CATEGORIES))
    return None


def make_source(spec: str, scale: str | Scale = "small", category: str = "shoe", **kwargs):
    """A source by name: "oracle_nocs", "oracle_depth", "noisy_nocs", "noisy_depth" (kwargs:
    sigma, outlier_fraction, seed), "nocs_net", "depth_net"."""
    if spec in ("oracle_nocs", "oracle_depth"):
        return Oracle("nocs" if spec.endswith("nocs") else "inverse_depth")
    if spec in ("noisy_nocs", "noisy_depth"):
        return NoisyOracle("nocs" if spec.endswith("nocs") else "inverse_depth", **kwargs)
    if spec == "nocs_net":
        return ensure_nocs_net(scale, category)
    if spec == "depth_net":
        return ensure_depth_net(scale)
    raise ValueError(f"unknown signal source {spec!r}")


def evaluate_nocs(scale: str | Scale, category: str = "shoe", source=None) -> dict[str, dict]:
    """NOCS error (cm) of the category's net on `eval_views` views of unseen (test) instances and
    of training instances, beside the mean-NOCS baseline: {row name: metrics}."""
    S = get_scale(scale)
    source = source or ensure_nocs_net(S, category)
    test = split_views(S, "test", [category], S.signals.eval_views, S.seed)
    train = split_views(S, "train", [category], S.signals.eval_views, S.seed + 1)
    return {"nocs_net, unseen instances": evaluate_source(source, test, "nocs"),
            "nocs_net, training instances": evaluate_source(source, train, "nocs"),
            "mean-NOCS baseline, unseen instances": evaluate_source(mean_nocs_baseline(S, category), test, "nocs")}


def evaluate_depth(scale: str | Scale, source=None) -> dict[str, dict]:
    """AbsRel and delta<1.25 of the depth net on unseen instances of the seen categories and on
    the unseen categories, beside a constant inverse depth: {row name: metrics}."""
    S = get_scale(scale)
    source = source or ensure_depth_net(S)
    seen = split_views(S, "test", list(SEEN_CATEGORIES), S.signals.eval_views, S.seed)
    unseen = split_views(S, "test", list(UNSEEN_CATEGORIES), S.signals.eval_views, S.seed)
    const = ConstantSource((1.0,), "inverse_depth")
    return {"depth_net, seen categories (unseen instances)": evaluate_source(source, seen, "inverse_depth"),
            "depth_net, unseen categories": evaluate_source(source, unseen, "inverse_depth"),
            "constant baseline, seen categories": evaluate_source(const, seen, "inverse_depth"),
            "constant baseline, unseen categories": evaluate_source(const, unseen, "inverse_depth")}


def metrics_markdown(rows: dict[str, dict], columns: dict[str, str]) -> str:
    """A Markdown table: one row per entry of `rows`, `columns` = {metric key: header}."""
    lines = ["| source | " + " | ".join(columns.values()) + " |",
             "| --- |" + " --- |" * len(columns)]
    for name, m in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{m[k]:.3f}" if isinstance(m[k], float) else str(m[k])
                                                 for k in columns) + " |")
    return "\n".join(lines) + "\n"
