"""`make train`: train every release model from scratch at scale `release` (resumable: a rerun
continues from the last checkpoint in runs/release/) and write it with its card to models/
(`experiments.models`). `make figures` then loads them instead of training.

    python -m lfm3d.experiments.release [--only NAME ...] [--list]
    python -m lfm3d.experiments.release --only nocs-shoe --from runs/release/signals/nocs-shoe-KEY \
        [--commit C] [--wall-s S] [--machine M]   # a network trained earlier, with the facts its log lacks
"""
from __future__ import annotations

import argparse
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lfm3d.io import config_differences, load_checkpoint, read_json
from lfm3d.shapes import SEEN_CATEGORIES
from lfm3d.signaldata import load_crops
from lfm3d.signalnet import UNet, count_parameters
from lfm3d.signals import NetworkSource, crop_error

from . import estimators, models
from .cache import artefact_folder, seeded
from .scales import Scale, get_scale

# name -> (signal, categories) of the released signal networks
NETWORKS = {estimators.network_name(signal, cats): (signal, cats)
            for signal, cats in (("nocs", ["shoe"]), ("inverse_depth", list(SEEN_CATEGORIES)))}


def release_network(scale: str | Scale, signal: str, categories: list[str], folder: Path | None = None,
                    **facts) -> dict:
    """Write the trained network of `folder` (default: the scale's `training_artefact`, trained
    first if needed) to models/ with its card (`models.save_model`). The folder's recorded
    recipe must be the scale's network (signal, categories, U-Net config: else ValueError).
    fp16 when that moves the validation error by < 0.01 cm (both errors in the card's
    "precision"); "fit_cm": its error on as many of its own training crops as it has
    validation crops, beside the validation error (a gap mixes overfitting with the shift from
    training crops to inference-like crops of held-out instances; none says capacity or steps).
    `facts` override train.json's (wall_s, commit, machine of a run whose train.json predates them)."""
    S = get_scale(scale)
    categories = estimators.network_categories(signal, categories)
    if folder is None:
        estimators.ensure_network(S, signal, categories, retrain=True)
        folder = estimators.training_artefact(S, signal, categories).folder
    folder = Path(folder)
    made = read_json(folder / "artefact.json", required=("params", "from", "code"))
    expected = {"signal": signal, "categories": categories, "net": asdict(estimators.net_config(S, signal))}
    diffs = config_differences({k: made["params"].get(k) for k in expected}, expected, ("folder", "release recipe"))
    if diffs:
        raise ValueError(f"{folder} holds another network than the release {signal} network: {'; '.join(diffs)}")
    log = {**read_json(folder / "train.json", required=("curve", "steps", "train_cpu_s")), **facts}
    with seeded(S.seed):
        net = UNet(estimators.net_config(S, signal))
    net.load_state_dict(load_checkpoint(folder / "net.pt", required=("model",))["model"])
    crops = {}
    for split in ("train", "val"):                   # the crops it trained / validated on, as recorded
        name = estimators.crops_artefact(S, signal, categories, split).name
        root = artefact_folder(S.name, "crops", name, made["from"][f"crops/{name}"])
        if not root.exists():
            raise FileNotFoundError(f"the {split} crops of {folder} ({root}) are gone: retrain (`make train`)")
        crops[split] = load_crops(root, limit=None if split == "val" else S.signals.val_crops)
    errors = {}
    for dtype in ("float32", "float16"):
        copy = UNet(estimators.net_config(S, signal))
        copy.load_state_dict(models.state_tensors(net, half=dtype == "float16"))   # copies cast back to fp32
        errors[dtype] = crop_error(NetworkSource(copy, signal, S.signals.image_size), crops["val"], signal)
    fit = {"train_crops": crop_error(NetworkSource(net, signal, S.signals.image_size), crops["train"], signal),
           "val_crops": errors["float32"], "crops": len(crops["train"]["rgb"])}
    extra = {"mean_target": [float(v) for v in np.load(folder / "mean_target.npy")]} if signal == "nocs" else {}
    name = estimators.network_name(signal, categories)
    card = {"kind": f"{signal} network", "architecture": estimators.architecture(S, signal),
            "recipe": {"scale": S.name, "seed": S.seed, **made["params"]},
            "data": {"network_key": folder.name.rsplit("-", 1)[-1], **made["from"],
                     "crops": log.get("crops"), "instances": log.get("instances")},
            "code": made["code"], "steps": log["steps"], "train_cpu_s": log["train_cpu_s"],
            "render_cpu_s": log.get("render_cpu_s"), "wall_s": log.get("wall_s"), "machine": log.get("machine"),
            "commit": log.get("commit"), "curve": log["curve"], "metric": log.get("metric"),
            "parameters": count_parameters(net), "precision": {f"val_cm_{k}": v for k, v in errors.items()},
            "fit_cm": fit, "reproduce": f"make train  (python -m lfm3d.experiments.release --only {name})", **extra}
    return models.save_model(name, net, card, half=abs(errors["float16"] - errors["float32"]) < 0.01)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lfm3d.experiments.release", description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="+", choices=sorted(NETWORKS), help="train these models only")
    p.add_argument("--list", action="store_true", help="list the release models and their cards' state")
    p.add_argument("--from", dest="folder", help="write the network trained in this runs/ folder (one --only)")
    p.add_argument("--commit", help="the commit that trained --from (when its train.json lacks it)")
    p.add_argument("--wall-s", type=float, help="the wall seconds of --from's training (when its train.json lacks it)")
    p.add_argument("--machine", help="the machine that trained --from, in words (when its train.json lacks it)")
    args = p.parse_args(argv)
    if args.list:
        for name in NETWORKS:
            state = models.read_card(name)["sha256"][:12] if models.released(name) else "not released"
            print(f"{name}: {state}")
        return 0
    names = args.only or sorted(NETWORKS)
    if args.folder and len(names) != 1:
        p.error("--from needs exactly one --only NAME")
    facts = {k: v for k, v in (("commit", args.commit), ("wall_s", args.wall_s), ("machine", args.machine))
             if v is not None}
    if facts and not args.folder:
        p.error("--commit, --wall-s and --machine describe a run given by --from")
    for name in names:
        t0 = time.time()
        signal, cats = NETWORKS[name]
        card = release_network("release", signal, cats, args.folder, **facts)
        print(f"{name}: {card['steps']} steps, validation {card['curve'][-1]['val_cm']:.3f} cm, "
              f"{card['dtype']}, {card['bytes'] / 1e6:.1f} MB -> {models.weights_path(name)} "
              f"({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
