"""Command line: `python -m lfm3d <command>` (or the `lfm3d` script).

    python -m lfm3d categories
    python -m lfm3d render-pair --category shoe --seed 0 --out pair.npz [--min-angle 90 --max-angle 120]
    python -m lfm3d write-pairs --scale small --split train [--categories shoe mug] [--shard K/N]
    python -m lfm3d write-homographies --scale small [--shard K/N]
    python -m lfm3d match IMAGE0 IMAGE1 --out matches.png [--model lfm3d-depth] [--box0 x0 y0 x1 y1]
        [--mask0 m0.png] [--K0 f | --K0 k11 ... k33] [--json matches.json] [--max-keypoints 1024] [--resize 640]
    python -m lfm3d pairs-from-capture --format transforms|colmap|objectron INPUT --out pairs.json
        [--min-angle 90 --max-angle 120] [--images DIR] [--masks DIR] [--video FILE] [--every N] [--max-pairs N]

A bad argument is one line on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from lfm3d import api, cli, data, io, matching, plots, shapes
from lfm3d.experiments import datasets, photos
from lfm3d.experiments.models import ModelMismatchError


def _shard(text: str) -> tuple[int, int]:
    """'K/N' -> (K, N) with 0 <= K < N."""
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must look like K/N (e.g. 3/8), got {text!r}")
    if not 0 <= k < n:
        raise argparse.ArgumentTypeError(f"K/N needs 0 <= K < N, got {text!r}")
    return k, n


def _categories(args) -> int:
    print("\n".join(shapes.CATEGORIES))
    return 0


def _render_pair_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--category", required=True)
    p.add_argument("--instance", type=cli.seed, default=0)
    p.add_argument("--seed", type=cli.seed, default=0, help="seed of the cameras, lights and backgrounds")
    p.add_argument("--object-seed", type=cli.seed, default=0, help="seed of the procedural object family")
    p.add_argument("--min-angle", type=float, default=90.0)
    p.add_argument("--max-angle", type=float, default=120.0)
    p.add_argument("--image-size", type=int, default=256)
    p.add_argument("--out", required=True)


MIN_IMAGE_SIZE = 16


def _render_pair_problem(args) -> str | None:
    """What is wrong with render-pair's arguments (one line), checked before rendering."""
    if args.image_size < MIN_IMAGE_SIZE:
        return f"--image-size must be >= {MIN_IMAGE_SIZE} pixels, got {args.image_size}"
    for name, value in (("--min-angle", args.min_angle), ("--max-angle", args.max_angle)):
        if not 0.0 <= value <= 180.0:
            return f"{name} must lie in [0, 180] degrees, got {value:g}"
    if args.min_angle > args.max_angle:
        return f"--min-angle {args.min_angle:g} is above --max-angle {args.max_angle:g}"
    return _unwritable(args.out, "--out", "pair.npz")


def _unwritable(path: str, option: str, example: str) -> str | None:
    """Why `path` cannot be written (atomically: a new file beside it, then renamed) (one line),
    or None; tried by creating a file there, which a permission check alone does not tell."""
    out = Path(path)
    parent = out.parent
    if out.is_dir():
        return f"{option} {out} is a directory; give a file name (e.g. {out / example})"
    if out.exists() and not out.is_file():
        return f"{option} {out} exists and is not a regular file"
    if not parent.is_dir():
        return f"{option} {out}: the folder {parent} does not exist (or is not a folder)"
    try:
        tempfile.TemporaryFile(dir=parent).close()
    except OSError as e:
        return f"{option} {out}: cannot write in the folder {parent} ({e.strerror or e})"
    return None


def _check_writable(path: str, option: str, example: str = "out.png") -> None:
    problem = _unwritable(path, option, example)
    if problem:
        raise ValueError(problem)


def _check_not_inputs(outputs: list[tuple[str, str | None]], inputs: list[tuple[str, str | None]]) -> None:
    """An output (option, path) that is an input or an earlier output would be overwritten: ValueError."""
    seen = {os.path.realpath(p): (name, p) for name, p in inputs if p}
    for name, p in outputs:
        if p:
            other = seen.get(os.path.realpath(p))
            if other:
                raise ValueError(f"{name} {p} is the same file as {other[0]} {other[1]}: it would be overwritten")
            seen[os.path.realpath(p)] = (name, p)


def _render_pair(args) -> int:
    if args.category not in shapes.CATEGORIES:
        return cli.fail("lfm3d render-pair", f"unknown category {args.category!r}; choose one of: "
                        f"{', '.join(shapes.CATEGORIES)}")
    problem = _render_pair_problem(args)
    if problem:
        return cli.fail("lfm3d render-pair", problem)
    obj = data.cached_object(args.category, args.instance, args.object_seed)
    rng = np.random.default_rng(args.seed)
    try:
        pair = data.sample_pair(obj, rng, (args.min_angle, args.max_angle), image_size=args.image_size,
                                photos=list(data.background_images()))
    except RuntimeError as e:      # no draw in the band saw enough of the object twice
        return cli.fail("lfm3d render-pair", f"--min-angle {args.min_angle:g} / --max-angle {args.max_angle:g}: "
                        f"{e}; try a wider or lower band")
    io.save_npz(args.out, pair)
    print(f"wrote {args.out}: {args.category} #{args.instance}, optical axes {pair['angle']:.1f} deg apart")
    return 0


