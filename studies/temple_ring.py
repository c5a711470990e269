"""Do the finetuned matchers lose the pretrained matcher's general ability on real photographs?
Every pair of the full Middlebury temple ring (`data/templeRing`: 47 calibrated photographs of
one object) in each 30-degree band of the angle between the optical axes, matched by the
pretrained 2D matcher and by the learned release rows (default: the generic ones, which saw no
class of the temple; `--rows` adds others), at the release scale's real-image settings (image
scale, keypoints, brightness masks), float32 as the tables. Per band and row: Acc@5/10/15 and
the paired difference to the pretrained matcher with a 95 % bootstrap interval over pairs. One
object: the pairs share it, so the intervals speak of this object's views, not of objects.

    OMP_NUM_THREADS=2 python studies/temple_ring.py [--rows "SG-Finetuned (shoe)" ...] [--pairs-per-band 0]
        [--bands 0 30 60 90 120] [--page=-all-rows]
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402

from lfm3d import realdata, statistics  # noqa: E402
from lfm3d.evaluation import evaluate_pairs  # noqa: E402
from lfm3d.experiments.datasets import temple_evaluation_pairs  # noqa: E402
from lfm3d.experiments.methods import learned_method  # noqa: E402
from lfm3d.experiments.rows import PRETRAINED_2D  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402

BANDS = ((0.0, 30.0), (30.0, 60.0), (60.0, 90.0), (90.0, 120.0), (120.0, 150.0))
GENERIC_ROWS = ("SG-Finetuned (generic)", "LFM-3D MDE (generic)")
COLUMNS = ("Acc@5", "Acc@10", "Acc@15")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rows", nargs="*", default=[], help="learned rows beyond the generic ones")
    p.add_argument("--pairs-per-band", type=int, default=0, help="at most this many pairs a band, spread "
                   "evenly over its angles (0: all)")
    p.add_argument("--bands", type=float, nargs="*", default=[b[0] for b in BANDS],
                   help="the bands to evaluate, by their lower edge (default: all five)")
    p.add_argument("--n-boot", type=int, default=1000)
    p.add_argument("--page", default="", help="suffix of the results page (another page of the study)")
    args = p.parse_args()
    tee(__file__, suffix=args.page)
    S = get_scale("release")
    names = [PRETRAINED_2D, *GENERIC_ROWS, *(r for r in args.rows if r not in GENERIC_ROWS)]
    methods = [learned_method(S, name) for name in names]
    print(f"Full temple ring ({realdata.TEMPLE_RING_DIR.name}), release scale: image scale "
          f"{S.features.real_image_scale:g}, {S.features.real_max_keypoints} {S.features.extractor} keypoints, "
          f"brightness masks; rotation error of the pose from the matches (failures: 180 deg)\n")
    print("| band | pairs | row | " + " | ".join(COLUMNS) + " | Acc@15 - pretrained [95 %] | Acc@5 - pretrained [95 %] |")
    print("|---" * (6 + len(COLUMNS) - 1) + "|")
    for band in (b for b in BANDS if b[0] in args.bands):
        pairs = sorted(temple_evaluation_pairs(S, band, realdata.TEMPLE_RING_DIR), key=lambda q: q["angle"])
        if args.pairs_per_band and len(pairs) > args.pairs_per_band:
            step = len(pairs) / args.pairs_per_band
            pairs = [pairs[int(k * step)] for k in range(args.pairs_per_band)]
        records = evaluate_pairs(pairs, methods, S.features.real_max_keypoints)
        rows = {r["method"]: r for r in statistics.summarize(records, args.n_boot)}
        diffs = {c: {d["method"]: d for d in statistics.paired_differences(records, PRETRAINED_2D, c, args.n_boot)}
                 for c in ("Acc@15", "Acc@5")}
        for name in names:
            cells = " | ".join(f"{rows[name][c]:.1f}" for c in COLUMNS)
            gaps = " | ".join("" if name == PRETRAINED_2D else
                              f"{d[name]['difference']:+.1f} [{d[name]['lo']:+.1f}, {d[name]['hi']:+.1f}]"
                              for d in diffs.values())
            print(f"| {band[0]:.0f}–{band[1]:.0f}° | {len(pairs)} | {name} | {cells} | {gaps} |", flush=True)
    print("\nOne object: the intervals resample its pairs, which share views; they are not intervals over objects.")


if __name__ == "__main__":
    main()
