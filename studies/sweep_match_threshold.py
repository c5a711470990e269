"""Pose accuracy of the release matchers against their match threshold (paper-regime issue):
on the test pairs most 90-120 deg shoe pairs get no match at LightGlue's default 0.1. Measured on
held-out training-range instances (900-915, 64 pairs a category at 90-120 deg, never a test
pair) rendered in the test regime (512 px, 1024 keypoints per view), per family of matchers:
shoe (the six shoe matchers, on shoe pairs), camera (the three camera matchers, on camera
pairs) and generic (the two generic matchers, on the pairs of every seen category); each
family also runs the pretrained 2D matcher on its pairs, since the threshold applies to it too.
Each matcher runs once a pair, then every threshold extracts its mutual matches from the same
assignment; the pose is the evaluation's (`evaluation.evaluate_pair` on the stored matches, a
failure counts 180 deg). One JSON line per model and threshold on stdout, then one per
threshold with each family's mean Acc@15 and their mean. The release scale's `match_threshold`
was chosen by the shoe family alone (f054b7d: the highest mean Acc@15 of its six trained
matchers); the rule over every family, the highest mean of the family means (each family
counts once), confirmed it. The rendered-NOCS shoe matcher is left out (its signal is not an
estimate).

    OMP_NUM_THREADS=2 python studies/sweep_match_threshold.py [--families shoe camera generic]
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import metrics  # noqa: E402
from lfm3d.evaluation import Method, evaluate_pair  # noqa: E402
from lfm3d.featurepairs import collate_pairs  # noqa: E402
from lfm3d.matcher import mutual_matches  # noqa: E402
from lfm3d.experiments import datasets, matchers, methods  # noqa: E402
from lfm3d.experiments.release import MATCHERS  # noqa: E402
from lfm3d.experiments.rows import PRETRAINED_2D  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from matcher_regime_shift import regime_scale  # noqa: E402

FAMILIES = ("shoe", "camera", "generic")
THRESHOLDS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2)


def family_of(variant) -> str:
    return variant.category or "generic"


def val_renders(scale, variant) -> list[dict]:
    """The rendered validation pairs of `variant`'s classes, in the order of
    `matchers.variant_pairs(scale, variant, split="val")` (class by class)."""
    out = []
    for category in variant.categories:
        rendered = datasets.ensure_pairs(scale, "val", [category], progress=False)
        out += [rendered[i] for i in range(len(rendered))]
    return out


def sweep(name: str, model, pairs: list[dict], dataset: list[dict], thresholds, extractor: str = "aliked") -> list[dict]:
    """One row a threshold: Acc@15 / Acc@30 (%, unrounded), pairs without a match, pooled
    precision and recall (%) of `model` (on the CPU) on the feature pairs `pairs` (pair k of the
    rendered `dataset`)."""
    features_of = datasets.stored_features(pairs)           # checks that pair k is render k
    with torch.no_grad():
        outputs = [(model(batch)["log_assignment"], batch) for batch in (collate_pairs([q]) for q in pairs)]
    method = Method(name, extractor, "stored")
    rows = []
    for threshold in thresholds:
        records = []
        for i, (log_assignment, batch) in enumerate(outputs):
            m0, _, s0, _ = mutual_matches(log_assignment, threshold, batch["keypoint_mask0"], batch["keypoint_mask1"])
            f0, f1, labels = features_of(i, dataset[i], method.extractor)
            records.append(evaluate_pair(dataset[i], method, (f0, f1), labels, matches=(m0[0].numpy(), s0[0].numpy())))
        errors = np.array([r["rot_err"] for r in records])
        counts = {k: sum(r[k] for r in records) for k in ("predicted", "correct", "gt")}
        precision, recall = metrics.pooled_precision_recall(counts)
        rows.append({"model": name, "threshold": threshold, "pairs": len(records),
                     "acc@15": metrics.accuracy_at(errors, 15), "acc@30": metrics.accuracy_at(errors, 30),
                     "pairs_without_match": sum(r["n_matches"] == 0 for r in records),
                     "precision": round(100 * precision, 1), "recall": round(100 * recall, 1)})
    return rows


def rounded(row: dict) -> dict:
    """`row` with its Acc@ values (and other floats) to 2 decimals, for printing."""
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in row.items()}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--families", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    p.add_argument("--thresholds", nargs="+", type=float, default=list(THRESHOLDS))
    p.add_argument("--regime", default=None, metavar="PX/KP", help="default: the test regime")
    args = p.parse_args()
    tee(__file__)
    S = get_scale("release")
    scale = regime_scale(S, args.regime or f"{S.data.image_size}/{S.features.max_keypoints}")
    pretrained = matchers.stage1_or_pretrained(S, progress=False)
    acc = {}                                                 # (family, threshold) -> Acc@15 of each model
    for family in args.families:
        members = [(n, v, s) for n, (v, s) in MATCHERS.items() if family_of(v) == family and "rendered" not in v.name]
        dataset = val_renders(scale, members[0][1])
        two_d = next(v for _, v, _ in members if v.signal is None)
        runs = [(f"{PRETRAINED_2D} on {family} pairs", lambda: pretrained, two_d)]       # models loaded one at a time
        runs += [(n, lambda v=v, s=s: methods.load_variant(S, v.name, s).eval(), v) for n, v, s in members]
        for name, load, variant in runs:
            pairs = matchers.variant_pairs(scale, variant, False, "val")
            for row in sweep(name, load(), pairs, dataset, args.thresholds, S.features.extractor):
                acc.setdefault((family, row["threshold"]), []).append(row["acc@15"])
                print(json.dumps({"family": family, **rounded(row)}), flush=True)
    for threshold in args.thresholds:
        means = {f: float(np.mean(acc[f, threshold])) for f in args.families}
        print(json.dumps({"threshold": threshold, "family_mean_acc@15": rounded(means),
                          "mean_of_families": round(float(np.mean(list(means.values()))), 2)}), flush=True)


if __name__ == "__main__":
    main()
