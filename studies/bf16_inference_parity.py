"""Does the matcher's forward in bfloat16 autocast change Table 1? The release matchers of
Table 1's learned rows (every release training seed) evaluated on the rendered 90-120 deg test
pairs of each split twice in one pass: in float32 as the notebooks evaluate them (their stored
forwards, `methods.learned_method`) and with the same model's forward in bf16 autocast
(`train.pair_matcher(bf16=True)`, `lfm3d.matcher.autocast`; not stored). The stored features,
the pairs, the 3D signal of each view (one fp32 evaluation of its source shared by both) and the
pose solver are the same; the only new compute is the bf16 forwards. Per row and split: the pairs whose
matches are identical, Acc@5/10/15 in fp32 and bf16, the pairs whose Acc@15 outcome flips, the
median |rotation error difference|, and "within one pair" when every Acc@N of bf16 is within one
pair's share of fp32's, else "not".

    [LFM3D_RUNS=<runs root>] OMP_NUM_THREADS=2 python studies/bf16_inference_parity.py [--scale release]
        [--splits shoe camera]
"""
import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import train  # noqa: E402
from lfm3d.evaluation import Method, memoized_matcher  # noqa: E402
from lfm3d.experiments.cache import run_dir  # noqa: E402
from lfm3d.experiments.datasets import EVAL_SPLITS  # noqa: E402
from lfm3d.experiments.matchers import variant_by_name  # noqa: E402
from lfm3d.experiments.methods import at_match_threshold, learned_method, load_variant, variant_source  # noqa: E402
from lfm3d.experiments.rows import TABLE1_LEARNED, seed_row  # noqa: E402
from lfm3d.experiments.scales import SCALES, get_scale  # noqa: E402
from lfm3d.experiments.tables import evaluate_split  # noqa: E402
from lfm3d.metrics import ACC_THRESHOLDS, failures_as_180  # noqa: E402
from lfm3d.signals import memoized_source  # noqa: E402

BF16 = "[bf16]"


def parity_methods(scale, name: str, seed: int, label: str) -> tuple[Method, Method]:
    """(fp32, bf16) Methods of release matcher `name` at training seed `seed`, row `label`: fp32
    is the notebooks' `learned_method` (its stored forwards, their keys unchanged); bf16 the same
    model at the scale's match threshold, its forward in bf16 autocast, labelled `label [bf16]`.
    Both read one memoized 3D signal source, so a view's signal is evaluated once, in fp32."""
    S = get_scale(scale)
    source = variant_source(S, variant_by_name(name))
    source = None if source is None else memoized_source(source)
    fp32 = learned_method(S, name, source=source, label=label, seed=seed)
    model = at_match_threshold(S, load_variant(S, name, seed, progress=False))
    bf16 = Method(f"{label} {BF16}", S.features.extractor,
                  memoized_matcher(train.pair_matcher(model, source, bf16=True)))
    return fp32, bf16


def parity_row(fp32: list[dict], bf16: list[dict]) -> dict:
    """The comparison of one row's records in fp32 and bf16 (the same pairs): pairs, the pairs
    whose matches are identical (records with matches0), Acc@N of each (%), the pairs whose
    Acc@15 outcome flips, the median |rotation error difference| (deg; failures count 180) and
    whether every Acc@N differs by at most one pair's share."""
    by_pair = {r["pair"]: r for r in bf16}
    if sorted(by_pair) != sorted(r["pair"] for r in fp32):
        raise ValueError("fp32 and bf16 records are not of the same pairs")
    twins = [(r, by_pair[r["pair"]]) for r in fp32]
    a = failures_as_180([r["rot_err"] for r, _ in twins])
    b = failures_as_180([r["rot_err"] for _, r in twins])
    row = {"pairs": len(a), "flips@15": int(((a < 15) != (b < 15)).sum()),
           "same_matches": sum(np.array_equal(x["matches0"], y["matches0"]) for x, y in twins if "matches0" in x),
           "median_abs_diff": float(np.median(np.abs(a - b))) if len(a) else float("nan")}
    within = True
    for t in ACC_THRESHOLDS:
        hits_a, hits_b = int((a < t).sum()), int((b < t).sum())
        row[f"Acc@{t:g}"] = (100 * hits_a / len(a), 100 * hits_b / len(a))
        within &= abs(hits_a - hits_b) <= 1
    row["verdict"] = "within one pair" if within else "not"
    return row


def cache_files(scale) -> Counter:
    """Files under runs/<scale>/ by their kind (first folder): what a run computed shows as new ones."""
    root = run_dir(get_scale(scale).name)
    return Counter(p.relative_to(root).parts[0] for p in root.rglob("*") if p.is_file())


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--scale", default="release", choices=sorted(SCALES))
    p.add_argument("--splits", nargs="+", default=["shoe", "camera"], choices=EVAL_SPLITS)
    args = p.parse_args()
    tee(__file__)
    S = get_scale(args.scale)
    before = cache_files(S)
    print(f"Scale `{S.name}`: Table 1's learned rows (release matchers, every training seed) in float32 "
          f"(stored forwards) and with the matcher forward in bf16 autocast; same features, signals, pairs, pose.\n")
    print("| split | row | pairs | same matches | Acc@5 fp32 / bf16 | Acc@10 fp32 / bf16 | Acc@15 fp32 / bf16 | "
          "Acc@15 flips | median abs. rot. error diff. (deg) | verdict |\n|---|---|---|---|---|---|---|---|---|---|")
    for split in args.splits:
        rows = [(name, seed, name if seed == S.matcher_release.seeds_of(name)[0] else seed_row(name, seed))
                for name in TABLE1_LEARNED[split] for seed in S.matcher_release.seeds_of(name)]
        methods = [m for name, seed, label in rows for m in parity_methods(S, name, seed, label)]
        records = evaluate_split(S, split, methods, keep_matches=True)
        for _, _, label in rows:
            r = parity_row([x for x in records if x["method"] == label],
                           [x for x in records if x["method"] == f"{label} {BF16}"])
            cells = " | ".join(f"{r[c][0]:.1f} / {r[c][1]:.1f}" for c in (f"Acc@{t:g}" for t in ACC_THRESHOLDS))
            print(f"| {split} | {label} | {r['pairs']} | {r['same_matches']} | {cells} | {r['flips@15']} | "
                  f"{r['median_abs_diff']:.3f} | {r['verdict']} |", flush=True)
    written = cache_files(S) - before
    print("\nFiles this run wrote to the cache (fp32 forwards, features or renders it did not find): "
          + (", ".join(f"{kind} {n}" for kind, n in sorted(written.items())) or "none") + ".")


if __name__ == "__main__":
    main()
