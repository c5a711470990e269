"""Do the headline comparisons resolve on a test set with the power to decide? The release
matchers of the shoe (and camera) comparisons on 256 rendered 90-120 deg test pairs of 64
held-out instances a class: the 64 pairs of 16 instances that `make figures` evaluates
(instances 16-31, kept as they are) and 192 more of 48 new instances (32-79, 4 pairs each, a
pair set of its own: seed offset 3). The set was fixed before any of its pairs was evaluated.

Per split and training seed: Acc@10 / Acc@15 / AUC@10 of each row, and the paired differences
(LFM-3D minus the finetuned 2D matcher, the finetuned minus the pretrained 2D matcher) with 95%
cluster-bootstrap intervals over instances, on the 64 pairs (as `make figures`) and on all 256;
Fig. 4's max recall and its gain. Float32 forwards (stored, as the notebooks'), 1024 keypoints.

    OMP_NUM_THREADS=2 python studies/headline_power.py [--splits shoe camera] [--boot 1000]
    (a try at another scale: --scale smoke --extra-instances 3 5 --extra-pairs 4)
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without install
sys.path.insert(0, str(Path(__file__).resolve().parent))
from page import tee  # noqa: E402
from lfm3d.data import PairDataset, PairSetConfig, write_pairs  # noqa: E402
from lfm3d.evaluation import evaluate_pairs  # noqa: E402
from lfm3d.experiments.cache import Artefact  # noqa: E402
from lfm3d.experiments.datasets import PAIR_CODE, ensure_features, stored_features  # noqa: E402
from lfm3d.experiments.methods import learned_method  # noqa: E402
from lfm3d.experiments.rows import PRETRAINED_2D, seed_row  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from lfm3d.experiments.tables import evaluate_split  # noqa: E402
from lfm3d.metrics import accuracy_at  # noqa: E402
from lfm3d.statistics import paired_differences, pr_summary  # noqa: E402

# the extra test instances and pairs a class, fixed before looking (after the release's 16 test
# instances 16-31; below the release training instances from 100)
EXTRA_INSTANCES = (32, 80)
EXTRA_PAIRS = 192
EXTRA_SEED_OFFSET = 3
PAIR_OFFSET = 10_000            # the extra pairs' record ids: apart from the 64 pairs' 0..63
ROWS = {"shoe": ("SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)"), "camera": ("SG-Finetuned (camera)", "LFM-3D MDE (camera)")}
COLUMNS = ("Acc@10", "Acc@15", "AUC@10")


def extra_pairs(S, category: str, instances=EXTRA_INSTANCES, pairs=EXTRA_PAIRS) -> tuple[Artefact, PairDataset]:
    """The extra test pairs of `category` (rendered on first use, cached in runs/)."""
    d = S.data
    config = PairSetConfig(categories=(category,), instances=tuple(range(*instances)), n_pairs=pairs,
                           angle_range=tuple(d.test_angle), image_size=d.image_size, seed=S.seed + EXTRA_SEED_OFFSET,
                           pairs_per_shard=d.pairs_per_shard, min_covisible=0.1, mesh_source=d.mesh_source)
    artefact = Artefact(S.name, "pairs", f"test-extra-{category}", config.params(), code=PAIR_CODE)
    return artefact, PairDataset(write_pairs(artefact.folder, config))


def methods_of(S, split: str):
    """(methods, [(seed, 2D finetuned label, 3D label)]): the pretrained 2D matcher and the
    split's two release rows at every training seed."""
    ft, lfm = ROWS[split]
    methods, seeds = [learned_method(S, PRETRAINED_2D)], []
    for seed in S.matcher_release.seeds_of(lfm):
        labels = [name if seed == S.matcher_release.seeds_of(name)[0] else seed_row(name, seed) for name in (ft, lfm)]
        methods += [learned_method(S, name, label=label, seed=seed) for name, label in zip((ft, lfm), labels)]
        seeds.append((seed, *labels))
    return methods, seeds


def cell(d: dict) -> str:
    return f"{d['difference']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}]"


