"""Which finetuning recipe keeps the pretrained matcher's general ability on real photographs?
A pilot on the shoe 2D matcher: SG-Finetuned (shoe) finetuned from the pretrained ALIKED
LightGlue on the release pair set (2048 pairs of instances 100-163, 256 px, 256 keypoints) for
`--steps` steps in bf16 at training seed 0, the release recipe (lr 3e-4, every layer, the
release schedule shortened to those steps) and one change at a time, each a field of the
release recipe (`scales.MatcherReleaseScale`) or of its TrainConfig:

    homography 25 %   a quarter of the training pairs are homography pairs of the photos and
                      textures (`matchers.release_homography_config`; 2 of a batch of 8 on average)
    lr 1e-4           a third of the release rate (3e-4) for the pretrained layers (all of a 2D
                      matcher's)
    top 3 layers      only the last 3 of the 9 layers and the assignment head train

then a second round: homography 50 %, and homography 25 % with lr 1e-4.

Each is measured on its held-out validation pairs (90-120 deg, training-range instances
900-915: the training's own curve, last step) and on every pair of the full temple ring's 30-60
deg band (the band where the release's generic matchers lose to the pretrained one), against
the pretrained 2D matcher and the release recipe, paired, as studies/temple_ring.py (intervals
over the pairs of one object). The release model SG-Finetuned (shoe) (its full release recipe)
is the reference. Nothing here is a test pair. The band that chooses is also the one reported,
so `--band 0 30` checks a choice on a band that did not make it (its own page; the pretrained
matcher and the recipes named only).

    OMP_NUM_THREADS=2 python studies/real_photo_recipe.py [--steps 500] [--recipes ...] [--band 0 30]
    (a try at another scale: --scale smoke --steps 3)
"""
import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402

from lfm3d import io, realdata, statistics, train  # noqa: E402
from lfm3d.evaluation import Method, evaluate_pairs, memoized_matcher  # noqa: E402
from lfm3d.experiments.cache import run_dir  # noqa: E402
from lfm3d.experiments.datasets import temple_evaluation_pairs  # noqa: E402
from lfm3d.experiments.matchers import (_matcher_artefact, _train_cached, release_inputs,  # noqa: E402
                                        release_training_config, release_training_pairs, variant_by_name,
                                        variant_config, variant_pairs)
from lfm3d.experiments.methods import StoredForward, at_match_threshold, learned_method  # noqa: E402
from lfm3d.experiments.release import training_summary  # noqa: E402
from lfm3d.experiments.rows import PRETRAINED_2D  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402

NAME = "SG-Finetuned (shoe)"
# recipe -> (changes to the release recipe, `scales.MatcherReleaseScale`; to its TrainConfig)
RECIPES = {"release recipe": ({}, {}), "homography 25 %": ({"homography_share": 0.25}, {}),
           "lr 1e-4": ({"lr": 1e-4}, {}), "top 3 layers": ({}, {"trainable": "3d_top", "top_layers": 3}),
           # the second round: the one change that helped, more of it and with the lower rate
           "homography 50 %": ({"homography_share": 0.5}, {}),
           "homography 25 % + lr 1e-4": ({"homography_share": 0.25, "lr": 1e-4}, {})}
BAND = (30.0, 60.0)
COLUMNS = ("Acc@5", "Acc@10", "Acc@15")


def train_recipe(S, recipe: str, steps: int) -> Path:
    """The model.pt of `recipe` (RECIPES) trained for `steps` (resumable, cached in runs/)."""
    release_changes, train_changes = RECIPES[recipe]
    variant = variant_by_name(NAME)
    Sr = S.for_release_matcher(NAME)
    Sr = dataclasses.replace(Sr, matcher_release=dataclasses.replace(Sr.matcher_release, **release_changes))
    fit, val = release_training_pairs(Sr, variant), variant_pairs(Sr, variant, True, "val")
    rendered = Sr.matcher_release.pairs
    config = dataclasses.replace(release_training_config(Sr, 0), steps=steps, bf16=True, patience=0, **train_changes)
    slug = "".join(c if c.isalnum() else "-" for c in recipe.lower())
    artefact = _matcher_artefact(Sr, f"study-real-photo-{slug}", variant_config(Sr, variant), config,
                                 {"variant": dataclasses.asdict(variant)}, release_inputs(Sr, variant))
    print(f"{recipe}: {len(fit)} training pairs ({1 - rendered / len(fit):.1%} homography), {steps} steps -> "
          f"runs/{Sr.name}/matcher/{artefact.folder.name}", flush=True)
    return _train_cached(artefact, variant_config(Sr, variant), config, fit, None, True, val)


