"""Command line: `python -m lfm3d <command>` (or the `lfm3d` script).

    python -m lfm3d categories
    python -m lfm3d render-pair --category shoe --seed 0 --out pair.npz [--min-angle 90 --max-angle 120]
    python -m lfm3d write-pairs --scale small --split train [--categories shoe mug] [--shard K/N]
    python -m lfm3d write-homographies --scale small [--shard K/N]

A bad argument is one line on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from lfm3d import data, io, shapes
from lfm3d.experiments import datasets


def _shard(text: str) -> tuple[int, int]:
    """'K/N' -> (K, N) with 0 <= K < N."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard must look like K/N (e.g. 3/8), got {text!r}")
    if not 0 <= k < n:
        raise argparse.ArgumentTypeError(f"--shard K/N needs 0 <= K < N, got {text!r}")
    return k, n


def _categories(args) -> int:
    print("\n".join(shapes.CATEGORIES))
    return 0


def _render_pair_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--category", required=True)
    p.add_argument("--instance", type=int, default=0)
    p.add_argument("--seed", type=int, default=0, help="seed of the cameras, lights and backgrounds")
    p.add_argument("--object-seed", type=int, default=0, help="seed of the procedural object family")
    p.add_argument("--min-angle", type=float, default=90.0)
    p.add_argument("--max-angle", type=float, default=120.0)
    p.add_argument("--image-size", type=int, default=256)
    p.add_argument("--out", required=True)


MIN_IMAGE_SIZE = 16


def _render_pair_problem(args) -> str | None:
    """What is wrong with render-pair's arguments (one line), checked before rendering."""
    for name, value in (("--seed", args.seed), ("--object-seed", args.object_seed)):
        if value < 0:
            return f"{name} must be >= 0, got {value}"
    if args.image_size < MIN_IMAGE_SIZE:
        return f"--image-size must be >= {MIN_IMAGE_SIZE} pixels, got {args.image_size}"
    for name, value in (("--min-angle", args.min_angle), ("--max-angle", args.max_angle)):
        if not 0.0 <= value <= 180.0:
            return f"{name} must lie in [0, 180] degrees, got {value:g}"
    if args.min_angle > args.max_angle:
        return f"--min-angle {args.min_angle:g} is above --max-angle {args.max_angle:g}"
    out = Path(args.out)
    parent = out.parent
    if out.is_dir():
        return f"--out {out} is a directory; give a file name (e.g. {out / 'pair.npz'})"
    if not parent.is_dir():
        return f"--out {out}: the folder {parent} does not exist (or is not a folder)"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"--out {out}: the folder {parent} is not writable"
    return None


def _render_pair(args) -> int:
    if args.category not in shapes.CATEGORIES:
        print(f"unknown category {args.category!r}; choose one of: {', '.join(shapes.CATEGORIES)}", file=sys.stderr)
        return 2
    problem = _render_pair_problem(args)
    if problem:
        print(f"render-pair: {problem}", file=sys.stderr)
        return 2
    obj = data.cached_object(args.category, args.instance, args.object_seed)
    rng = np.random.default_rng(args.seed)
    pair = data.sample_pair(obj, rng, (args.min_angle, args.max_angle), image_size=args.image_size,
                            photos=list(data.background_images()))
    io.save_npz(args.out, pair)
    print(f"wrote {args.out}: {args.category} #{args.instance}, optical axes {pair['angle']:.1f} deg apart")
    return 0


def _write_pairs_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", default="small")
    p.add_argument("--split", choices=("train", "test"), default="train")
    p.add_argument("--categories", nargs="+", default=None, help="default: the seen categories")
    p.add_argument("--shard", type=_shard, default=None, help="write only shards K, K+N, ... (array jobs)")


def _write_pairs(args) -> int:
    ds = datasets.ensure_pairs(args.scale, args.split, args.categories, shard=args.shard)
    missing = ds.missing_shards()
    print(f"{ds.root}: {len(ds.manifest['shards']) - len(missing)}/{len(ds.manifest['shards'])} shards present")
    return 0


def _write_homographies_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", default="small")
    p.add_argument("--shard", type=_shard, default=None)


def _write_homographies(args) -> int:
    ds = datasets.ensure_homography_pairs(args.scale, shard=args.shard)
    print(f"{ds.root}: {len(ds)} homography pairs")
    return 0


COMMANDS: list[tuple[str, str, Callable, Callable]] = [
    ("categories", "list the object category names, one a line", lambda p: None, _categories),
    ("render-pair", "render one wide-baseline pair to an .npz", _render_pair_args, _render_pair),
    ("write-pairs", "render a scale's pair dataset (resumable, shardable)", _write_pairs_args, _write_pairs),
    ("write-homographies", "write a scale's homography pairs", _write_homographies_args, _write_homographies),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lfm3d", description="LFM-3D reference implementation")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text, add_arguments, run in COMMANDS:
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.set_defaults(run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
