"""Does training in bfloat16 autocast reach what float32 training reaches? The release recipe of
one release matcher (default LFM-3D NOCS (shoe), seed 0: its release-train pairs, batch, lr
schedule, seed and start, the pretrained LightGlue) trained --steps steps twice, once in float32
and once with the forward in bfloat16 autocast (`TrainScale.bf16`, `lfm3d.matcher.autocast`),
validated every 100 steps on the held-out training-range pairs (90-120 deg, instances 900-915;
never a test pair). At the end both models are validated again in float32 and in bf16, so that
the training's parity and the inference's parity read apart. Parity is taken as a difference
within the validation's resolution: two binomial standard errors of the pooled counts
(precision: over the predicted matches, recall: over the ground-truth matches). Resumable: the
runs are the release cache's (runs/release/matcher/...), keyed by their recipe.

    OMP_NUM_THREADS=1 python studies/bf16_parity.py [--only matcher-lfm-3d-nocs-shoe-seed0] [--steps 300]
        [--train fp32 | --train bf16]   (train one of the two only; the run without --train reports)
"""
import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d import io, train  # noqa: E402
from lfm3d.experiments import matchers  # noqa: E402
from lfm3d.experiments.release import MATCHERS  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402


def recipe(name: str, steps: int, bf16: bool):
    """The release scale as matcher `name` is trained, for `steps` steps, in bf16 or not."""
    variant, seed = MATCHERS[name]
    S = get_scale("release").for_release_matcher(variant.name)
    S = dataclasses.replace(S, matcher_release=dataclasses.replace(S.matcher_release, steps=steps),
                            train=dataclasses.replace(S.train, bf16=bf16))
    return S, variant, seed


def resolution(counts: dict) -> tuple[float, float]:
    """Two binomial standard errors (points) of the pooled precision and recall."""
    def two_se(hits, n):
        p = hits / n if n else float("nan")
        return 200 * math.sqrt(p * (1 - p) / n) if n else float("nan")
    return two_se(counts["correct"], counts["predicted"]), two_se(counts["correct"], counts["gt"])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--only", default="matcher-lfm-3d-nocs-shoe-seed0", choices=sorted(MATCHERS))
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--train", choices=("fp32", "bf16"), help="only train this one (two processes side by side)")
    args = p.parse_args()
    if args.train:
        S, variant, seed = recipe(args.only, args.steps, args.train == "bf16")
        return print(matchers.train_release_variant(S, variant, seed, progress=True))
    tee(__file__)
    runs = {}
    for bf16 in (False, True):
        S, variant, seed = recipe(args.only, args.steps, bf16)
        t0 = time.process_time()
        path = matchers.train_release_variant(S, variant, seed, progress=False)
        runs[bf16] = (S, variant, path, time.process_time() - t0)
    print(f"{args.only}: the release recipe for {args.steps} steps, float32 and bf16 autocast\n")
    print("| step | fp32 recall | bf16 recall | fp32 precision | bf16 precision | val. loss fp32 / bf16 |")
    print("|---|---|---|---|---|---|")
    curves = {b: io.load_checkpoint(path, ("history",))["history"]["val"] for b, (_, _, path, _) in runs.items()}
    for a, b in zip(curves[False], curves[True]):
        print(f"| {a['step']} | {100 * a['recall']:.1f} | {100 * b['recall']:.1f} | {100 * a['precision']:.1f} | "
              f"{100 * b['precision']:.1f} | {a['loss']:.3f} / {b['loss']:.3f} |")
    S, variant = runs[False][0], runs[False][1]
    val = matchers.variant_pairs(S, variant, False, "val")
    print("\nThe final models validated again (pooled over the same held-out pairs):\n")
    print("| trained in | validated in | recall | precision | 2 s.e. recall / precision |\n|---|---|---|---|---|")
    final = {}
    for trained in (False, True):
        model = train.load_trained(runs[trained][2]).eval()
        for evaluated in (False, True):
            v = train.validate(model, val, bf16=evaluated)
            final[trained, evaluated] = v
            se_p, se_r = resolution(v)
            print(f"| {'bf16' if trained else 'fp32'} | {'bf16' if evaluated else 'fp32'} | {100 * v['recall']:.1f} | "
                  f"{100 * v['precision']:.1f} | {se_r:.1f} / {se_p:.1f} |")
    ref, other = final[False, False], final[True, True]
    se_p, se_r = resolution(ref)
    d_r, d_p = 100 * (other["recall"] - ref["recall"]), 100 * (other["precision"] - ref["precision"])
    verdict = "parity" if abs(d_r) <= se_r and abs(d_p) <= se_p else "no parity"
    print(f"\nbf16 (trained and validated) - fp32: recall {d_r:+.1f}, precision {d_p:+.1f} points; "
          f"resolution {se_r:.1f} / {se_p:.1f}: {verdict}")
    print(f"training CPU time (this process; 0 when reused from the cache): fp32 {runs[False][3]:.0f} s, "
          f"bf16 {runs[True][3]:.0f} s")


if __name__ == "__main__":
    main()