def trained_method(S, label: str, path: Path) -> Method:
    """A Method of the 2D matcher in `path` (float32, the scale's match threshold, stored forwards;
    as `methods.learned_method` builds one for a named variant)."""
    model = at_match_threshold(S, train.load_trained(path))
    return Method(label, S.features.extractor,
                  memoized_matcher(train.pair_matcher(StoredForward(model, run_dir(S.name, "predictions")))))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--recipes", nargs="+", default=list(RECIPES), choices=list(RECIPES))
    p.add_argument("--boot", type=int, default=1000)
    p.add_argument("--scale", default="release")
    p.add_argument("--band", type=float, nargs=2, default=BAND, metavar=("LO", "HI"),
                   help="the temple ring's band (deg), default 30-60 (another band checks a choice made there)")
    p.add_argument("--train-only", action="store_true", help="train (or resume) the recipes, evaluate nothing "
                   "(recipes can train in processes of their own, then one run evaluates them all)")
    args = p.parse_args()
    S, band = get_scale(args.scale), tuple(args.band)
    if args.train_only:
        for recipe in args.recipes:
            print(f"{recipe}: {train_recipe(S, recipe, args.steps)}")
        return
    tee(__file__, suffix="" if band == BAND else f"-{band[0]:.0f}-{band[1]:.0f}")
    paths = {recipe: train_recipe(S, recipe, args.steps) for recipe in args.recipes}
    print(f"\nScale `{S.name}`: {NAME} finetuned {args.steps} steps in bf16 (seed 0) by each recipe; validation "
          "on held-out training-range instances (last step); the temple ring "
          f"({realdata.TEMPLE_RING_DIR.name}) {band[0]:.0f}-{band[1]:.0f} deg at the scale's real-image settings "
          f"({S.features.real_max_keypoints} keypoints), float32 forwards.\n")
    print(training_summary({recipe: io.load_checkpoint(path)["history"] for recipe, path in paths.items()}))
    release = S.for_release_matcher(NAME).matcher_release.steps
    methods = [learned_method(S, PRETRAINED_2D)]     # and on the band that chooses, the release model
    methods += [learned_method(S, NAME, label=f"{NAME}, release ({release} steps)")] if band == BAND else []
    methods += [trained_method(S, f"{NAME}, {recipe} ({args.steps} steps)", path) for recipe, path in paths.items()]
    pairs = temple_evaluation_pairs(S, band, realdata.TEMPLE_RING_DIR)
    records = evaluate_pairs(pairs, methods, S.features.real_max_keypoints)
    rows = {r["method"]: r for r in statistics.summarize(records, args.boot)}
    control = f"{NAME}, release recipe ({args.steps} steps)"
    diffs = {ref: {d["method"]: d for d in statistics.paired_differences(records, ref, "Acc@15", args.boot)}
             for ref in (PRETRAINED_2D, control)}
    print(f"\nTemple ring {band[0]:.0f}-{band[1]:.0f} deg, {len(pairs)} pairs\n")
    print("| row | " + " | ".join(COLUMNS) + " | Acc@15 - pretrained [95 %] | Acc@15 - release recipe, same steps |")
    print("|---" * (len(COLUMNS) + 3) + "|")
    for m in methods:
        gaps = []
        for ref in (PRETRAINED_2D, control):
            d = None if m.name == PRETRAINED_2D else diffs[ref].get(m.name)
            gaps.append("" if d is None else f"{d['difference']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}]")
        print(f"| {m.name} | " + " | ".join(f"{rows[m.name][c]:.1f}" for c in COLUMNS) + f" | {' | '.join(gaps)} |",
              flush=True)
    print("\nOne object: the intervals resample its pairs, which share views; they are not intervals over objects.")


if __name__ == "__main__":
    main()