def _write_pairs_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", type=cli.scale, default="small")
    p.add_argument("--split", choices=("train", "test"), default="train")
    p.add_argument("--categories", nargs="+", choices=shapes.CATEGORIES, default=None,
                   help="default: the seen categories")
    p.add_argument("--shard", type=_shard, default=None, help="write only shards K, K+N, ... (array jobs)")


def _write_pairs(args) -> int:
    ds = datasets.ensure_pairs(args.scale, args.split, args.categories, shard=args.shard)
    missing = ds.missing_shards()
    print(f"{ds.root}: {len(ds.manifest['shards']) - len(missing)}/{len(ds.manifest['shards'])} shards present")
    return 0


def _write_homographies_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scale", type=cli.scale, default="small")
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
    p.add_argument("--scale", type=cli.scale, default="release", help="whose models: release (the committed signal networks and "
                   "matchers, models/), small (trained on first use), smoke (tests)")
    for i in "01":
        p.add_argument(f"--mask{i}", default=None, help=f"PNG, non-zero = object, the size of image{i}")
        p.add_argument(f"--box{i}", type=float, nargs=4, default=None, metavar=("X0", "Y0", "X1", "Y1"),
                       help=f"object box in image{i} (pixels): its mask by GrabCut")
        p.add_argument(f"--K{i}", type=float, nargs="+", default=None,
                       help=f"intrinsics of image{i}: 9 numbers (row-major) or a focal length in pixels")
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--resize", type=int, default=None,
                   help="match at this longer side in pixels (intrinsics follow; default: "
                   f"{matching.MATCH_LONGER_SIDE} for a longer photo, else as it is); the figure and JSON stay in "
                   "the photos' pixels")


def _match_output(path: str) -> str:
    """The figure's file name: a PNG (`.png` added to a name without a suffix)."""
    suffix = Path(path).suffix.lower()
    if suffix == "":
        return path + ".png"
    if suffix != ".png":
        raise ValueError(f"--out {path}: the figure is written as PNG; give a name ending in .png")
    return path


def _match(args) -> int:
    try:
        if args.max_keypoints < 1:
            raise ValueError(f"--max-keypoints must be >= 1, got {args.max_keypoints}")
        if (args.K0 is None) != (args.K1 is None):
            given, absent = ("--K0", "--K1") if args.K1 is None else ("--K1", "--K0")
            raise ValueError(f"{given} given without {absent}: the relative pose needs both intrinsics (or neither)")
        args.out = _match_output(args.out)
        _check_not_inputs([("--out", args.out), ("--json", args.json)],
                          [("image0", args.image0), ("image1", args.image1), ("--mask0", args.mask0),
                           ("--mask1", args.mask1)])
        _check_writable(args.out, "--out")
        if args.json:
            _check_writable(args.json, "--json", "out.json")
        loaded = [matching.load_photo(path, getattr(args, f"mask{i}"), getattr(args, f"box{i}"), getattr(args, f"K{i}"),
                                      args.resize, (f"--mask{i}", f"--box{i}", f"--K{i}", "--resize"))
                  for i, path in enumerate((args.image0, args.image1))]
        (rgb0, view0), (rgb1, view1) = loaded
        match, source = photos.photo_matcher(args.model, args.scale)
    except (ValueError, io.CorruptFileError, ModelMismatchError, FileNotFoundError) as e:
        return cli.fail("lfm3d match", str(e))
    if view0[1] is None or view1[1] is None:
        print("lfm3d match: warning: no --mask/--box for an image: features from the whole image (the paper "
              "restricts them to the object)", file=sys.stderr)
    if view0[0].shape != rgb0.shape or view1[0].shape != rgb1.shape:
        print(f"lfm3d match: note: matched at {view0[0].shape[1]}x{view0[0].shape[0]} and {view1[0].shape[1]}x"
              f"{view1[0].shape[0]} (photos {rgb0.shape[1]}x{rgb0.shape[0]}, {rgb1.shape[1]}x{rgb1.shape[0]}; "
              "--resize to change); the figure and JSON are in the photos' pixels", file=sys.stderr)
    out = api.match_loaded(loaded, match, max_keypoints=args.max_keypoints, source=source)
    plots.save_figure(plots.photo_matches_figure(rgb0, rgb1, out, args.model), args.out)
    print(f"{args.model}: {out['message']}")
    if out["R"] is not None:
        print("R (cam1_from_cam0):", np.array2string(out["R"], precision=4).replace("\n", ""),
              " t direction:", np.array2string(out["t"], precision=4))
        print("pose: not to be trusted: " + "; ".join(out["pose_warnings"]) if out["pose_warnings"] else
              "pose: passes the trust checks (inliers, their spread, near-identity; docs/photos.md says how often a "
              "passing pose is still wrong)")
    if args.json:
        keys = ("keypoints0", "keypoints1", "matches0", "matching_scores0", "matches", "confidence",
                "image_size0", "image_size1", "R", "t", "inliers", "num_inliers", "pose_warnings", "message")
        record = {k: (out[k].tolist() if isinstance(out[k], np.ndarray) else out[k]) for k in keys}
        io.write_json(args.json, {"model": args.model, **record})
    print(f"wrote {args.out}" + (f" and {args.json}" if args.json else ""))
    return 0


