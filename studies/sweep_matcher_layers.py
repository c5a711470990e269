"""How the release matchers' validation recall depends on how many of the pretrained
LightGlue's 9 layers they keep (paper-regime issue): a release variant trained with the
`release` recipe on its release pair set (the cached one `make train` uses), only
`MatcherScale.layers` changed, validated on the 90-120 deg pairs of held-out training-range
instances. Nothing is written to models/; one JSON line per run in --out.

    OMP_NUM_THREADS=1 python studies/sweep_matcher_layers.py --variant "SG-Finetuned (shoe)" --layers 9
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
from lfm3d.experiments import matchers  # noqa: E402
from lfm3d.experiments.cache import seeded  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from lfm3d.matcher import Matcher  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--variant", default="SG-Finetuned (shoe)")
    p.add_argument("--layers", type=int, default=9)
    p.add_argument("--steps", type=int, default=None, help="default: the variant's release steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pretrained-only", action="store_true", help="validate the pretrained layers, no training")
    p.add_argument("--cache", default="/tmp/lfm3d-sweep-layers")
    p.add_argument("--out", default="sweep_layers.jsonl")
    args = p.parse_args()
    tee(__file__)
    S = get_scale("release")
    variant = matchers.variant_by_name(args.variant)
    config = dataclasses.replace(matchers.variant_config(S, variant), layers=args.layers)
    cfg = matchers.release_training_config(S.for_release_matcher(variant.name), args.seed)
    if args.steps:
        cfg = dataclasses.replace(cfg, steps=args.steps)
    val = matchers.variant_pairs(S, variant, False, "val")
    t0 = time.process_time()
    with seeded(cfg.seed):                   # as the release path builds it (the 3D branch's init)
        model = Matcher(config)
    if args.pretrained_only:
        history = {"val": [{"step": 0, **train.validate(model, val)}]}
    else:
        fit = matchers.variant_pairs(S, variant, False, "release-train")
        out_dir = Path(args.cache) / f"{variant.name}-L{args.layers}-s{cfg.steps}-seed{args.seed}"
        history = train.train_matcher(model, fit, out_dir, cfg, val, progress=True)
    row = {"args": vars(args), "train_config": dataclasses.asdict(cfg), "cpu_s": time.process_time() - t0,
           "validation": history.get("val")}
    with open(args.out, "a") as f:
        f.write(json.dumps(row, default=str) + "\n")
    print(json.dumps([{k: r[k] for k in ("step", "precision", "recall")} for r in row["validation"]]))


if __name__ == "__main__":
    main()
