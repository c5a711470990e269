"""`make train`: train every release model from scratch at scale `release` (resumable: a rerun
continues from the last checkpoint in runs/release/) and write it with its card to models/
(`experiments.models`). `make figures` then loads them instead of training.

    python -m lfm3d.experiments.release [--only NAME ...] [--list]
    python -m lfm3d.experiments.release --only nocs-shoe --from runs/release/signals/nocs-shoe-KEY \
        [--commit C] [--wall-s S]     # write a network trained earlier, with the facts its log lacks
"""
from __future__ import annotations

import argparse
import time

from lfm3d.shapes import SEEN_CATEGORIES

from . import estimators, models

# name -> (signal, categories) of the released signal networks
NETWORKS = {estimators.network_name(signal, cats): (signal, cats)
            for signal, cats in (("nocs", ["shoe"]), ("inverse_depth", list(SEEN_CATEGORIES)))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m lfm3d.experiments.release", description=__doc__.split("\n\n")[0])
    p.add_argument("--only", nargs="+", choices=sorted(NETWORKS), help="train these models only")
    p.add_argument("--list", action="store_true", help="list the release models and their cards' state")
    p.add_argument("--from", dest="folder", help="write the network trained in this runs/ folder (one --only)")
    p.add_argument("--commit", help="the commit that trained --from (when its train.json lacks it)")
    p.add_argument("--wall-s", type=float, help="the wall seconds of --from's training (when its train.json lacks it)")
    args = p.parse_args(argv)
    if args.list:
        for name in NETWORKS:
            state = models.read_card(name)["sha256"][:12] if models.released(name) else "not released"
            print(f"{name}: {state}")
        return 0
    names = args.only or sorted(NETWORKS)
    if args.folder and len(names) != 1:
        p.error("--from needs exactly one --only NAME")
    facts = {k: v for k, v in (("commit", args.commit), ("wall_s", args.wall_s)) if v is not None}
    for name in names:
        t0 = time.time()
        signal, cats = NETWORKS[name]
        card = estimators.release_network("release", signal, cats, args.folder, **facts)
        print(f"{name}: {card['steps']} steps, validation {card['curve'][-1]['val_cm']:.3f} cm, "
              f"{card['dtype']}, {card['bytes'] / 1e6:.1f} MB -> {models.weights_path(name)} "
              f"({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
