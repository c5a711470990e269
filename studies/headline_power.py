"""Do the headline comparisons resolve on a test set with the power to decide? The release
matchers of the shoe, camera and unseen-class comparisons on rendered 90-120 deg test pairs of
held-out instances: the pairs that `make figures` evaluates (kept as they are) and more of new
instances (a pair set of their own: seed offset 3): shoe and camera 64 + 192 pairs of 16 + 48
instances (16-31, then 32-79, 4 pairs each); each unseen class 32 + 32 pairs of 16 + 16
instances (16-31, then 32-47, 2 pairs each). The sets were fixed before any of their pairs was
evaluated.

Per split: Acc@15 and max recall of each row; the paired differences (LFM-3D minus the finetuned
2D matcher, the finetuned minus the pretrained 2D matcher, at every training seed) of Acc@10 /
Acc@15 / AUC@10 and Fig. 4's max-recall gain and precision gain at the reference's max recall,
with 95% cluster-bootstrap intervals over instances, on the pairs of `make figures` and on all.
Float32 forwards (stored, as the notebooks'), 1024 keypoints.

    OMP_NUM_THREADS=2 python studies/headline_power.py [--splits shoe camera unseen] [--boot 1000]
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
from lfm3d.experiments.datasets import PAIR_CODE, UNSEEN_CATEGORIES, ensure_features, stored_features  # noqa: E402
from lfm3d.experiments.methods import learned_method  # noqa: E402
from lfm3d.experiments.rows import PRETRAINED_2D  # noqa: E402
from lfm3d.experiments.scales import get_scale  # noqa: E402
from lfm3d.experiments.tables import evaluate_split, seed_methods, seed_references  # noqa: E402
from lfm3d.metrics import accuracy_at  # noqa: E402
from lfm3d.statistics import paired_differences, pr_summary  # noqa: E402

# the extra test pairs of a split, fixed before looking: (first, end) instances (after the
# release's 16 test instances 16-31; below the release training instances from 100) and pairs
EXTRA = {"shoe": ((32, 80), 192), "camera": ((32, 80), 192), "unseen": ((32, 48), 128)}
EXTRA_SEED_OFFSET = 3
PAIR_OFFSET = 10_000            # the extra pairs' record ids: apart from the test pairs' 0..N-1
ROWS = {"shoe": ("SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)"), "camera": ("SG-Finetuned (camera)", "LFM-3D MDE (camera)"),
        "unseen": ("SG-Finetuned (generic)", "LFM-3D MDE (generic)")}
COLUMNS = ("Acc@10", "Acc@15", "AUC@10")


def extra_pairs(S, split: str, instances: tuple[int, int], pairs: int) -> tuple[Artefact, PairDataset]:
    """The extra test pairs of `split` (its categories in turn; rendered on first use, cached in
    runs/)."""
    d = S.data
    categories = tuple(UNSEEN_CATEGORIES) if split == "unseen" else (split,)
    config = PairSetConfig(categories=categories, instances=tuple(range(*instances)), n_pairs=pairs,
                           angle_range=tuple(d.test_angle), image_size=d.image_size, seed=S.seed + EXTRA_SEED_OFFSET,
                           pairs_per_shard=d.pairs_per_shard, min_covisible=0.1, mesh_source=d.mesh_source)
    artefact = Artefact(S.name, "pairs", f"test-extra-{'-'.join(categories)}", config.params(), code=PAIR_CODE)
    return artefact, PairDataset(write_pairs(artefact.folder, config))


def methods_of(S, split: str):
    """(methods, {row: the row it is compared with}): the pretrained 2D matcher and the split's
    two release rows at every training seed."""
    ft, lfm = ROWS[split]
    methods = [learned_method(S, name) for name in (PRETRAINED_2D, ft, lfm)] + seed_methods(S, (ft, lfm))
    return methods, seed_references(S, {lfm: ft, ft: PRETRAINED_2D})


def cell(d: dict) -> str:
    return f"{d['difference']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}]"


def fig4_cell(row: dict, stat: str) -> str:
    return f"{row[stat]:+.1f} [{row[stat + '_lo']:+.1f}, {row[stat + '_hi']:+.1f}]"


def report(records: list[dict], comparisons: dict[str, str], what: str, n_boot: int) -> None:
    """The paired differences of every comparison (row -> reference) on `records` (one test set)."""
    pairs = len({r["pair"] for r in records})
    instances = len({r["instance"] for r in records})
    print(f"\n{what}: {pairs} pairs of {instances} instances\n")
    print("| comparison | " + " | ".join(COLUMNS) + " | max recall (row / reference) | max recall gain "
          "| precision gain at the reference's max recall |")
    print("| --- |" + " --- |" * (len(COLUMNS) + 3))
    for row, ref in comparisons.items():
        sub = [r for r in records if r["method"] in (row, ref)]
        diffs = [paired_differences(sub, ref, c, n_boot, 0)[0] for c in COLUMNS]
        fig4 = {x["method"]: x for x in pr_summary(sub, ref, n_boot, 0)["rows"]}
        gain = fig4[row]
        print(f"| {row} − {ref} | " + " | ".join(cell(d) for d in diffs)
              + f" | {gain['max_recall']:.1f} / {fig4[ref]['max_recall']:.1f} | {fig4_cell(gain, 'recall_gain')} | "
              f"{fig4_cell(gain, 'precision_gain@baseline_max_recall')} |")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--splits", nargs="+", default=["shoe"], choices=sorted(ROWS))
    p.add_argument("--boot", type=int, default=1000)
    p.add_argument("--scale", default="release")
    p.add_argument("--extra-instances", type=int, nargs=2, metavar=("FIRST", "END"),
                   help="the extra pairs' instances of every split (default: EXTRA)")
    p.add_argument("--extra-pairs", type=int, help="the extra pairs of every split, the unseen one's over its "
                   "four classes (default: EXTRA)")
    args = p.parse_args()
    S = get_scale(args.scale)
    d = S.data
    extra_of = {split: (tuple(EXTRA[split][0] if args.extra_instances is None else args.extra_instances),
                        EXTRA[split][1] if args.extra_pairs is None else args.extra_pairs) for split in args.splits}
    for split, ((first, end), _) in extra_of.items():
        if not d.train_instances + d.test_instances <= first < end <= S.matcher_release.instances[0]:
            p.error(f"{split}: extra instances {first}-{end - 1} reach the training or test instances (train "
                    f"0-{d.train_instances - 1}, test up to {d.train_instances + d.test_instances - 1}, release "
                    f"training from {S.matcher_release.instances[0]})")
    tee(__file__, suffix="" if args.splits == ["shoe"] else "-" + "-".join(args.splits))   # a page a choice of splits
    print(f"Scale `{S.name}` (release models, float32, {S.features.max_keypoints} keypoints, threshold "
          f"{S.match_threshold}), 90-120 deg. Test sets: the pairs of `make figures` (instances "
          f"{d.train_instances}-{d.train_instances + d.test_instances - 1}) and extra pairs of new instances "
          f"(seed offset {EXTRA_SEED_OFFSET}), fixed before looking: "
          + "; ".join(f"{split} {n} pairs of instances {a}-{b - 1}" for split, ((a, b), n) in extra_of.items())
          + ". Why 64 instances a class: a cluster bootstrap interval narrows with the square root of the "
          "instances, so the ~±9-point Acc@15 intervals of 16 instances should become ~±4.5 at 64, enough to "
          "exclude 0 for a +6-point effect; the measured widths are below.")
    for split, (instances, n_pairs) in extra_of.items():
        methods, comparisons = methods_of(S, split)
        today = evaluate_split(S, split, methods, keep_matches=True)
        artefact, dataset = extra_pairs(S, split, instances, n_pairs)
        feats = ensure_features(artefact, dataset, S.features.extractor, S.features.max_keypoints)
        extra = evaluate_pairs((dataset[i] for i in range(len(dataset))), methods, S.features.max_keypoints,
                               features_of=stored_features(feats), keep_matches=True)
        for r in extra:
            r["pair"] += PAIR_OFFSET
        print(f"\n## {split}")
        for method in methods:
            acc = [accuracy_at([r["rot_err"] for r in rs if r["method"] == method.name], 15)
                   for rs in (today, today + extra)]
            print(f"{method.name}: Acc@15 {acc[0]:.1f} % on the test pairs of `make figures`, {acc[1]:.1f} % with "
                  "the extra ones")
        report(today, comparisons, "The test pairs of `make figures`", args.boot)
        report(today + extra, comparisons, "With the extra pairs", args.boot)


if __name__ == "__main__":
    main()
