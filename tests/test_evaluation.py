"""The evaluation layer on hand-built cases: Fig. 4 statistics, paired differences, records, the
row catalogue and the memoized matcher (lfm3d.statistics, lfm3d.report, lfm3d.evaluation,
lfm3d.experiments.rows / tables / matchers)."""
import numpy as np
import pytest

from lfm3d import baselines, evaluation, report, statistics
from lfm3d.experiments import matchers, paper, rows, tables
from lfm3d.experiments.scales import get_scale

GT0 = np.array([0, 1, 2, -1])        # keypoints 0..2 have ground-truth matches, 3 has none


def _record(method, pair, matches0, scores0, gt0=GT0, rot_err=0.0):
    return {"method": method, "pair": pair, "matches0": np.array(matches0), "scores0": np.array(scores0, float),
            "gt0": np.array(gt0), "rot_err": rot_err}


# reference: one correct match (score 0.8) and one wrong (0.7): max recall 1/3, precision 1 there
REF = ([0, 3, -1, -1], [0.8, 0.7, 0.0, 0.0])
# other: two wrong matches scored above two correct ones
OTHER = ([0, 1, 5, 2], [0.5, 0.3, 0.9, 0.8])


def test_pr_counts_pool_to_the_curve_by_its_definition():
    recs = [_record("a", 0, *OTHER), _record("a", 1, *REF)]
    t = np.linspace(0, 1, 11)
    counts = statistics.pr_counts(recs, t)
    precision, recall = statistics._curve(counts)
    # the pooled curve by its definition, one threshold at a time
    for k, thr in enumerate(t):
        kept = [(r["matches0"][r["scores0"] >= thr], r["gt0"][r["scores0"] >= thr]) for r in recs]
        predicted = sum(int(((m >= 0) & (g != -2)).sum()) for m, g in kept)
        correct = sum(int(((m >= 0) & (m == g)).sum()) for m, g in kept)
        assert recall[k] == pytest.approx(correct / 6)
        assert (np.isnan(precision[k]) and predicted == 0) or precision[k] == pytest.approx(correct / predicted)
    # by hand, pair 0 at threshold 0.4: only keypoints 0 (correct), 2 and 3 (wrong) are kept
    assert counts["predicted"][0, 4] == 3 and counts["correct"][0, 4] == 1 and counts["gt"][0] == 3


def test_fig4_statistics_on_a_hand_built_case():
    recs = [_record(m, p, *x) for p in (0, 1) for m, x in (("finetuned", REF), ("lfm3d", OTHER))]
    out = statistics.pr_summary(recs, "finetuned", n_boot=50)
    rows = {r["method"]: r for r in out["rows"]}
    lfm = rows["lfm3d"]
    # recall at threshold 0: 2 of 3 vs 1 of 3; the best precision with recall >= 1/3 is 2/4 (threshold
    # <= 0.3) against 1/3 (0.3 < t <= 0.5); the reference's own precision there is 1
    assert lfm["max_recall"] == pytest.approx(200 / 3)
    assert lfm["recall_gain"] == pytest.approx(100 / 3)
    assert lfm["precision@baseline_max_recall"] == pytest.approx(50.0)
    assert lfm["precision_gain@baseline_max_recall"] == pytest.approx(-50.0)
    assert rows["finetuned"]["recall_gain"] == pytest.approx(0.0)
    # the two pairs are identical: every bootstrap resample pools to the same numbers
    for stat in statistics.FIG4_STATS:
        assert lfm[f"{stat}_lo"] == pytest.approx(lfm[stat]) and lfm[f"{stat}_hi"] == pytest.approx(lfm[stat])
    assert set(out["curves"]) == {"finetuned", "lfm3d"}


