"""Pose accuracy of the release shoe matchers against their match threshold (paper-regime issue):
on the test pairs most 90-120 deg shoe pairs get no match at the default 0.1. Measured on the
held-out training-range instances (900-915, 64 pairs at 90-120 deg, never a test pair) rendered
in the test regime (512 px, 1024 keypoints per view): each matcher runs once a pair, then every
threshold extracts its mutual matches from the same assignment; the pose is the evaluation's
(`metrics.estimate_relative_pose`, a failure counts 180 deg). One JSON line per model and
threshold on stdout.

    OMP_NUM_THREADS=2 python benchmarks/sweep_match_threshold.py [--thresholds 0.01 0.02 0.05 0.1 0.2]
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from lfm3d import geometry, metrics  # noqa: E402
from lfm3d.featurepairs import collate_pairs  # noqa: E402
from lfm3d.matcher import mutual_matches  # noqa: E402
from lfm3d.experiments import datasets, matchers, methods  # noqa: E402
from lfm3d.experiments.release import MATCHERS  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from matcher_regime_shift import regime_scale  # noqa: E402


def main():
    shoe = [n for n, (v, _) in MATCHERS.items() if v.categories == ("shoe",) and "rendered" not in v.name]
    p = argparse.ArgumentParser()
    p.add_argument("--only", nargs="+", choices=shoe, default=shoe)
    p.add_argument("--thresholds", nargs="+", type=float, default=[0.01, 0.02, 0.05, 0.1, 0.2])
    p.add_argument("--regime", default=None, metavar="PX/KP", help="default: the test regime")
    args = p.parse_args()
    S = get_scale("release")
    scale = regime_scale(S, args.regime or f"{S.data.image_size}/{S.features.max_keypoints}")
    dataset = datasets.ensure_pairs(scale, "val", ["shoe"], progress=False)
    truth = [geometry.relative_pose(dataset[i]["cam_from_world0"], dataset[i]["cam_from_world1"])
             for i in range(len(dataset))]
    for name in args.only:
        variant, seed = MATCHERS[name]
        model = methods.load_variant(S, variant.name, seed).eval()
        pairs = matchers.variant_pairs(scale, variant, False, "val")
        assert len(pairs) == len(dataset), "feature pairs and renders differ"
        with torch.no_grad():
            outputs = [(model(batch)["log_assignment"], batch) for batch in (collate_pairs([q]) for q in pairs)]
        for threshold in args.thresholds:
            errors, counts, zero = [], np.zeros(3), 0
            for (log_assignment, batch), pair, T, i in zip(outputs, pairs, truth, range(len(pairs))):
                valid0 = torch.ones(batch["keypoints0"].shape[:2], dtype=torch.bool)
                valid1 = torch.ones(batch["keypoints1"].shape[:2], dtype=torch.bool)
                m0 = mutual_matches(log_assignment, threshold, valid0, valid1)[0][0].numpy()
                ok = m0 >= 0
                zero += int(not ok.any())
                c = metrics.match_counts(m0, pair["gt_matches0"])
                counts += [c["predicted"], c["correct"], c["gt"]]
                est = metrics.estimate_relative_pose(pair["keypoints0"][ok], pair["keypoints1"][m0[ok]],
                                                     dataset[i]["K0"], dataset[i]["K1"])
                errors.append(metrics.relative_pose_error(T, *(est[:2] if est is not None else (None, None)))[0])
            errors = np.array(errors)
            print(json.dumps({"model": name, "threshold": threshold, "pairs": len(errors),
                              "acc@15": round(100 * float((errors <= 15).mean()), 1),
                              "acc@30": round(100 * float((errors <= 30).mean()), 1),
                              "pairs_without_match": zero,
                              "precision": round(100 * counts[1] / max(counts[0], 1), 1),
                              "recall": round(100 * counts[1] / max(counts[2], 1), 1)}), flush=True)


if __name__ == "__main__":
    main()
