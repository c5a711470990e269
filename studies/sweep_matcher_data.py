"""How the finetuned 2D matcher's match recall grows with training pairs (and instances) and
with steps (paper-regime issue): SG-Finetuned (shoe) at the `release` matcher recipe trained on
N rendered shoe pairs (10-120 deg) of I instances for S steps, validated every `--every` steps
on 90-120 deg pairs of held-out *training-range* instances (900 and up: no test instance, no
signal-network instance). One JSON line per setting in --out.

    OMP_NUM_THREADS=2 python studies/sweep_matcher_data.py --instances 16 --pairs 256 --steps 600
"""
import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import featurepairs, train  # noqa: E402
from lfm3d.data import PairDataset, PairSetConfig, write_pairs  # noqa: E402
from lfm3d.experiments import matchers  # noqa: E402
from lfm3d.experiments.cache import cached_file  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from lfm3d.matcher import Matcher  # noqa: E402


def feature_pairs(root: Path, config: PairSetConfig, extractor: str, keypoints: int) -> list[dict]:
    """Rendered pairs of `config` in root/pairs and their features in root/features.npz (cached)."""
    dataset = PairDataset(write_pairs(root / "pairs", config, progress=False))
    return cached_file(root / f"features-{extractor}-{keypoints}.npz",
                       lambda: [featurepairs.feature_pair_from_rendered(dataset[i], extractor, keypoints)
                                for i in tqdm(range(len(dataset)), desc=f"features {root.name}", leave=False)],
                       featurepairs.save_feature_pairs, featurepairs.load_feature_pairs)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--instances", type=int, default=16)
    p.add_argument("--pairs", type=int, default=256)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--every", type=int, default=150)
    p.add_argument("--val-instances", type=int, default=16)
    p.add_argument("--val-pairs", type=int, default=64)
    p.add_argument("--cache", default="/tmp/lfm3d-sweep-matcher")
    p.add_argument("--out", default="sweep_matcher.jsonl")
    args = p.parse_args()
    tee(__file__)
    S = get_scale("release")
    cache = Path(args.cache)
    size, ex, kp = S.data.image_size, S.features.extractor, S.train.max_keypoints
    t0 = time.process_time()
    fit = feature_pairs(cache / f"train-{args.instances}-{args.pairs}",
                        PairSetConfig(("shoe",), tuple(range(100, 100 + args.instances)), args.pairs,
                                      S.data.train_angle, size, seed=11), ex, kp)
    val = feature_pairs(cache / f"val-{args.val_instances}-{args.val_pairs}",
                        PairSetConfig(("shoe",), tuple(range(900, 900 + args.val_instances)), args.val_pairs,
                                      S.data.test_angle, size, seed=12), ex, kp)
    data_s = time.process_time() - t0
    variant = matchers.variant_by_name("SG-Finetuned (shoe)")
    config = matchers.variant_config(S, variant)
    cfg = matchers.train_config_from_scale(S, "stage2", steps=args.steps, val_every=args.every,
                                           checkpoint_every=args.every)
    out_dir = cache / f"run-{args.instances}-{args.pairs}-{args.steps}"
    t1 = time.process_time()
    history = train.train_matcher(Matcher(config), fit, out_dir, cfg, val, progress=True)
    row = {"args": vars(args), "train_config": asdict(cfg), "data_cpu_s": data_s,
           "train_cpu_s": time.process_time() - t1, "validation": history.get("val", history.get("validation"))}
    with open(args.out, "a") as f:
        f.write(json.dumps(row, default=str) + "\n")
    print(json.dumps(row["validation"], default=str)[:2000])


if __name__ == "__main__":
    main()
