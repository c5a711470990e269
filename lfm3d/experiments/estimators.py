"""The 3D signal estimators of a scale preset: the class-specific NOCS network and the
class-agnostic inverse-depth network (U-Nets of lfm3d.signalnet), trained once on single crops rendered for
them (lfm3d.signaldata, instances of their own range, `SignalScale.instance_start` and up) and
cached as `Artefact`s with their validation curve, or, where the scale says `released`, loaded
from the committed release models (`experiments.models`; `experiments.release` writes them);
the sources by name; their evaluation on every pair-set instance (all unseen by the networks):
NOCS error in cm over pixels and at keypoints with a bootstrap over instances, depth RMSE
after alignment against a constant.
"""
from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from lfm3d import geometry, train
from lfm3d.featurepairs import keypoint_signal, pair_views
from lfm3d.features import extract
from lfm3d.io import load_checkpoint, read_json, write_json
from lfm3d.metrics import cluster_bootstrap_mean, in_band
from lfm3d.render import elevation_deg
from lfm3d.shapes import SEEN_CATEGORIES, UNSEEN_CATEGORIES
from lfm3d.signaldata import EVAL_CROPS, CropSetConfig, load_crops, write_crops
from lfm3d.signalnet import NetTrainConfig, UNet, UNetConfig, count_parameters, train_network
from lfm3d.signals import (NOCS_EXTENT_CM, SIGNAL_DIMS, ConstantSource, NetworkSource, NoisyOracle, Oracle, crop_error,
                           depth_metrics, nocs_errors_cm, oracle_map, pooled_rmse_cm)

from . import models
from .cache import Artefact, seeded, slug
from .datasets import ensure_pairs
from .scales import Scale, get_scale

CROP_CODE = ("geometry", "meshes", "shapes", "textures", "render", "shards", "data", "signals", "signaldata")
NETWORK_CODE = ("signals", "signalnet", "experiments.estimators")
ELEVATION_BANDS = ((-90.0, -30.0), (-30.0, 0.0), (0.0, 30.0), (30.0, 90.0))


def net_config(scale: str | Scale, signal: str) -> UNetConfig:
    """The U-Net of a scale: `paper` is the paper's 28M-parameter class (NOCS, width 104)."""
    sig = get_scale(scale).signals
    return UNetConfig(out_channels=SIGNAL_DIMS[signal],
                      width=sig.nocs_width if signal == "nocs" else sig.depth_width,
                      mults=tuple(sig.mults), blocks=sig.blocks, heads=sig.heads,
                      mask_head=sig.mask_head and signal == "nocs", mask_input=sig.mask_input,
                      coord_input=sig.coord_input)


def train_config(scale: str | Scale) -> NetTrainConfig:
    S = get_scale(scale)
    sig = S.signals
    return NetTrainConfig(steps=sig.steps, batch_size=sig.batch_size, lr=sig.lr, seed=S.seed, loss=sig.loss,
                          checkpoint_every=max(1, min(sig.eval_every, sig.steps)))


def network_categories(signal: str, categories: list[str]) -> list[str]:
    return sorted(categories) if signal == "nocs" else sorted(SEEN_CATEGORIES)


