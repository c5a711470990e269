"""How the release matchers carry from their training regime to the test regime (paper-regime
issue): validation recall and precision of the committed release matchers on the same held-out
training-range instances (900-915, 90-120 deg pairs) rendered at the training regime (256 px,
256 keypoints: the cards' curves) and at the test regime (512 px, 1024 keypoints per view, as
`make figures` evaluates); `--regimes` adds the mixed ones (e.g. 512px/256kp: the test
resolution at the training keypoint count) to tell resolution from keypoint count apart. No
test pair is used. One JSON line per model on stdout.

    OMP_NUM_THREADS=2 python studies/matcher_regime_shift.py [--regimes 256/256 512/1024 512/256 256/1024]
"""
import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import train  # noqa: E402
from lfm3d.experiments import matchers, methods  # noqa: E402
from lfm3d.experiments.release import MATCHERS  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402


def regime_scale(S, regime: str):
    """`S` with its validation (and training) renders at regime "PX/KP": image size / keypoints per view."""
    size, keypoints = (int(x) for x in regime.split("/"))
    return dataclasses.replace(S, data=dataclasses.replace(S.data, train_image_size=size),
                               train=dataclasses.replace(S.train, max_keypoints=keypoints))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--only", nargs="+", choices=sorted(MATCHERS),
                   default=[n for n, (v, _) in MATCHERS.items() if "(shoe" in v.name])
    p.add_argument("--regimes", nargs="+", default=None, metavar="PX/KP",
                   help="image size / keypoints per view of the validation renders (default: the training "
                        "regime and the test regime)")
    args = p.parse_args()
    tee(__file__)
    S = get_scale("release")
    regimes = args.regimes or [f"{S.data.train_image_size}/{S.train.max_keypoints}",
                               f"{S.data.image_size}/{S.features.max_keypoints}"]
    scales = [regime_scale(S, regime) for regime in regimes]
    for name in args.only:
        variant, seed = MATCHERS[name]
        model = methods.load_variant(S, variant.name, seed)
        row = {"model": name}
        for scale in scales:
            val = matchers.variant_pairs(scale, variant, False, "val")
            r = train.validate(model.eval(), val)
            row[f"{scale.data.train_image_size}px/{scale.train.max_keypoints}kp"] = {
                "recall": round(100 * r["recall"], 1), "precision": round(100 * r["precision"], 1),
                "gt_per_pair": round(r["gt"] / len(val), 1)}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
