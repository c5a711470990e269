"""Does training at the test keypoint density move the release matchers (paper-regime issue)?
The matchers learn at 256 px / 256 keypoints and are tested at 512 px / 1024 keypoints, where the
NOCS gain halves (studies/matcher_regime_shift.py). Each --only release matcher continues
from its committed weights for --steps steps of the release recipe (its lr schedule restarted,
batch, seed, trainable layers; `--at-final-lr`: no restart, the schedule's final lr held),
on --pairs release-train pairs (instances 100-163, 10-120 deg)
rendered in regime --regime, validated every --every steps on the held-out training-range
pairs (900-915, 90-120 deg, 64 a class) in the test regime, at the model's own match threshold
(0.1, as the cards' curves); `--regime 256/256` is the control (the same extra steps at the
training density: the first --pairs of the release pairs, re-rendered; the co-visibility test
is on pixels, so a pair can differ between the two sizes). At the end: Acc@15 at the release
scale's match threshold on those held-out pairs (`sweep_match_threshold.sweep`). No test pair
is used. Resumable (one folder per model, regime, pairs and steps under --cache); one JSON line
per model in --out.

    OMP_NUM_THREADS=1 python studies/train_at_test_density.py --only matcher-sg-finetuned-shoe-seed0 \
        --regime 512/1024 --pairs 512 --steps 80 --every 40 [--at-final-lr]     (the README's runs)
"""
import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import train  # noqa: E402
from lfm3d.experiments import matchers, methods  # noqa: E402
from lfm3d.experiments.release import MATCHERS  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from matcher_regime_shift import regime_scale  # noqa: E402
from sweep_match_threshold import sweep, val_renders  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--only", nargs="+", choices=sorted(MATCHERS), required=True)
    p.add_argument("--regime", default="512/1024", metavar="PX/KP", help="of the training pairs")
    p.add_argument("--pairs", type=int, default=512, help="release-train pairs of the class")
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--every", type=int, default=40)
    p.add_argument("--at-final-lr", action="store_true",
                   help="no restart: continue at the release schedule's final learning rate, constant")
    p.add_argument("--prepare", action="store_true", help="render and featurise the pairs, then stop")
    p.add_argument("--cache", default="runs/train-at-test-density")
    p.add_argument("--out", default="train_at_test_density.jsonl")
    args = p.parse_args()
    tee(__file__)
    S = get_scale("release")
    size, keypoints = (int(x) for x in args.regime.split("/"))
    fit_scale = regime_scale(S, args.regime)
    fit_scale = dataclasses.replace(fit_scale, matcher_release=dataclasses.replace(
        S.matcher_release, image_size=size, pairs=args.pairs))
    test_scale = regime_scale(S, f"{S.data.image_size}/{S.features.max_keypoints}")
    for name in args.only:
        variant, seed = MATCHERS[name]
        t0 = time.process_time()
        fit = matchers.variant_pairs(fit_scale, variant, True, "release-train")
        val = matchers.variant_pairs(test_scale, variant, True, "val")
        data_s = time.process_time() - t0
        if args.prepare:
            continue
        model = methods.load_variant(S, variant.name, seed)
        cfg = dataclasses.replace(matchers.release_training_config(S.for_release_matcher(variant.name), seed), steps=args.steps,
                                  val_every=args.every, checkpoint_every=args.every)
        if args.at_final_lr:
            cfg = dataclasses.replace(cfg, lr=cfg.lr * cfg.final_lr_factor, constant_fraction=1.0)
        t1, w1 = time.process_time(), time.time()
        history = train.train_matcher(model, fit, Path(args.cache) / f"{name}-{size}-{keypoints}-{args.pairs}-{args.steps}"
                                      f"{'-final-lr' if args.at_final_lr else ''}",
                                      cfg, val, progress=True)
        train_s, wall_s = time.process_time() - t1, time.time() - w1
        end = sweep(name, model.cpu().eval(), val, val_renders(test_scale, variant), [S.match_threshold],
                    S.features.extractor)[0]
        row = {"model": name, "regime": args.regime, "pairs": len(fit), "steps": args.steps, "lr": cfg.lr,
               "constant_fraction": cfg.constant_fraction,
               "validation_threshold": model.config.match_threshold,
               "data_cpu_s": round(data_s), "train_cpu_s": round(train_s), "train_wall_s": round(wall_s),
               "validation": history["val"], "held_out_at_threshold": end}
        with open(args.out, "a") as f:
            f.write(json.dumps(row, default=str) + "\n")
        print(json.dumps(row, default=str), flush=True)


if __name__ == "__main__":
    main()
