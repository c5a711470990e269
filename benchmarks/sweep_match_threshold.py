"""Pose accuracy of the release shoe matchers against their match threshold (paper-regime issue):
on the test pairs most 90-120 deg shoe pairs get no match at the default 0.1. Measured on the
held-out training-range instances (900-915, 64 pairs at 90-120 deg, never a test pair) rendered
in the test regime (512 px, 1024 keypoints per view): each matcher runs once a pair, then every
threshold extracts its mutual matches from the same assignment; the pose is the evaluation's
(`evaluation.evaluate_pair` on the stored matches, a failure counts 180 deg). The release scale's
`match_threshold` is the threshold of the highest mean Acc@15 over these six shoe matchers (the
camera and generic matchers were not swept; the value applies to every learned matcher). One JSON
line per model and threshold on stdout.

    OMP_NUM_THREADS=2 python benchmarks/sweep_match_threshold.py [--thresholds 0.002 0.005 0.01 0.02 0.05 0.1 0.2]
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from lfm3d import metrics  # noqa: E402
from lfm3d.evaluation import Method, evaluate_pair  # noqa: E402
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
    p.add_argument("--thresholds", nargs="+", type=float, default=[0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2])
    p.add_argument("--regime", default=None, metavar="PX/KP", help="default: the test regime")
    args = p.parse_args()
    S = get_scale("release")
    scale = regime_scale(S, args.regime or f"{S.data.image_size}/{S.features.max_keypoints}")
    dataset = datasets.ensure_pairs(scale, "val", ["shoe"], progress=False)
    for name in args.only:
        variant, seed = MATCHERS[name]
        model = methods.load_variant(S, variant.name, seed).eval()
        pairs = matchers.variant_pairs(scale, variant, False, "val")
        features_of = datasets.stored_features(pairs)           # checks that pair k is render k
        with torch.no_grad():
            outputs = [(model(batch)["log_assignment"], batch) for batch in (collate_pairs([q]) for q in pairs)]
        method = Method(name, S.features.extractor, "stored")
        for threshold in args.thresholds:
            records = []
            for i, (log_assignment, batch) in enumerate(outputs):
                m0, _, s0, _ = mutual_matches(log_assignment, threshold, batch["keypoint_mask0"], batch["keypoint_mask1"])
                f0, f1, labels = features_of(i, dataset[i], method.extractor)
                records.append(evaluate_pair(dataset[i], method, (f0, f1), labels, matches=(m0[0].numpy(), s0[0].numpy())))
            errors = np.array([r["rot_err"] for r in records])
            counts = {k: sum(r[k] for r in records) for k in ("predicted", "correct", "gt")}
            precision, recall = metrics.pooled_precision_recall(counts)
            print(json.dumps({"model": name, "threshold": threshold, "pairs": len(records),
                              "acc@15": round(metrics.accuracy_at(errors, 15), 1),
                              "acc@30": round(metrics.accuracy_at(errors, 30), 1),
                              "pairs_without_match": sum(r["n_matches"] == 0 for r in records),
                              "precision": round(100 * precision, 1), "recall": round(100 * recall, 1)}), flush=True)


if __name__ == "__main__":
    main()
