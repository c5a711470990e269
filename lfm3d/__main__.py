"""Command line: `python -m lfm3d <command>` (or the `lfm3d` script).

    python -m lfm3d categories
    python -m lfm3d render-pair --category shoe --seed 0 --out pair.npz [--min-angle 90 --max-angle 120]
    python -m lfm3d write-pairs --scale small --split train [--categories shoe mug] [--shard K/N]
    python -m lfm3d write-homographies --scale small [--shard K/N]
    python -m lfm3d match IMAGE0 IMAGE1 --out matches.png [--model lfm3d-depth] [--box0 x0 y0 x1 y1]
        [--mask0 m0.png] [--K0 f | --K0 k11 ... k33] [--json matches.json] [--max-keypoints 1024] [--resize 640]

A bad argument is one line on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from lfm3d import data, io, matching, plots, shapes
from lfm3d.experiments import datasets, photos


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
    return _unwritable(args.out, "--out", "pair.npz")


def _unwritable(path: str, option: str, example: str) -> str | None:
    """Why `path` cannot be written as a new file (one line), or None."""
    out = Path(path)
    parent = out.parent
    if out.is_dir():
        return f"{option} {out} is a directory; give a file name (e.g. {out / example})"
    if not parent.is_dir():
        return f"{option} {out}: the folder {parent} does not exist (or is not a folder)"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"{option} {out}: the folder {parent} is not writable"
    return None


def _check_writable(path: str, option: str, example: str = "out.png") -> None:
    problem = _unwritable(path, option, example)
    if problem:
        raise ValueError(problem)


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


def _match_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("image0")
    p.add_argument("image1")
    p.add_argument("--out", required=True, help="the figure (PNG)")
    p.add_argument("--json", default=None, help="also write keypoints, matches, scores and the pose here")
    p.add_argument("--model", default=photos.DEFAULT_MODEL, choices=tuple(photos.MODELS),
                   help=f"default {photos.DEFAULT_MODEL!r}: " + "; ".join(f"{k}: {v[1]}" for k, v in photos.MODELS.items()))
    p.add_argument("--scale", default="release", help="whose models: release (the committed signal networks and "
                   "matchers, models/), small (trained on first use), smoke (tests)")
    for i in "01":
        p.add_argument(f"--mask{i}", default=None, help=f"PNG, non-zero = object, the size of image{i}")
        p.add_argument(f"--box{i}", type=float, nargs=4, default=None, metavar=("X0", "Y0", "X1", "Y1"),
                       help=f"object box in image{i} (pixels): its mask by GrabCut")
        p.add_argument(f"--K{i}", type=float, nargs="+", default=None,
                       help=f"intrinsics of image{i}: 9 numbers (row-major) or a focal length in pixels")
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--resize", type=int, default=None, help="longer side in pixels (intrinsics follow)")


def _match(args) -> int:
    try:
        if args.max_keypoints < 1:
            raise ValueError(f"--max-keypoints must be >= 1, got {args.max_keypoints}")
        _check_writable(args.out, "--out")
        if args.json:
            _check_writable(args.json, "--json", "out.json")
        views = [matching.load_view(path, getattr(args, f"mask{i}"), getattr(args, f"box{i}"), getattr(args, f"K{i}"),
                                    args.resize, (f"--mask{i}", f"--box{i}", f"--K{i}"))
                 for i, path in enumerate((args.image0, args.image1))]
    except ValueError as e:
        print(f"lfm3d match: {e}", file=sys.stderr)
        return 2
    if views[0][1] is None or views[1][1] is None:
        print("lfm3d match: warning: no --mask/--box for an image: features from the whole image (the paper "
              "restricts them to the object)", file=sys.stderr)
    match, source = photos.photo_matcher(args.model, args.scale)
    (rgb0, m0, K0), (rgb1, m1, K1) = views
    out = matching.match_images(rgb0, rgb1, match, mask0=m0, mask1=m1, K0=K0, K1=K1,
                                max_keypoints=args.max_keypoints, source=source)
    plots.save_figure(plots.photo_matches_figure(rgb0, rgb1, out, args.model), args.out)
    print(f"{args.model}: {out['message']}")
    if out["R"] is not None:
        print("R (cam1_from_cam0):", np.array2string(out["R"], precision=4).replace("\n", ""),
              " t direction:", np.array2string(out["t"], precision=4))
    if args.json:
        keys = ("keypoints0", "keypoints1", "matches0", "matching_scores0", "matches", "confidence",
                "image_size0", "image_size1", "R", "t", "inliers", "num_inliers", "message")
        record = {k: (out[k].tolist() if isinstance(out[k], np.ndarray) else out[k]) for k in keys}
        io.write_json(args.json, {"model": args.model, **record})
    print(f"wrote {args.out}" + (f" and {args.json}" if args.json else ""))
    return 0


COMMANDS: list[tuple[str, str, Callable, Callable]] = [
    ("categories", "list the object category names, one a line", lambda p: None, _categories),
    ("render-pair", "render one wide-baseline pair to an .npz", _render_pair_args, _render_pair),
    ("write-pairs", "render a scale's pair dataset (resumable, shardable)", _write_pairs_args, _write_pairs),
    ("write-homographies", "write a scale's homography pairs", _write_homographies_args, _write_homographies),
    ("match", "match two photos of an object (figure, JSON, relative pose)", _match_args, _match),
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
