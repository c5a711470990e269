import json
from dataclasses import asdict
from pathlib import Path

import pytest

from lfm3d import report
from lfm3d.experiments import results
from lfm3d.experiments.rows import seed_row
from lfm3d.report import Record, records_table, update_results


def rec(row, value, metric="acc@15", split="shoe", seed=0):
    return Record("table1", row, split, metric, value, value - 1, value + 1, "smoke", seed)


def test_update_replaces_same_key_and_keeps_others(tmp_path):
    path = tmp_path / "results.json"
    update_results(path, [rec("a", 10.0), rec("b", 20.0)])
    update_results(path, [rec("a", 12.0), rec("a", 5.0, seed=1)])
    got = {(r["row"], r["seed"]): r["value"] for r in json.loads(path.read_text())}
    assert got == {("a", 0): 12.0, ("b", 0): 20.0, ("a", 1): 5.0}


def test_non_finite_is_refused(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        update_results(tmp_path / "r.json", [rec("a", float("nan"))])


def test_markdown_table_puts_paper_beside_ours():
    text = records_table([rec("ours", 30.0)], ("acc@15",), ("shoe",),
                          paper={"Theirs": {"shoe": {"acc@15": 40.2}}}, paper_rows={"ours": "Theirs"})
    lines = text.splitlines()
    assert lines[2] == "| ours | 30.0 [29.0, 31.0] |"
    assert lines[3] == "| *paper: Theirs* | *40.2* |"


def as_json(table, row, split, metric, value, lo, hi):
    return asdict(Record(table, row, split, metric, value, lo, hi, "smoke", 0))


def test_verdicts_follow_the_interval():
    assert results.verdict(0.5, 3.0) == results.SIGNIFICANT
    assert results.verdict(-3.0, -0.1) == results.REVERSED
    assert results.verdict(-1.0, 2.0) == results.UNRESOLVED
    assert results.verdict(None, None) == results.MISSING


def test_claims_read_paired_differences_and_separated_intervals():
    records = [as_json("table1", "LFM-3D NOCS (shoe)", "shoe", "acc@15", 30.0, 20.0, 40.0),
               as_json("table1", "SG-Finetuned (shoe)", "shoe", "acc@15", 10.0, 5.0, 15.0),
               as_json("table1", "LFM-3D NOCS (shoe)", "shoe", "acc@15 - SG-Finetuned (shoe)", 20.0, 8.0, 31.0),
               as_json("table1", "2D matcher (pretrained)", "shoe", "acc@15", 6.0, 2.0, 11.0),
               as_json("table1", "SG-Finetuned (shoe)", "shoe", "acc@15 - 2D matcher (pretrained)", 4.0, 1.0, 7.0),
               as_json("table1", "SG-Finetuned (camera)", "camera", "acc@15", 30.0, 20.0, 40.0),
               as_json("table1", "2D matcher (pretrained)", "camera", "acc@15", 10.0, 5.0, 15.0),
               as_json("fig4", "LFM-3D MDE (camera)", "camera", "recall_gain", -4.0, -6.0, -1.0),
               as_json("fig4", "LFM-3D NOCS (shoe)", "shoe", "recall_gain", 0.3, -0.1, 0.8)]
    ref = "LFM-3D NOCS (shoe, rendered NOCS)"
    records += [as_json("signal_noise", f"{ref}, fed rendered NOCS + noise σ = 0", "shoe", "precision", 40.0, 33.0, 46.0),
                as_json("signal_noise", f"{ref}, fed rendered NOCS + noise σ = 0", "shoe", "nocs_cm", 0.0, None, None),
                as_json("signal_noise", f"{ref}, fed the NOCS network", "shoe", "precision", 1.0, 0.5, 2.0),
                as_json("signal_noise", f"{ref}, fed the NOCS network", "shoe", "nocs_cm", 5.7, None, None)]
    found = {c: (e, v) for c, e, v in results.claims(records)}
    shoe = found["Table 1: LFM-3D NOCS (shoe) beats SG-Finetuned (shoe) on shoe 90–120° pairs (Acc@15)"]
    assert shoe == ("Acc@15 30.0 [20.0, 40.0] vs 10.0 [5.0, 15.0]; paired difference 20.0 [8.0, 31.0]",
                    results.SIGNIFICANT)
    assert found["Fig. 4: LFM-3D raises the match recall over the finetuned 2D model (camera)"][1] == results.REVERSED
    # the paper's +6.2 recall gain lies above [-0.1, 0.8]
    shoe_gain = next(v for c, v in found.items() if c.startswith("Fig. 4: LFM-3D raises the match recall") and "(shoe)" in c)
    assert shoe_gain == ("max-recall gain 0.3 [-0.1, 0.8] points; smaller than the paper's (+6.2 lies above the "
                         "interval)", results.UNRESOLVED)
    # finetuned 10 [5, 15] vs pretrained 6 [2, 11]: the intervals overlap, the paired difference decides
    assert found["Table 1: finetuning on object renders beats the pretrained 2D matcher (shoe)"] == (
        "Acc@15 10.0 [5.0, 15.0] vs 6.0 [2.0, 11.0]; paired difference 4.0 [1.0, 7.0]", results.SIGNIFICANT)
    # separated intervals without the paired record are not read as a paired result
    assert found["Table 1: finetuning on object renders beats the pretrained 2D matcher (camera)"][1] == results.MISSING
    noise = next(v for c, v in found.items() if c.startswith("beyond the paper: LFM-3D's gain needs"))
    assert noise == ("precision by input error 0.0 cm: 40.0; with the NOCS network (5.7 cm): 1.0 [0.5, 2.0]",
                     results.SIGNIFICANT)
    assert found["Table 1: LFM-3D MDE (camera) beats SG-Finetuned (camera) on camera 90–120° pairs (Acc@15)"][1] \
        == results.MISSING


def test_claims_need_every_training_seed_to_agree():
    lfm, ft = "LFM-3D NOCS (shoe)", "SG-Finetuned (shoe)"
    lfm1, ft1 = seed_row(lfm, 1), seed_row(ft, 1)

    def claim(seed1_interval):
        records = [as_json("table1", lfm, "shoe", f"acc@15 - {ft}", 20.0, 8.0, 31.0),
                   as_json("table1", lfm1, "shoe", f"acc@15 - {ft1}", 5.0, *seed1_interval)]
        records += [as_json("table1", n, "shoe", "acc@15", 10.0, 5.0, 15.0) for n in (lfm, ft, lfm1, ft1)]
        found = {c: (e, v) for c, e, v in results.claims(records)}
        return found[f"Table 1: {lfm} beats {ft} on shoe 90–120° pairs (Acc@15)"]

    evidence, verdict = claim((1.0, 9.0))          # both seeds' intervals above 0: one flat verdict
    assert verdict == results.SIGNIFICANT
    assert evidence.startswith("first training seed: ") and "→ holds; training seed 1: " in evidence
    assert evidence.endswith("5.0 [1.0, 9.0] → holds")
    evidence, verdict = claim((-2.0, 9.0))         # seed 1 contains 0: the claim does not stand
    assert verdict == results.DISAGREE and evidence.endswith("5.0 [-2.0, 9.0] → not resolved")
    assert all(v.count("(") <= 1 for _, _, v in results.claims([]))
    # both seeds hold but only one interval lies below the paper's gain: still agreeing seeds
    fig4 = [as_json("fig4", lfm, "shoe", "recall_gain", 3.0, 1.0, 5.0),
            as_json("fig4", lfm1, "shoe", "recall_gain", 5.0, 2.0, 9.0)]
    fig4 += [as_json("fig4", n, "shoe", "max_recall", 9.0, 8.0, 10.0) for n in ("SG + NOCS (shoe)", seed_row("SG + NOCS (shoe)", 1))]
    (gain,) = [(e, v) for c, e, v in results.claims(fig4) if c.startswith("Fig. 4: LFM-3D raises") and "(shoe)" in c]
    assert gain[1] == results.SIGNIFICANT
    assert "1.0, 5.0] points; smaller than the paper's" in gain[0] and "9.0] points;" not in gain[0]


def test_results_markdown_puts_every_table_beside_the_paper(tmp_path):
    records = [as_json("table1", "SIFT + MNN", s, "acc@15", 1.0, 0.0, 2.0) for s in ("unseen", "shoe")]
    records.append(as_json("table4", "LFM-3D (512)", "shoe", "acc@5", 3.0, 1.0, 5.0))
    report.write_json(tmp_path / "results.json", records)
    text = results.write_results_markdown(tmp_path).read_text()
    assert text.startswith("# Results at scale `smoke`, seed 0\n")
    table1 = text[text.index("## Table 1"):]
    assert "| method | shoe acc@5 | shoe acc@10 | shoe acc@15 | unseen acc@5 |" in table1   # shoe first
    assert "| *paper: SIFT + MNN* | *4.0* | *7.8* | *11.8* | *4.8* | *9.2* | *12.9* |" in table1
    assert "| *paper: SP (1024) + LFM-3D* | *14.3* | *29.3* | *40.2* |" in text      # 512 -> the paper's 1024


def test_metric_order_and_decimals():
    assert sorted(["precision", "auc@10", "acc@15", "acc@5", "acc@10"], key=report.metric_order) == \
        ["acc@5", "acc@10", "acc@15", "auc@10", "precision"]
    text = records_table([Record("depth", "net", "synthetic", "absrel", 0.0404, None, None, "smoke", 0)],
                          ("absrel",), ("synthetic",), digits=3)
    assert "| net | 0.040 |" in text


def test_nbrun_results_rewrites_results_md(tmp_path, capsys):
    from lfm3d.experiments import nbrun

    assert nbrun.main(["--scale", "smoke", "--results", "--output-dir", str(tmp_path)]) == 2
    assert "no results.json" in capsys.readouterr().err
    update_results(tmp_path / "results.json", [rec("SIFT + MNN", 3.0)])
    readme = (nbrun.REPO_ROOT / "README.md").read_text()
    assert nbrun.main(["--scale", "smoke", "--results", "--output-dir", str(tmp_path)]) == 0
    assert (nbrun.REPO_ROOT / "README.md").read_text() == readme      # only figures/ writes the README block
    text = (tmp_path / "RESULTS.md").read_text()
    assert text.startswith("# Results at scale `smoke`, seed 0") and "| SIFT + MNN | – | – | 3.0 [2.0, 4.0] |" in text


def test_results_header_comes_from_the_records_not_the_command_line(tmp_path, capsys):
    """`nbrun --results --scale paper` over records made at `smoke` is headed `smoke`; records
    of two scales are refused (defect: the header used to follow --scale)."""
    from lfm3d.experiments import nbrun

    update_results(tmp_path / "results.json", [rec("SIFT + MNN", 3.0)])
    assert nbrun.main(["--scale", "paper", "--results", "--output-dir", str(tmp_path)]) == 0
    assert (tmp_path / "RESULTS.md").read_text().startswith("# Results at scale `smoke`, seed 0")
    update_results(tmp_path / "results.json", [Record("table1", "x", "shoe", "acc@5", 1.0, 0.0, 2.0, "small", 0)])
    assert nbrun.main(["--results", "--output-dir", str(tmp_path)]) == 2
    assert "2 (scale, seed) combinations" in capsys.readouterr().err


def test_a_full_run_writes_results_json_anew_and_a_partial_one_merges(tmp_path, monkeypatch):
    """Records of a row no notebook makes any more (e.g. a dropped noise level) do not survive a
    run of every notebook; `--only` keeps the other notebooks' records."""
    from lfm3d.experiments import nbrun

    path = tmp_path / "results.json"
    update_results(path, [rec("stale row", 1.0)])
    monkeypatch.setattr(nbrun, "execute", lambda py, scale, out, seed, timeout: update_results(
        Path(out) / "results.json", [rec(py.stem, 2.0)]))
    assert nbrun.main(["--scale", "smoke", "--output-dir", str(tmp_path), "--only", "01"]) == 0
    assert {r["row"] for r in report.load_results(path)} == {"stale row", "01_data"}
    assert nbrun.main(["--scale", "smoke", "--output-dir", str(tmp_path)]) == 0
    assert {r["row"] for r in report.load_results(path)} == {py.stem for py in nbrun.discover()}
    assert not (tmp_path / "results.previous.json").exists()


def test_a_run_drops_the_records_of_other_runs_before_writing(tmp_path):
    path = tmp_path / "results.json"
    report.update_results(path, [report.Record("t", "a", "shoe", "acc@5", 1.0, None, None, "small", 0),
                                 report.Record("t", "a", "shoe", "acc@5", 2.0, None, None, "release", 0),
                                 report.Record("t", "a", "shoe", "acc@5", 3.0, None, None, "release", 1)])
    assert report.drop_other_runs(path, "release", 0) == 2
    assert [(r["scale"], r["value"]) for r in report.load_results(path)] == [("release", 2.0)]
    assert report.drop_other_runs(path, "release", 0) == 0 and report.drop_other_runs(tmp_path / "none.json", "x", 0) == 0


@pytest.mark.parametrize("value, lo, hi, verdict", [(1.45, 1.3, 1.6, "holds"), (1.68, 1.55, 1.8, "close, not reached"),
                                                    (5.9, 5.5, 6.3, "not reproduced")])
def test_the_nocs_claim_compares_the_interval_with_the_papers_error(value, lo, hi, verdict):
    rec = asdict(Record("nocs", "nocs_net, unseen instances", "synthetic", "nocs_cm", value, lo, hi, "release", 0))
    (claim,) = [c for c in results.claims([rec]) if "NOCS network" in c[0]]
    assert claim[1].startswith(f"{value:.2f} [{lo:.2f}, {hi:.2f}]") and claim[2].startswith(verdict)


def test_targets_are_read_off_the_records_at_every_seed():
    ft, lfm, gt = "SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)", results.GROUND_TRUTH_ROW
    ft1, lfm1 = seed_row(ft, 1), seed_row(lfm, 1)
    records = [as_json("table1", gt, "shoe", "median_matches", 41.0, None, None),
               as_json("table1", gt, "shoe", "acc@15", 80.0, 70.0, 90.0),
               as_json("fig4", ft, "shoe", "max_recall", 26.0, 20.0, 30.0),
               as_json("fig4", ft1, "shoe", "max_recall", 24.0, 18.0, 29.0),
               as_json("fig4", lfm, "shoe", "recall_gain", 6.0, 1.0, 9.0),
               as_json("fig4", lfm1, "shoe", "recall_gain", 5.5, 0.5, 8.0),
               as_json("table1", lfm, "shoe", f"acc@15 - {ft}", 3.0, -1.0, 7.0),
               as_json("table1", ft, "shoe", "acc@15 - 2D matcher (pretrained)", 9.0, 2.0, 15.0)]
    found = {w: (p, o, t, m) for w, p, o, t, m in results.targets(records)}
    assert found["ground-truth matches per shoe pair (median)"] == ("–", "41.0", "≥ 40", "met")
    assert found["pose from all ground-truth matches, shoe Acc@15 (%)"][3] == "missed (by 5.0)"     # 80 < 85
    # seed 0 meets 25 %, seed 1 does not: missed by seed 1's shortfall, both shown
    paper, ours, target, met = found[f"{ft} Fig. 4 max recall (%)"]
    assert (paper, met) == ("44.3", "missed (by 1.0)") and "training seed 1: 24.0 [18.0, 29.0]" in ours
    assert found[f"{lfm} − {ft}: max-recall gain (points)"][2:] == ("≥ 5, interval above 0", "met")
    acc = found[f"{lfm} − {ft}: Acc@15, paired (points)"]
    assert acc[0] == "+8.6" and acc[3] == "missed (lower end -1.0)"   # 40.2 - 31.6 in the paper; ours contains 0
    assert found[f"{ft} − 2D matcher (pretrained): Acc@15 on shoe, paired (points)"][::3] == ("+23.0", "met")
    assert found[f"{ft} Acc@15 (%)"][1:] == ("–", "≥ 15", results.MISSING)


def test_the_power_note_reads_the_headline_intervals_and_halves_them_for_four_times_the_instances():
    S = results.get_scale("release")
    ref = "SG-Finetuned (shoe)"
    recs = [asdict(Record("table1", "LFM-3D NOCS (shoe)", "shoe", f"acc@15 - {ref}", 4.7, -3.0, 14.0, "release", 0)),
            asdict(Record("table1", seed_row("LFM-3D NOCS (shoe)", 1), "shoe", f"acc@15 - {seed_row(ref, 1)}",
                          7.8, 0.0, 15.0, "release", 0)),
            # neither is the headline comparison: the rendered-NOCS bound, another split
            asdict(Record("table1", "LFM-3D NOCS (shoe, rendered NOCS)", "shoe", f"acc@15 - {ref}", 76.6, 67.0, 87.0,
                          "release", 0)),
            asdict(Record("table1", "LFM-3D NOCS (shoe)", "camera", f"acc@15 - {ref}", 0.0, -20.0, 20.0, "release", 0)),
            *(asdict(Record("table1", row, "shoe", "acc@15", 10.0, 5.0, 15.0, "release", 0))
              for row in (ref, seed_row(ref, 1)))]
    note = results.power_note(recs, "release")
    assert f"{S.data.test_pairs} pairs a seen class, of {S.data.test_instances} instances" in note
    assert "±7.5–8.5 points" in note and "about ±3.8–4.2, enough" in note     # half-widths 7.5 and 8.5, halved
    assert f"({4 * S.data.test_instances} instances, {4 * S.data.test_pairs} pairs)" in note
    assert results.power_note(recs[2:], "release") == ""