def crops_config(scale: str | Scale, signal: str, categories: list[str], split: str) -> CropSetConfig:
    """The signal network's crops (lfm3d.signaldata): split "train" (the training distribution
    over instances [instance_start + val_instances, + instances / len(categories)) of each
    category) or "val" (inference-like crops of the held-out [instance_start, + val_instances))."""
    S = get_scale(scale)
    sig = S.signals
    per = max(1, sig.instances // len(categories))
    if split == "train":
        first, n, count, cameras, seed = sig.instance_start + sig.val_instances, per, sig.train_crops, None, S.seed
    elif split == "val":
        first, n, count, cameras, seed = sig.instance_start, sig.val_instances, sig.val_crops, EVAL_CROPS, S.seed + 1
    else:
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    extra = {} if cameras is None else {"cameras": cameras}
    return CropSetConfig(categories=tuple(categories), instances=tuple(range(first, first + n)), count=count,
                         size=sig.image_size, signal=signal, seed=seed, mesh_source=S.data.mesh_source, **extra)


def crops_artefact(scale: str | Scale, signal: str, categories: list[str], split: str) -> Artefact:
    config = crops_config(scale, signal, categories, split)
    return Artefact(get_scale(scale).name, "crops", f"{split}-{signal}-{'-'.join(config.categories)}",
                    config.params(), code=CROP_CODE)


def ensure_crops(scale: str | Scale, signal: str, categories: list[str], split: str,
                 shard: tuple[int, int] | None = None, progress: bool = True) -> dict:
    """The crops of `crops_artefact`, rendered on first use (resumable shards) and loaded."""
    artefact = crops_artefact(scale, signal, categories, split)
    return load_crops(write_crops(artefact.folder, crops_config(scale, signal, categories, split), shard, progress))


def network_name(signal: str, categories: list[str]) -> str:
    """"nocs-shoe", "inverse-depth-seen": the network's folder and released-model name."""
    categories = network_categories(signal, categories)
    return slug(f"{signal}-{'-'.join(categories) if signal == 'nocs' else 'seen'}")


def training_artefact(scale: str | Scale, signal: str, categories: list[str]) -> Artefact:
    """The `signal` network trained on the crops of `categories` (depth: every seen category)."""
    S = get_scale(scale)
    categories = network_categories(signal, categories)
    params = {"signal": signal, "categories": categories, "net": asdict(net_config(S, signal)),
              "train": asdict(train_config(S)), "eval_every": S.signals.eval_every, "seed": S.seed}
    inputs = tuple(crops_artefact(S, signal, categories, split) for split in ("train", "val"))
    return Artefact(S.name, "signals", network_name(signal, categories), params, inputs, NETWORK_CODE)


def network_artefact(scale: str | Scale, signal: str, categories: list[str]) -> Artefact:
    """What the network's consumers (matchers trained on its signal) key on: its
    `training_artefact`, or, where the scale's networks are `released`, the committed model
    (its card's sha256): a retrained release model retrains what was made from it."""
    S = get_scale(scale)
    if not S.signals.released:
        return training_artefact(S, signal, categories)
    name = network_name(signal, categories)
    return Artefact(S.name, "models", name, {"sha256": models.read_card(name)["sha256"]})


def architecture(scale: str | Scale, signal: str) -> dict:
    """What a released network's card must match: the U-Net config and its input crop size."""
    S = get_scale(scale)
    return {**asdict(net_config(S, signal)), "image_size": S.signals.image_size}


def ensure_network(scale: str | Scale, signal: str, categories: list[str], progress: bool = True,
                   retrain: bool = False) -> NetworkSource:
    """The `signal` network of the scale: where its networks are `released` (and not
    `retrain`), the committed model (`models.load_model`: card, sha256 and architecture
    checked); else trained (resuming a partial run) or reused in the folder of
    `training_artefact`: net.pt (checkpoint), mean_target.npy (NOCS: the mean-NOCS baseline),
    curve.json and train.json (CPU seconds of rendering and training and wall seconds of
    training, summed over resumed sessions, their machines and commits, final loss, parameters,
    and the validation curve: steps -> error on the held-out instances, NOCS cm / depth RMSE cm)."""
    S = get_scale(scale)
    categories = network_categories(signal, categories)
    with seeded(S.seed):
        net = UNet(net_config(S, signal))
    if S.signals.released and not retrain:
        models.load_model(network_name(signal, categories), net, architecture(S, signal))
        return NetworkSource(net, signal, S.signals.image_size)
    folder = training_artefact(S, signal, categories).folder
    cfg = train_config(S)
    ckpt, log = folder / "net.pt", folder / "train.json"
    state = load_checkpoint(ckpt) if ckpt.exists() and log.exists() else None
    if state is not None and int(state["step"]) >= cfg.steps:
        net.load_state_dict(state["model"])
        return NetworkSource(net, signal, S.signals.image_size)
    t0 = time.process_time()
    data = ensure_crops(S, signal, categories, "train", progress=progress)
    val = ensure_crops(S, signal, categories, "val", progress=progress)
    render_s = time.process_time() - t0
    if signal == "nocs":
        np.save(folder / "mean_target.npy", data["target"][data["mask"]].mean(0).astype(np.float32))
    # curve.json: the validation curve and the training cost summed over every (resumed) session
    curve_path = folder / "curve.json"
    done = read_json(curve_path) if curve_path.exists() and ckpt.exists() else {}
    curve, cost = done.get("curve", []), {k: done.get(k, 0.0) for k in ("train_cpu_s", "wall_s")}
    sessions = done.get("sessions", [])
    here = {"commit": models.repo_commit(), "machine": models.machine()}
    sessions += [here] if here not in sessions else []
    losses, every = [], S.signals.eval_every
    for until in range(every * (len(curve) + 1), cfg.steps + every, every):
        cpu, wall = time.process_time(), time.time()
        losses = train_network(net.to(train.default_device()), signal, data, cfg, ckpt, progress=progress,
                               until=min(until, cfg.steps))
        net.cpu()                            # the validation and the source run on the CPU
        cost["train_cpu_s"] += time.process_time() - cpu
        cost["wall_s"] += time.time() - wall
        curve.append({"step": len(losses), "val_cm": crop_error(NetworkSource(net, signal, S.signals.image_size),
                                                                   val, signal)})
        write_json(curve_path, {"curve": curve, **cost, "sessions": sessions})
    if not losses:                           # every segment was done before train.json was written
        losses = list(load_checkpoint(ckpt, ("losses",))["losses"])
    write_json(log, {"render_cpu_s": render_s, **cost, "crops": len(data["rgb"]),
                     "machine": "; ".join(s["machine"] for s in sessions),
                     "commit": ", ".join(dict.fromkeys(s["commit"] for s in sessions)),
                     "instances": int(len(np.unique(data["instance"]))), "final_loss": float(np.mean(losses[-20:])),
                     "steps": len(losses), "parameters": count_parameters(net), "curve": curve,
                     "metric": "NOCS mean L2 (cm)" if signal == "nocs" else "depth RMSE after alignment (cm)"})
    return NetworkSource(net, signal, S.signals.image_size)


def ensure_nocs_net(scale: str | Scale, category: str = "shoe", progress: bool = True,
                    retrain: bool = False) -> NetworkSource:
    """The class-specific NOCS regressor of `category` (trained on its training instances)."""
    return ensure_network(scale, "nocs", [category], progress, retrain)


def ensure_depth_net(scale: str | Scale, progress: bool = True, retrain: bool = False) -> NetworkSource:
    """The class-agnostic inverse-depth network (trained on every SEEN category)."""
    return ensure_network(scale, "inverse_depth", list(SEEN_CATEGORIES), progress, retrain)


def network_log(scale: str | Scale, signal: str, categories: list[str], retrained: bool = False) -> dict:
    """How the scale's network was made: the released model's card, or (not released, or
    `retrained`) the train.json of its training folder; both hold "curve" (step -> val_cm),
    "steps", "train_cpu_s", "wall_s", "machine", "commit"."""
    S = get_scale(scale)
    if S.signals.released and not retrained:
        return models.read_card(network_name(signal, categories))
    return read_json(training_artefact(S, signal, categories).folder / "train.json")


def mean_nocs_baseline(scale: str | Scale, category: str = "shoe") -> ConstantSource:
    """The trivial NOCS baseline of a class's network: its training crops' mean NOCS everywhere."""
    S = get_scale(scale)
    if S.signals.released:
        card = models.read_card(network_name("nocs", [category]), required=("mean_target",))
        return ConstantSource(tuple(card["mean_target"]), "nocs")
    ensure_nocs_net(S, category, progress=False)
    folder = training_artefact(S, "nocs", [category]).folder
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


def unseen_views(scale: str | Scale, categories: list[str], splits: tuple[str, ...] = ("train", "test")) -> list[dict]:
    """Up to `eval_instance_views` views (in a seeded random order, two views a pair) of every
    instance of `categories` in the scale's `splits` pair sets (those of the seen categories,
    or of the unseen ones, as rendered for the matchers): instances below `instance_start`,
    which no signal network trains on. Each view carries its category and instance."""
    S = get_scale(scale)
    group = list(SEEN_CATEGORIES) if set(categories) <= set(SEEN_CATEGORIES) else list(UNSEEN_CATEGORIES)
    k = S.signals.eval_instance_views
    per: dict[tuple, list] = {}
    for split in splits:
        pairs = ensure_pairs(S, split, group, progress=False)
        category, instance = pairs.column("category"), pairs.column("instance")
        rng = np.random.default_rng(S.seed)
        chosen = []
        for key in sorted(set(zip(category, instance))):
            if key[0] in categories:
                have = len(per.setdefault((str(key[0]), int(key[1])), []))
                same = np.flatnonzero((category == key[0]) & (instance == key[1]))
                chosen += list(rng.permutation(same)[: max(0, -(-(k - have) // 2))])
        for i in sorted(chosen):                 # shard order: each shard is read once
            pair = pairs[int(i)]
            views = per[(pair["category"], pair["instance"])]
            views += pair_views(pair)[: k - len(views)]
    return [v for key in sorted(per) for v in per[key]]


def view_elevation(view: dict) -> float:
    """Elevation (degrees) of the view's camera seen from the object centre (the world origin)."""
    return elevation_deg(geometry.camera_center(np.asarray(view["cam_from_world"])))


def view_keypoints(views: list[dict], extractor: str, max_keypoints: int) -> list[np.ndarray]:
    """The matcher's keypoints (N_k,2) of each view: `features.extract` inside the view's mask."""
    return [extract(v["rgb"], v.get("mask"), extractor, max_keypoints)["keypoints"] for v in views]


def nocs_error_sums(source, views: list[dict], keypoints: list[np.ndarray] | None = None) -> dict:
    """Per-view sums of NOCS errors (cm) over the pixels valid in both prediction and truth:
    `pixels (N,5)` = [L2, |dx|, |dy|, |dz|, 1] summed, and with `keypoints` (one (N_k,2) array
    a view) the same at them, both maps sampled as the matcher samples its signal
    (`featurepairs.keypoint_signal`), in `keypoints (N,5)`; `instance (N,)`, `elevation (N,)`."""
    pix, kps = [], []
    for j, view in enumerate(views):
        gt, gt_valid = oracle_map(view, "nocs")
        pred, valid = source(view)
        both = valid & gt_valid
        err = np.abs(pred[both] - gt[both]) * NOCS_EXTENT_CM
        pix.append(np.r_[nocs_errors_cm(pred, gt, both).sum(), err.sum(0), both.sum()])
        if keypoints is not None:
            kp = keypoints[j]
            e = (keypoint_signal(pred, both, kp) - keypoint_signal(gt, both, kp)) * NOCS_EXTENT_CM
            kps.append(np.r_[np.linalg.norm(e, axis=1).sum(), np.abs(e).sum(0), len(kp)])
    out = {"pixels": np.array(pix).reshape(-1, 5), "instance": np.array([v["instance"] for v in views]),
           "elevation": np.array([view_elevation(v) for v in views])}
    if keypoints is not None:
        out["keypoints"] = np.array(kps).reshape(-1, 5)
    return out


def pooled_row(sums: np.ndarray, instance: np.ndarray, seed: int = 0) -> dict:
    """Mean NOCS errors of per-view `sums (N,5)` pooled over pixels, with the 95% cluster
    bootstrap over instances (`metrics.cluster_bootstrap_mean`): {nocs_cm, x_cm, y_cm, z_cm,
    nocs_cm_lo, nocs_cm_hi, pixels, instances}."""
    ids = np.unique(instance)
    per = np.array([sums[instance == i].sum(0) for i in ids])           # (I, 5)
    mean, lo, hi = cluster_bootstrap_mean(per[:, :4], per[:, 4], seed=seed)
    return {"nocs_cm": float(mean[0]), "nocs_cm_lo": float(lo[0]), "nocs_cm_hi": float(hi[0]),
            "x_cm": float(mean[1]), "y_cm": float(mean[2]), "z_cm": float(mean[3]),
            "pixels": int(per[:, 4].sum()), "instances": len(ids)}


def evaluate_nocs(scale: str | Scale, category: str = "shoe", source=None) -> dict[str, dict]:
    """NOCS error (cm) on views of every unseen instance of the category (`unseen_views`) of
    the net and of the mean-NOCS baseline, over object pixels and at the keypoints of the
    scale's extractor, then the net's error by elevation band (`ELEVATION_BANDS`): {row: metrics}."""
    S = get_scale(scale)
    source = source or ensure_nocs_net(S, category)
    views = unseen_views(S, [category])
    keypoints = view_keypoints(views, S.features.extractor, S.features.max_keypoints)
    net = nocs_error_sums(source, views, keypoints)
    base = nocs_error_sums(mean_nocs_baseline(S, category), views, keypoints)
    rows = {"nocs_net, unseen instances": pooled_row(net["pixels"], net["instance"], S.seed),
            "mean-NOCS baseline, unseen instances": pooled_row(base["pixels"], base["instance"], S.seed),
            "nocs_net, unseen instances, at keypoints": pooled_row(net["keypoints"], net["instance"], S.seed),
            "mean-NOCS baseline, unseen instances, at keypoints": pooled_row(base["keypoints"], base["instance"],
                                                                              S.seed)}
    for lo, hi in ELEVATION_BANDS:
        pick = in_band(net["elevation"], lo, hi, closed=hi >= 90)
        if pick.any():
            rows[f"nocs_net, elevation {lo:+.0f} to {hi:+.0f} deg"] = pooled_row(net["pixels"][pick],
                                                                               net["instance"][pick], S.seed)
    return rows


def depth_rows(source, views: list[dict]) -> dict:
    """Depth metrics of `source` on `views` beside a constant prediction, over the pixels valid
    in both prediction and truth: rmse_cm (pooled over pixels, depth after scale-and-shift
    alignment of inverse depth), rel_rmse = rmse_cm / the constant's, absrel and delta1 (mean
    over views); the constant's own under const_*."""
    const = ConstantSource((1.0,), "inverse_depth")
    acc = {"net": [], "const": []}
    for view in views:
        gt, gt_valid = oracle_map(view, "inverse_depth")
        pred, valid = source(view)
        both = valid & gt_valid
        if not both.any():
            continue
        depth = np.asarray(view["depth"])
        for name, p in (("net", pred), ("const", const(view)[0])):
            acc[name].append({**depth_metrics(p[..., 0], depth, both), "n": int(both.sum())})

    def pooled(ms):
        return {"rmse_cm": pooled_rmse_cm([m["rmse_cm"] for m in ms], [m["n"] for m in ms]),
                "absrel": float(np.mean([m["absrel"] for m in ms])), "delta1": float(np.mean([m["delta1"] for m in ms]))}

    net, base = pooled(acc["net"]), pooled(acc["const"])
    return {**net, "rel_rmse": net["rmse_cm"] / base["rmse_cm"], **{f"const_{k}": v for k, v in base.items()},
            "views": len(acc["net"])}


def evaluate_depth(scale: str | Scale, source=None) -> dict[str, dict]:
    """The depth net on every unseen instance of the seen categories (`unseen_views`: the pair
    sets' instances, below the network's range) and on the unseen categories' test instances
    (`depth_rows`): {row name: metrics}."""
    S = get_scale(scale)
    source = source or ensure_depth_net(S)
    return {"depth_net, seen categories (unseen instances)": depth_rows(source, unseen_views(S, list(SEEN_CATEGORIES))),
            "depth_net, unseen categories": depth_rows(source, unseen_views(S, list(UNSEEN_CATEGORIES), ("test",)))}


def metrics_markdown(rows: dict[str, dict], columns: dict[str, str]) -> str:
    """A Markdown table: one row per entry of `rows`, `columns` = {metric key: header}."""
    lines = ["| source | " + " | ".join(columns.values()) + " |",
             "| --- |" + " --- |" * len(columns)]
    for name, m in rows.items():
        lines.append(f"| {name} | " + " | ".join(f"{m[k]:.3f}" if isinstance(m[k], float) else str(m[k])
                                                 for k in columns) + " |")
    return "\n".join(lines) + "\n"