def test_fig4_precision_of_a_curve_short_of_the_reference_recall_is_read_at_its_own_max():
    """A variant whose curve stops below the reference's max recall: precision is read at the
    highest recall both reach (here the variant's 1/3), not left undefined."""
    recs = [_record(m, p, *x) for p in (0, 1) for m, x in (("finetuned", OTHER), ("short", REF))]
    short = {r["method"]: r for r in statistics.pr_summary(recs, "finetuned", n_boot=20)["rows"]}["short"]
    # recall >= 1/3: the short curve's best precision is 1 (threshold in (0.7, 0.8]); the
    # reference's is 1/3 at thresholds in (0.3, 0.5] and 2/4 at <= 0.3: 1/2
    assert short["max_recall"] == pytest.approx(100 / 3) and short["recall_gain"] == pytest.approx(-100 / 3)
    assert short["precision@baseline_max_recall"] == pytest.approx(100.0)
    assert short["precision_gain@baseline_max_recall"] == pytest.approx(50.0)
    nothing = statistics.fig4_statistics(np.full(3, np.nan), np.zeros(3), np.ones(3), np.full(3, 0.5))
    assert np.isnan(nothing["precision@baseline_max_recall"])      # no correct match at all: 0 recall
    none = statistics.fig4_statistics(np.ones(3), np.full(3, 0.5), np.ones(3), np.full(3, np.nan))
    assert np.isnan(none["precision@baseline_max_recall"])          # a reference without recall


def test_fig4_intervals_of_a_method_do_not_depend_on_the_other_methods():
    rng = np.random.default_rng(1)
    recs = []
    for p in range(12):
        gt = np.arange(20)
        for m, p_correct in (("extra", 0.5), ("ref", 0.3), ("new", 0.6)):
            matches = np.where(rng.random(20) < p_correct, gt, (gt + 1) % 20)
            recs.append(_record(m, p, matches, rng.random(20), gt) | {"instance": f"shoe/{p % 4}"})
    with_extra = {r["method"]: r for r in statistics.pr_summary(recs, "ref", n_boot=100)["rows"]}["new"]
    alone = [r for r in recs if r["method"] != "extra"][::-1]         # and in another order
    without = {r["method"]: r for r in statistics.pr_summary(alone, "ref", n_boot=100)["rows"]}["new"]
    assert with_extra == without


def test_bootstrap_interval_over_pairs_brackets_the_pooled_value():
    rng = np.random.default_rng(0)
    recs = []
    for p in range(20):
        gt = np.arange(30)
        for m, p_correct in (("ref", 0.3), ("new", 0.6)):
            correct = rng.random(30) < p_correct
            matches = np.where(correct, gt, (gt + 1) % 30)
            recs.append(_record(m, p, matches, rng.random(30), gt))
    row = {r["method"]: r for r in statistics.pr_summary(recs, "ref", n_boot=200)["rows"]}["new"]
    assert row["recall_gain_lo"] < row["recall_gain"] < row["recall_gain_hi"]
    assert row["recall_gain_lo"] > 0          # 0.6 vs 0.3 correct over 600 matches: clearly positive


def test_precision_at_unreachable_recall_is_nan_and_records_skip_it():
    assert np.isnan(statistics.precision_at_recall(np.array([1.0, np.nan]), np.array([0.2, 0.0]), 0.5))
    assert statistics.precision_at_recall(np.array([0.5, 1.0]), np.array([0.6, 0.2]), 0.5) == 0.5
    row = {"method": "m", "max_recall": 10.0, "max_recall_lo": 5.0, "max_recall_hi": 15.0}
    for stat in statistics.FIG4_STATS[1:]:
        row.update({stat: np.nan, f"{stat}_lo": np.nan, f"{stat}_hi": np.nan})
    recs = report.pr_records([row], "fig4", "shoe", "smoke")
    assert [(r.metric, r.value, r.ci_low, r.ci_high) for r in recs] == [("max_recall", 10.0, 5.0, 15.0)]


def test_records_without_matches_are_refused():
    with pytest.raises(ValueError, match="keep_matches"):
        statistics.pr_counts([{"method": "m", "pair": 0}], np.linspace(0, 1, 3))
    with pytest.raises(ValueError, match="reference"):
        statistics.pr_summary([_record("a", 0, *REF)], "missing")


def test_paired_differences_pair_each_lfm3d_row_with_its_2d_reference():
    errs = {"LFM-3D NOCS (shoe)": [1.0, 1.0, 20.0, 20.0], "SG-Finetuned (shoe)": [1.0, 20.0, 20.0, 20.0]}
    recs = [{"method": m, "pair": p, "rot_err": e} for m, es in errs.items() for p, e in enumerate(es)]
    diffs = {d["metric"]: d for d in tables.paired_row_differences(recs, n_boot=100)}
    assert set(diffs) == {"Acc@5", "Acc@10", "Acc@15", "AUC@10"}
    assert diffs["Acc@5"]["difference"] == pytest.approx(25.0)     # 2 of 4 vs 1 of 4 pairs
    assert diffs["Acc@5"]["reference"] == "SG-Finetuned (shoe)" and diffs["Acc@5"]["pairs"] == 4
    records = report.difference_records({"shoe": list(diffs.values())}, "table1", "smoke")
    assert {r.metric for r in records} == {"acc@5 - SG-Finetuned (shoe)", "acc@10 - SG-Finetuned (shoe)",
                                           "acc@15 - SG-Finetuned (shoe)", "auc@10 - SG-Finetuned (shoe)"}


