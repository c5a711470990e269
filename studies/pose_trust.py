"""How often the pose-trust rule of `lfm3d match` (`lfm3d.api.pose_warnings`: too few inliers,
inliers concentrated, near-identity rotation with a low inlier ratio) is right: rendered shoe
pairs with known poses at 0-120 deg (equal numbers in four 30-degree bands), matched as a user's
photos are (`lfm3d.match_images`, object masks, the rendered intrinsics) with the pretrained
matcher; a pose is wrong when its rotation is more than 15 deg off (the tables' Acc@15). The
rule's thresholds were fixed before this ran. One line per pair, then the counts, per image size
(the same cameras and objects) and pooled.

    OMP_NUM_THREADS=2 python studies/pose_trust.py [--pairs 40] [--image-sizes 256 512] [--model pretrained]
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402

import numpy as np  # noqa: E402

import lfm3d  # noqa: E402
from lfm3d import api, data, geometry  # noqa: E402
from lfm3d.render import Renderer  # noqa: E402

WRONG_DEG = 15.0
BANDS = ((0, 30), (30, 60), (60, 90), (90, 120))


def counts(rows: list[dict], flagged) -> str:
    """Flagged and trusted poses of `rows` (those with a pose) by the predicate `flagged(row)`."""
    f = [r for r in rows if flagged(r)]
    t = [r for r in rows if not flagged(r)]
    wrong_f, wrong_t = sum(r["wrong"] for r in f), sum(r["wrong"] for r in t)
    wrong = wrong_f + wrong_t
    return (f"flagged {len(f):2d} ({wrong_f} wrong: precision {100 * wrong_f / max(1, len(f)):.0f} %), "
            f"trusted {len(t):2d} ({len(t) - wrong_t} right: {100 * (len(t) - wrong_t) / max(1, len(t)):.0f} %); "
            f"wrong poses caught {wrong_f}/{wrong}")


def measure(matcher, size: int, count: int, photos: list) -> list[dict]:
    """One row per pair with a pose of `count` shoe pairs rendered at `size` px (one printed line each)."""
    rows, renderer = [], Renderer()
    print(f"\n{count} shoe pairs at {size} px, wrong: rotation error > {WRONG_DEG:g} deg")
    print(" pair  angle  matches inliers ratio spread  est_rot  error  warnings")
    try:
        for i in range(count):
            pair = data.sample_pair(data.cached_object("shoe", i), np.random.default_rng(1000 + i),
                                    BANDS[i % len(BANDS)], renderer, size, photos=photos)
            out = lfm3d.match_images(pair["rgb0"], pair["rgb1"], matcher, mask0=pair["mask0"], mask1=pair["mask1"],
                                     K0=pair["K0"], K1=pair["K1"])
            if out["R"] is None:
                print(f"{i:5d} {pair['angle']:6.1f} {len(out['matches']):8d}  no pose: {out['message']}")
                continue
            truth = geometry.relative_pose(pair["cam_from_world0"], pair["cam_from_world1"])[:3, :3]
            row = {"error": geometry.rotation_error_deg(truth, out["R"]), "inliers": out["num_inliers"],
                   "ratio": out["num_inliers"] / len(out["matches"]), "spread": api.inlier_spread(out),
                   "rotation": geometry.rotation_error_deg(np.eye(3), out["R"]), "warnings": out["pose_warnings"]}
            row["wrong"] = row["error"] > WRONG_DEG
            rows.append(row)
            print(f"{i:5d} {pair['angle']:6.1f} {len(out['matches']):8d} {row['inliers']:7d} {row['ratio']:5.2f} "
                  f"{row['spread']:6.2f} {row['rotation']:8.1f} {row['error']:6.1f}  {'; '.join(row['warnings'])}")
    finally:
        renderer.close()
    return rows


def summary(rows: list[dict], label: str) -> None:
    print(f"\n{label}: {len(rows)} poses, {sum(r['wrong'] for r in rows)} wrong")
    print("  rule (any warning):         ", counts(rows, lambda r: bool(r["warnings"])))
    print(f"  inliers < {api.MIN_TRUSTED_INLIERS}:               ",
          counts(rows, lambda r: r["inliers"] < api.MIN_TRUSTED_INLIERS))
    print(f"  spread < {api.MIN_INLIER_SPREAD:g}:              ",
          counts(rows, lambda r: r["spread"] < api.MIN_INLIER_SPREAD))
    print(f"  rotation < {api.NEAR_IDENTITY_DEG:g} & ratio < {api.MIN_NEAR_IDENTITY_RATIO:g}:",
          counts(rows, lambda r: r["rotation"] < api.NEAR_IDENTITY_DEG and r["ratio"] < api.MIN_NEAR_IDENTITY_RATIO))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--pairs", type=int, default=40)
    p.add_argument("--image-sizes", type=int, nargs="+", default=[256, 512])
    p.add_argument("--model", default="pretrained")
    args = p.parse_args()
    tee(__file__)
    print(f"model {args.model}; bands {BANDS} deg in turn")
    matcher, photos = lfm3d.load_matcher(args.model), list(data.background_images())
    pooled = []
    for size in args.image_sizes:
        rows = measure(matcher, size, args.pairs, photos)
        summary(rows, f"{size} px")
        pooled += rows
    if len(args.image_sizes) > 1:
        summary(pooled, "pooled")


if __name__ == "__main__":
    main()