def _capture_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", help="transforms: transforms.json or its folder; colmap: the folder with cameras.txt "
                   "and images.txt; objectron: the annotation file (.pbdata)")
    p.add_argument("--format", required=True, choices=("transforms", "colmap", "objectron"))
    p.add_argument("--out", required=True, help="the pairs file (JSON); written frames go to <out stem>_frames/")
    p.add_argument("--min-angle", type=float, default=90.0, help="optical-axis angle band, degrees (the paper: 90-120)")
    p.add_argument("--max-angle", type=float, default=120.0)
    p.add_argument("--images", default=None, help="colmap: the folder of the images")
    p.add_argument("--masks", default=None, help="colmap: masks <masks>/<image name>.png (optional)")
    p.add_argument("--video", default=None, help="objectron: the sequence's video")
    p.add_argument("--every", type=int, default=1, help="use every N-th frame")
    p.add_argument("--max-pairs", type=int, default=100, help="at most this many pairs, spread over all in the band")


def _capture_problem(args) -> str | None:
    """What is wrong with pairs-from-capture's arguments (one line), checked before reading."""
    for name, value in (("--min-angle", args.min_angle), ("--max-angle", args.max_angle)):
        if not 0.0 <= value <= 180.0:
            return f"{name} must lie in [0, 180] degrees, got {value:g}"
    if args.min_angle >= args.max_angle:
        return f"--min-angle {args.min_angle:g} must be below --max-angle {args.max_angle:g}"
    for name, value in (("--every", args.every), ("--max-pairs", args.max_pairs)):
        if value < 1:
            return f"{name} must be >= 1, got {value}"
    needs = {"colmap": "--images", "objectron": "--video"}.get(args.format)
    if needs and getattr(args, needs[2:]) is None:
        return f"--format {args.format} needs {needs}"
    if Path(args.out).suffix.lower() != ".json":
        return f"--out {args.out}: the pairs file is JSON; give a name ending in .json"
    return _unwritable(args.out, "--out", "pairs.json")


def _pairs_from_capture(args) -> int:
    prog = "lfm3d pairs-from-capture"
    problem = _capture_problem(args)
    if problem:
        return cli.fail(prog, problem)
    from lfm3d import captures
    try:
        if args.format == "transforms":
            frames = captures.transforms_frames(args.input)
        elif args.format == "colmap":
            frames = captures.colmap_frames(args.input, args.images, args.masks)
        else:
            frames = captures.objectron_frames(args.input, args.video)
        entries = captures.write_capture_pairs(frames, args.out, (args.min_angle, args.max_angle), args.max_pairs,
                                               args.every)
    except (ValueError, FileNotFoundError) as e:
        return cli.fail(prog, str(e))
    except ImportError as e:
        return cli.fail(prog, f"--format {args.format} reads protobuf: {e} (pip install protobuf)")
    print(f"wrote {args.out}: {len(entries)} pairs of {len(frames)} frames at {args.min_angle:g}-{args.max_angle:g} deg")
    return 0


COMMANDS: list[tuple[str, str, Callable, Callable]] = [
    ("categories", "list the object category names, one a line", lambda p: None, _categories),
    ("render-pair", "render one wide-baseline pair to an .npz", _render_pair_args, _render_pair),
    ("write-pairs", "render a scale's pair dataset (resumable, shardable)", _write_pairs_args, _write_pairs),
    ("write-homographies", "write a scale's homography pairs", _write_homographies_args, _write_homographies),
    ("match", "match two photos of an object (figure, JSON, relative pose)", _match_args, _match),
    ("pairs-from-capture", "a pairs file from a transforms.json, a COLMAP model or an Objectron sequence",
     _capture_args, _pairs_from_capture),
]


def build_parser() -> argparse.ArgumentParser:
    parser = cli.Parser(prog="lfm3d", description="LFM-3D reference implementation")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text, add_arguments, run in COMMANDS:
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.set_defaults(run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:          # a bad argument (one line already printed) or --help
        return int(e.code or 0)
    return int(args.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
