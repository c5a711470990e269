"""Photo matching at phone resolution: peak memory and time of `python -m lfm3d match` on a
12-megapixel and a 48-megapixel pair (two temple photographs upsampled to 4000x3000 and
8000x6000, written as JPEG), matched at the default size (longer side 1024) with the pretrained
2D matcher, each run in its own process (peak memory: the child's maximum resident set size).

    .venv/bin/python benchmarks/bench_photos.py [--model pretrained] [--sizes 4000x3000 8000x6000]
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parent.parent
TEMPLE = REPO / "data" / "templeSparseRing"


def run(images: list[Path], model: str, out_dir: Path) -> tuple[float, float, str]:
    """(wall s, peak MB, the line saying what was matched) of one `lfm3d match` in a fresh process."""
    cmd = [sys.executable, "-m", "lfm3d", "match", *map(str, images), "--out", str(out_dir / "m.png"),
           "--model", model]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    output = proc.stdout.read().strip().splitlines()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n" + "\n".join(output[-5:]))
    said = [line for line in output if line.startswith(f"{model}:")]
    return wall, usage.ru_maxrss / 1024, said[0] if said else ""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="pretrained")
    p.add_argument("--sizes", nargs="+", default=["4000x3000", "8000x6000"])
    args = p.parse_args()
    print(f"## `lfm3d match` at phone resolution ({args.model}, default matching size), one process each\n")
    print("| photo size | megapixels | wall s | peak MB | output |\n|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for size in args.sizes:
            w, h = (int(v) for v in size.split("x"))
            images = []
            for name in ("templeSR0001.png", "templeSR0002.png"):
                big = cv2.resize(cv2.imread(str(TEMPLE / name)), (w, h), interpolation=cv2.INTER_CUBIC)
                path = tmp / f"{Path(name).stem}-{size}.jpg"
                cv2.imwrite(str(path), big, [cv2.IMWRITE_JPEG_QUALITY, 92])
                images.append(path)
            wall, peak, last = run(images, args.model, tmp)
            print(f"| {w}x{h} | {w * h / 1e6:.0f} | {wall:.1f} | {peak:.0f} | {last} |")
    print(f"\n(this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB)")


if __name__ == "__main__":
    main()
