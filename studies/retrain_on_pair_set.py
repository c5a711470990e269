"""Which training pairs and how many steps move the release matchers (paper-regime issue:
"data volume and diversity are the lever, with steps to match")? Each --only release matcher is
retrained from the pretrained LightGlue with the release recipe unchanged (batch, schedule
shape, seed, validation on the held-out training-range pairs 900-915 at 90-120 deg) except its
steps (--steps; the learning-rate schedule stretches with them) or its pair set: --pairs
release-train pairs a class (256 px) of --instances instances from 100 on, at optical-axis
angles in --angle (the release set: 2048 pairs of 64 instances at 10-120 deg, each variant's steps;
instances stay below the validation range, 900, and the signal networks' range, 1000; the test
instances are 16-31). Its validation curve is printed beside the committed card's, step for
step, and both models are scored on the same held-out pairs in the test regime (512 px / 1024
keypoints) at the release match threshold (`sweep_match_threshold.sweep`: recall, precision,
Acc@15). No test pair is used. Resumable (runs/release/, keyed like every artefact); one JSON
line per model in --out.

    python studies/retrain_on_pair_set.py --instances 256 --prepare --shard 0/2  (and 1/2)
    python studies/retrain_on_pair_set.py --instances 256 --prepare --only M ...  (features)
    OMP_NUM_THREADS=1 python studies/retrain_on_pair_set.py --instances 256 \
        --only matcher-sg-finetuned-shoe-seed0                  (one process a matcher, side by side)
    ... --instances 64 --angle 90 120 ...                       (the release instances, wide pairs only)
    ... --instances 64 --steps 1500 ...                         (the release pair set, the shoe release's steps)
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
from lfm3d.experiments import datasets, matchers, methods, models, release  # noqa: E402
from lfm3d.experiments.release import MATCHERS  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from lfm3d.io import load_checkpoint  # noqa: E402
from matcher_regime_shift import regime_scale  # noqa: E402
from sweep_match_threshold import sweep, val_renders  # noqa: E402


def pair_set_scale(instances: int, pairs: int, angle: tuple[float, float], steps: int | None = None):
    """The release scale with its matchers' pair set of `instances` instances from the release
    set's first one, `pairs` pairs a class at optical-axis angles `angle` (deg), trained `steps`
    steps (None: each variant's release steps; the learning-rate schedule stretches with them),
    every variant alike when given; ValueError if the
    instances would reach the validation range."""
    S = get_scale("release")
    start = S.matcher_release.instances[0]
    if start + instances > S.train.val_instances[0]:
        raise ValueError(f"instances {start}..{start + instances - 1} reach the validation range "
                         f"{S.train.val_instances}")
    return dataclasses.replace(S, data=dataclasses.replace(S.data, train_angle=tuple(angle)),
                               matcher_release=dataclasses.replace(
                                   S.matcher_release, instances=(start, start + instances), pairs=pairs,
                                   steps=steps or S.matcher_release.steps,
                                   variant_recipes=() if steps else tuple(   # each variant's steps only
                                       (n, tuple((k, v) for k, v in r if k == "steps"))
                                       for n, r in S.matcher_release.variant_recipes)))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--only", nargs="+", choices=sorted(MATCHERS), default=[])
    p.add_argument("--instances", type=int, default=256)
    p.add_argument("--pairs", type=int, default=2048, help="release-train pairs a class")
    p.add_argument("--angle", type=float, nargs=2, default=[10.0, 120.0], metavar=("LO", "HI"),
                   help="optical-axis angle band of the training pairs (deg)")
    p.add_argument("--steps", type=int, default=None, help="training steps, every variant alike (default: each variant's release steps)")
    p.add_argument("--prepare", action="store_true",
                   help="render the pairs (of --shard; without one: and the --only matchers' features), then stop")
    p.add_argument("--shard", default=None, metavar="K/N", help="with --prepare: render shard K of N only")
    p.add_argument("--categories", nargs="+", default=["shoe"], help="with --prepare: the classes to render")
    p.add_argument("--out", default="retrain_on_pair_set.jsonl")
    args = p.parse_args()
    tee(__file__)
    pair_set = pair_set_scale(args.instances, args.pairs, args.angle, args.steps)
    if args.prepare:
        shard = tuple(int(x) for x in args.shard.split("/")) if args.shard else None
        for category in args.categories:
            datasets.ensure_pairs(pair_set, "release-train", [category], shard=shard)
        for name in args.only if shard is None else []:
            matchers.variant_pairs(pair_set, MATCHERS[name][0], True, "release-train")
        return
    for name in args.only:
        variant, seed = MATCHERS[name]
        S = pair_set.for_release_matcher(variant.name)
        t0, w0 = time.process_time(), time.time()
        artefact, _ = release.train_recorded(S, variant, seed)   # cost.json beside it, as `make train` keeps it
        path = artefact.folder / "model.pt"
        history = load_checkpoint(path, required=("history",))["history"]
        curve = [{k: v[k] for k in ("step", "loss", "precision", "recall")} for v in history["val"]]
        cpu_s, wall_s = time.process_time() - t0, time.time() - w0
        released = models.read_card(name)["curve"]           # the committed model's card
        test_regime = regime_scale(S, f"{S.data.image_size}/{S.features.max_keypoints}")
        val, renders = matchers.variant_pairs(test_regime, variant, True, "val"), val_renders(test_regime, variant)
        held_out = {label: sweep(label, model.cpu().eval(), val, renders, [S.match_threshold], S.features.extractor)[0]
                    for label, model in (("retrained", train.load_trained(path)),
                                         ("released", methods.load_variant(S, variant.name, seed)))}
        row = {"model": name, "instances": args.instances, "pairs": args.pairs, "angle": args.angle,
               "steps": S.matcher_release.steps,
               "instance_range": list(S.matcher_release.instances), "artefact": str(path.parent),
               "cpu_s_this_session": cpu_s, "wall_s_this_session": wall_s,
               "curve": curve, "released_curve": released, "held_out_test_regime": held_out}
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
        theirs = {r["step"]: r for r in released}
        print(f"{name}: step, validation recall / precision (%), {args.instances} instances at {args.angle} deg, "
              f"{S.matcher_release.steps} steps vs released")
        for m in curve:
            r = theirs.get(m["step"])
            print(f"  {m['step']:4d}  {100 * m['recall']:5.1f} / {100 * m['precision']:5.1f}   "
                  + (f"{100 * r['recall']:5.1f} / {100 * r['precision']:5.1f}" if r else ""))
        print(f"  test regime, threshold {S.match_threshold}: {held_out}")


if __name__ == "__main__":
    main()
