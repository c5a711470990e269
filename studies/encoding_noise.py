"""How finely the validation pairs resolve a release matcher's scores, to set the encoding
tolerance (`release.ENCODING_TOLERANCE`): the bootstrap SE (2000 resamples of the validation
pairs) of the pooled precision / recall of a release matcher's fp32 weights (its checkpoint in
runs/release/), and the paired difference (with its SE) of its int4 encodings.

    OMP_NUM_THREADS=1 .venv/bin/python studies/encoding_noise.py matcher-sg-finetuned-shoe-seed1
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import train  # noqa: E402
from lfm3d.io import load_checkpoint  # noqa: E402
from lfm3d.matcher import Matcher  # noqa: E402
from lfm3d.experiments import matchers, models, release  # noqa: E402
from lfm3d.experiments.methods import lightglue_base  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("name", choices=sorted(release.MATCHERS))
ap.add_argument("--encodings", nargs="+", default=["int4-delta", "int4-delta-energy90", "int4-delta-energy95"])
args = ap.parse_args()
tee(__file__)
variant, seed = release.MATCHERS[args.name]
S = get_scale("release").for_release_matcher(variant.name)
state = load_checkpoint(matchers.release_artefact(S, variant, seed).folder / "model.pt", required=("model",))
config, val = matchers.variant_config(S, variant), matchers.variant_pairs(S, variant, False, "val")
base = lightglue_base(config)


def per_pair_counts(state_dict) -> np.ndarray:
    """(pairs, 3): predicted, correct and ground-truth matches of each validation pair."""
    model = Matcher(config, pretrained=False)
    model.load_state_dict(state_dict)
    return np.array([[r["predicted"], r["correct"], r["gt"]] for r in (train.validate(model, [p]) for p in val)], float)


def pooled(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    total = counts.sum(-2)
    return 100 * total[..., 1] / total[..., 0], 100 * total[..., 1] / total[..., 2]


fp32 = per_pair_counts(state["model"])
resample = np.random.default_rng(0).integers(0, len(val), (2000, len(val)))
(P, R), (bP, bR) = pooled(fp32), pooled(fp32[resample])
print(f"{args.name}: fp32 precision {P:.2f} recall {R:.2f} %; bootstrap SE over {len(val)} validation pairs "
      f"{bP.std():.2f} / {bR.std():.2f} points")
model = Matcher(config, pretrained=False)
model.load_state_dict(state["model"])
for encoding in args.encodings:
    counts = per_pair_counts(models.decode_state(models.encode_state(model, encoding, base), base))
    (p, r), (bp, br) = pooled(counts), pooled(counts[resample])
    print(f"  {encoding}: {p:.2f} / {r:.2f} %, paired difference {p - P:+.2f} +- {(bp - bP).std():.2f} / "
          f"{r - R:+.2f} +- {(br - bR).std():.2f}")