def test_memoized_matcher_calls_once_per_pair():
    calls = []

    def match(pair, f0, f1):
        calls.append(1)
        return np.array([len(calls)]), np.array([1.0])

    cached = evaluation.memoized_matcher(match)
    pair, other = {"rgb0": np.zeros(1), "rgb1": np.zeros(1)}, {"rgb0": np.zeros(1), "rgb1": np.zeros(1)}
    f0, f1 = {}, {}
    assert cached(pair, f0, f1)[0][0] == 1 and cached(pair, f0, f1)[0][0] == 1
    assert cached(other, f0, f1)[0][0] == 2 and len(calls) == 2


def test_keypoint_counts_keep_the_paper_ratio():
    n = get_scale("smoke").train.max_keypoints
    assert rows.keypoint_counts("smoke") == (n, 2 * n, 4 * n)
    ours_to_paper = rows.table4_paper_rows("smoke")
    assert ours_to_paper[f"LFM-3D ({4 * n})"] == "SP (4096) + LFM-3D"
    assert ours_to_paper[f"SG-Finetuned ({n})"] == "SP (1024) + SG"
    assert set(ours_to_paper.values()) == set(paper.TABLE4)


def test_every_learned_row_names_a_paper_variant_and_a_paper_row():
    names = {v.name for v in matchers.all_variants()}
    for table in (rows.TABLE1_LEARNED, rows.FIG4_SPLITS):
        assert {n for ns in table.values() for n in ns} <= names
    assert set(rows.LEARNED_PAPER_ROWS.values()) <= set(paper.TABLE1)
    with pytest.raises(KeyError, match="no paper variant"):
        matchers.variant_by_name("nope")


def test_table2_rows_name_the_papers():
    assert set(rows.TABLE2_PAPER_ROWS.values()) <= set(paper.TABLE2)
    assert len(rows.TABLE2_PAPER_ROWS) == 2 + len(baselines.NOCS_FILTER_DISTANCES)


def test_report_records_carry_accuracy_and_auc_with_intervals():
    errs = np.array([1.0, 3.0, 8.0, 12.0, 30.0, 180.0])
    recs = [{"method": "m", "pair": p, "rot_err": e, "n_matches": n, "predicted": np.nan, "correct": np.nan,
             "gt": np.nan} for p, (e, n) in enumerate(zip(errs, [10, 40, 12, 30, 7, 90]))]
    records = report.summary_records({"shoe": statistics.summarize(recs, n_boot=50)}, "table1", "smoke")
    by = {r.metric: r for r in records}
    assert set(by) == {"acc@5", "acc@10", "acc@15", "auc@5", "auc@10", "auc@20", "median_matches"}
    assert by["median_matches"].value == 21.0 and by["median_matches"].ci_low is None   # (12 + 30) / 2
    assert by["acc@10"].value == pytest.approx(100 * 3 / 6)       # 1, 3 and 8 degrees
    assert by["acc@10"].ci_low <= by["acc@10"].value <= by["acc@10"].ci_high


def test_signal_noise_table_and_records_from_hand_built_rows():
    row = {"method": "oracle σ=0.05", "sigma": 0.05, "nocs_cm": 1.5}
    for col in statistics.ACC_COLUMNS + ("precision",):
        row.update({col: 20.0, f"{col}_lo": 10.0, f"{col}_hi": 30.0})
    base = {**row, "method": "2D"}
    lines = tables.signal_noise_markdown([row], base).splitlines()
    assert lines[2] == "| oracle σ=0.05 | 0.05 | 1.50 | 20.0 [10.0, 30.0] | 20.0 [10.0, 30.0] |"
    assert lines[3].startswith("| 2D | nan | nan |")
    for col in ("recall",):
        row.update({col: 20.0, f"{col}_lo": 10.0, f"{col}_hi": 30.0})
    records = tables.signal_noise_records([row], "smoke", 0)
    assert [r.metric for r in records] == [c.lower() for c in statistics.ACC_COLUMNS] + ["precision", "recall", "nocs_cm"]
    assert all((r.value, r.ci_low, r.ci_high) == (20.0, 10.0, 30.0) for r in records[:-1])
    assert (records[-1].value, records[-1].ci_low) == (1.5, None)