def report(records: list[dict], seeds, what: str, n_boot: int) -> None:
    """The rows' scores and the paired differences of `records` (one test set)."""
    pairs = len({r["pair"] for r in records})
    instances = len({r["instance"] for r in records})
    print(f"\n{what}: {pairs} pairs of {instances} instances\n")
    print("| training seed | comparison | " + " | ".join(COLUMNS) + " | max recall gain (Fig. 4) |")
    print("| --- | --- |" + " --- |" * (len(COLUMNS) + 1))
    for seed, ft, lfm in seeds:
        for row, ref in ((lfm, ft), (ft, PRETRAINED_2D)):
            sub = [r for r in records if r["method"] in (row, ref)]
            diffs = [paired_differences(sub, ref, c, n_boot, 0)[0] for c in COLUMNS]
            gain = next(x for x in pr_summary(sub, ref, n_boot, 0)["rows"] if x["method"] == row)
            print(f"| {seed} | {row} − {ref} | " + " | ".join(cell(d) for d in diffs)
                  + f" | {gain['recall_gain']:+.1f} [{gain['recall_gain_lo']:+.1f}, {gain['recall_gain_hi']:+.1f}] |")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--splits", nargs="+", default=["shoe"], choices=sorted(ROWS))
    p.add_argument("--boot", type=int, default=1000)
    p.add_argument("--scale", default="release")
    p.add_argument("--extra-instances", type=int, nargs=2, default=EXTRA_INSTANCES, metavar=("FIRST", "END"))
    p.add_argument("--extra-pairs", type=int, default=EXTRA_PAIRS)
    args = p.parse_args()
    tee(__file__)
    S = get_scale(args.scale)
    first, end = args.extra_instances
    d = S.data
    if not d.train_instances + d.test_instances <= first < end <= S.matcher_release.instances[0]:
        p.error(f"--extra-instances {first} {end} reach the training or test instances (train 0-{d.train_instances - 1}, "
                f"test up to {d.train_instances + d.test_instances - 1}, release training from "
                f"{S.matcher_release.instances[0]})")
    print(f"Scale `{S.name}` (release models, float32, {S.features.max_keypoints} keypoints, threshold "
          f"{S.match_threshold}). Test set a class: the {d.test_pairs} pairs of instances {d.train_instances}-"
          f"{d.train_instances + d.test_instances - 1} of `make figures`, and "
          f"{args.extra_pairs} pairs of instances {first}-{end - 1} (seed offset "
          f"{EXTRA_SEED_OFFSET}), 90-120 deg, fixed before looking. Why 256: a cluster bootstrap interval narrows with "
          "the square root of the instances, so the ~±9-point Acc@15 intervals of 16 instances should become "
          "~±4.5 at 64, enough to exclude 0 for a +6-point effect; the measured widths are below.")
    for split in args.splits:
        methods, seeds = methods_of(S, split)
        today = evaluate_split(S, split, methods, keep_matches=True)
        artefact, dataset = extra_pairs(S, split, (first, end), args.extra_pairs)
        feats = ensure_features(artefact, dataset, S.features.extractor, S.features.max_keypoints)
        extra = evaluate_pairs((dataset[i] for i in range(len(dataset))), methods, S.features.max_keypoints,
                               features_of=stored_features(feats), keep_matches=True)
        for r in extra:
            r["pair"] += PAIR_OFFSET
        print(f"\n## {split}")
        for label in [PRETRAINED_2D] + [x for _, ft, lfm in seeds for x in (ft, lfm)]:
            acc = [accuracy_at([r["rot_err"] for r in rs if r["method"] == label], 15) for rs in (today, today + extra)]
            print(f"{label}: Acc@15 {acc[0]:.1f} % on the test pairs of `make figures`, {acc[1]:.1f} % with the extra ones")
        report(today, seeds, "The test pairs of `make figures`", args.boot)
        report(today + extra, seeds, "With the extra pairs", args.boot)


if __name__ == "__main__":
    main()
