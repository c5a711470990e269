"""Are the stored ALIKED features the same under another torch thread count? The features' cache
key has no thread count, so a cache filled by a run at one count is reused by a run at another.
Extracts the first --pairs release test shoe pairs' views (512 px, 1024 keypoints) at each of
--threads and counts the views whose keypoints differ from the first count's: in any bit, and by
more than 0.01 px or in number (a second pass at the first count checks that one count is
reproducible).

    python studies/features_across_threads.py --pairs 12 --threads 2 1
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import features  # noqa: E402
from lfm3d.experiments import datasets  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402


def same(a: dict, b: dict, tol_px: float = 0.0) -> bool:
    """Whether two views' keypoints (N,2) agree in number and each within `tol_px` (0: bitwise)."""
    ka, kb = a["keypoints"], b["keypoints"]
    return ka.shape == kb.shape and (bool(np.array_equal(ka, kb)) if tol_px == 0 else
                                     bool(np.abs(ka - kb).max(initial=0.0) <= tol_px))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--pairs", type=int, default=12)
    p.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    args = p.parse_args()
    tee(__file__)
    S = get_scale("release")
    pairs = datasets.ensure_pairs(S, "test", ["shoe"], progress=False)
    views = [(pairs[i][f"rgb{s}"], pairs[i][f"mask{s}"]) for i in range(args.pairs) for s in "01"]

    def extract_all(threads: int) -> list[dict]:
        torch.set_num_threads(threads)
        return [features.extract(rgb, mask, S.features.extractor, S.features.max_keypoints) for rgb, mask in views]
    first = extract_all(args.threads[0])
    for threads in args.threads:
        other = extract_all(threads)
        bits = sum(not same(a, b) for a, b in zip(first, other))
        moved = [i for i, (a, b) in enumerate(zip(first, other)) if not same(a, b, 0.01)]
        counts = [(len(first[i]["keypoints"]), len(other[i]["keypoints"])) for i in moved]
        print(f"{threads} threads vs {args.threads[0]}: of {len(views)} views {bits} differ in some bit, "
              f"{len(moved)} by > 0.01 px or in number (keypoint counts {counts})")


if __name__ == "__main__":
    main()