def test_seed_references_pair_every_seed_with_the_unseeded_pretrained_matcher():
    refs = tables.seed_references("release", {"SG-Finetuned (shoe)": rows.PRETRAINED_2D,
                                              "LFM-3D NOCS (shoe)": "SG-Finetuned (shoe)"})
    assert refs[rows.seed_row("SG-Finetuned (shoe)", 1)] == rows.PRETRAINED_2D
    assert refs[rows.seed_row("LFM-3D NOCS (shoe)", 1)] == rows.seed_row("SG-Finetuned (shoe)", 1)
    assert len(refs) == 4                     # the release matchers of the shoe rows have seeds 0 and 1


# Synthetic pairs whose matchers leave RANSAC a real choice (noisy descriptors, noisy points).
# Run both in this process and in fresh ones, so it is code, not a function.
SCENARIO = '''
import json
import numpy as np
from lfm3d import evaluation, geometry


def noisy_planted(pair, f0, f1):
    rng = np.random.default_rng(int(pair["name"][1:]))           # from the pair's identity
    m = np.argsort(pair["perm"])
    m = np.where(rng.random(len(m)) < 0.55, rng.integers(0, len(m), len(m)), m)
    return m, rng.random(len(m)).astype(np.float32)


def scenario():
    pairs, feats = [], {}
    for j in range(4):
        rng = np.random.default_rng(j)
        X = rng.uniform(-0.2, 0.2, (90, 3))
        K = geometry.intrinsics(300.0, 300.0, 128.0, 120.0)
        a = np.radians(30 + 10 * j)
        cams = [geometry.look_at(e, np.zeros(3), np.array([0, 0, 1.0]))
                for e in (np.array([0.8, 0, 0.2]), 0.8 * np.array([np.cos(a), np.sin(a), 0.25]))]
        uv0, uv1 = (geometry.project(K, c, X)[0] for c in cams)
        uv1 = uv1 + rng.normal(0, 1.5, uv1.shape)
        desc = rng.normal(size=(90, 16))
        noisy = desc + rng.normal(0, 0.8, desc.shape)
        unit = lambda d: d / np.linalg.norm(d, axis=1, keepdims=True)
        perm = rng.permutation(90)
        pairs.append({"name": f"p{j}", "category": "synthetic", "K0": K, "K1": K, "perm": perm,
                      "cam_from_world0": cams[0], "cam_from_world1": cams[1]})
        feats[f"p{j}"] = ({"keypoints": uv0, "descriptors": unit(desc)},
                          {"keypoints": uv1[perm], "descriptors": unit(noisy)[perm]}, None)
    methods = [evaluation.Method("MNN", "synthetic", "mnn"), evaluation.Method("ratio", "synthetic", "ratio"),
               evaluation.Method("planted, 55 % outliers", "synthetic", noisy_planted)]
    return pairs, methods, lambda k, pair, extractor: feats[pair["name"]]


def records(order, method_order):
    pairs, methods, features_of = scenario()
    recs = evaluation.evaluate_pairs([pairs[k] for k in order], [methods[m] for m in method_order], 0,
                                     features_of=features_of)
    drop = ("pair", "seconds")
    return {f"{r['method']} | {r['name']}": {k: v for k, v in r.items() if k not in drop} for r in recs}
'''


def test_records_do_not_depend_on_order_other_methods_or_process():
    """The same pairs and methods evaluated in two orders (a method left out of one, the
    process generators disturbed between) and in two fresh processes: identical records."""
    import json
    import subprocess
    import sys

    from test_metrics import _disturb_process_rngs

    env: dict = {}
    exec(SCENARIO, env)
    first = env["records"]([0, 1, 2, 3], [0, 1, 2])
    assert len(first) == 12 and len({r["rot_err"] for r in first.values()}) > 6   # real, varied solves
    _disturb_process_rngs(7)
    second = env["records"]([3, 1, 0, 2], [2, 0])
    assert second == {k: first[k] for k in second} and len(second) == 8
    code = SCENARIO + "\nprint(json.dumps(records([0, 1, 2, 3], [0, 1, 2])))"
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
            for _ in range(2)]
    assert runs[0] == runs[1] == json.dumps(first) + "\n"
