"""`nbrun --compare` on two hand-made results files with known differences, and RESULTS.md
quoting the summary it writes (lfm3d.experiments.compare)."""
import json

import pytest

from lfm3d.experiments import compare, nbrun, results


def rec(table, row, split, metric, value, lo, hi):
    return {"table": table, "row": row, "split": split, "metric": metric, "value": value, "ci_low": lo,
            "ci_high": hi, "scale": "smoke", "seed": 0}


LFM, FT = "LFM-3D NOCS (shoe)", "SG-Finetuned (shoe)"
A = [rec("table1", FT, "shoe", "acc@15", 50.0, 40.0, 60.0),
     rec("table1", FT, "shoe", "acc@10", 30.0, 20.0, 40.0),
     rec("fig4", LFM, "shoe", "recall_gain", 8.0, 2.0, 12.0),          # interval above 0: holds, target met
     rec("table1", "SIFT + MNN", "shoe", "acc@5", 1.0, 0.0, 2.0),       # vanishes
     rec("depth", "depth_net", "synthetic", "train_s", 10.0, None, None)]    # timing: never compared
B = [A[0],
     rec("table1", FT, "shoe", "acc@10", 30.0 + 5e-10, 20.0, 40.0),    # within 1e-9
     rec("fig4", LFM, "shoe", "recall_gain", 8.0, -1.0, 12.0),         # moved by 3: the interval now holds 0
     rec("table1", "SIFT + MNN", "camera", "acc@5", 1.0, 0.0, 2.0),     # appears
     rec("depth", "depth_net", "synthetic", "train_s", 99.0, None, None)]


def test_compare_counts_moves_and_changed_verdicts():
    s = compare.compare_results(A, B)
    assert (s["common"], s["identical"], s["within_tolerance"], s["moved"]) == (3, 1, 1, 1)
    (move,) = s["largest_moves"]
    assert (move["row"], move["metric"], move["move"]) == (LFM, "recall_gain", pytest.approx(3.0))
    assert move["a"] == [8.0, 2.0, 12.0] and move["b"] == [8.0, -1.0, 12.0]
    assert s["appeared"] == ["table1 | SIFT + MNN | camera | acc@5"]
    assert s["vanished"] == ["table1 | SIFT + MNN | shoe | acc@5"]
    changed = {c["what"]: (c["a"], c["b"]) for c in s["verdicts"]["changed"]}
    assert len(changed) == 2 and s["verdicts"]["compared"] == len(results.claims(A)) + len(results.targets(A))
    (claim,) = [w for w in changed if w.startswith("claim: Fig. 4: LFM-3D raises the match recall") and "(shoe)" in w]
    assert changed[claim] == (results.SIGNIFICANT, results.UNRESOLVED)
    (target,) = [w for w in changed if w.startswith("target:") and "max-recall gain" in w]
    assert changed[target][0] == "met" and changed[target][1].startswith("missed")
    assert not compare.agrees(s) and compare.agrees(compare.compare_results(A, A))
    loose = compare.compare_results(A, B, tolerance=5.0)       # the move of 3 within a loose tolerance
    assert (loose["moved"], loose["within_tolerance"]) == (0, 2)


def test_compare_flag_prints_writes_a_summary_and_results_md_quotes_it(tmp_path, capsys):
    a, b, summary = tmp_path / "a.json", tmp_path / "b.json", tmp_path / "rerun.json"
    a.write_text(json.dumps(A))
    b.write_text(json.dumps(B))
    assert nbrun.main(["--compare", str(a), str(b), str(summary)]) == 1         # they differ
    out = capsys.readouterr().out
    assert "3 records in common: 1 identical, 1 within 1e-09, 1 moved" in out
    assert "moved by 3: fig4 | LFM-3D NOCS (shoe) | shoe | recall_gain: 8.0 [2.0, 12.0] -> 8.0 [-1.0, 12.0]" in out
    assert "1 appeared:\n  table1 | SIFT + MNN | camera | acc@5" in out and "verdicts:" in out and "2 changed" in out
    assert nbrun.main(["--compare", str(a), str(a)]) == 0
    (tmp_path / "results.json").write_text(json.dumps(A))
    md = results.write_results_markdown(tmp_path).read_text()
    compared = len(results.claims(A)) + len(results.targets(A))
    assert "moved records by table | split: fig4 | shoe: 1" in out
    assert ("of 3 records in common, 1 identical, 1 within 1e-09, 1 moved (at most by 3; by table | split: fig4 | shoe 1); "
            "1 appeared, 1 vanished; "
            f"{compared - 2} of {compared} verdicts the same.") in md
    assert "(the last measured rerun of the same code against another, `rerun.json`)" in md
    nbrun.main(["--compare", str(a), str(b), str(summary), "--about", "run B against run A"])   # what the runs are
    assert "**Rerun agreement** (run B against run A, `rerun.json`)" in results.write_results_markdown(tmp_path).read_text()
    with pytest.raises(SystemExit):
        nbrun.main(["--about", "no comparison"])


@pytest.mark.parametrize("content", ["not json", json.dumps({"a": 1}), json.dumps([{"table": "t"}])])
def test_compare_refuses_a_file_that_is_not_a_results_json(tmp_path, capsys, content):
    good, bad = tmp_path / "a.json", tmp_path / "bad.json"
    good.write_text(json.dumps(A))
    bad.write_text(content)
    assert nbrun.main(["--compare", str(good), str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0]
    assert nbrun.main(["--compare", str(good)]) == 2
    (tmp_path / "results.json").write_text(json.dumps(A))
    (tmp_path / "rerun.json").write_text(content)
    with pytest.raises(ValueError, match="rerun.json"):
        results.write_results_markdown(tmp_path)


@pytest.mark.notebooks
def test_two_fresh_smoke_runs_give_identical_results(tmp_path):
    """`nbrun --scale smoke --only 09` twice, each as on a fresh clone (its own empty runs/ cache
    and models/), in two processes at once: results.json byte-identical (no timing records
    there; they would be left out), hence RESULTS.md too. 09 renders, trains the smoke NOCS
    networks and matchers, and evaluates poses and matches: the cheapest notebook that does."""
    import os
    import subprocess
    import sys

    procs = []
    for run in ("a", "b"):
        env = dict(os.environ, LFM3D_RUNS=str(tmp_path / run / "runs"), LFM3D_MODELS=str(tmp_path / run / "models"),
                   PYOPENGL_PLATFORM="egl", OMP_NUM_THREADS="1")
        command = [sys.executable, "-m", "lfm3d.experiments.nbrun", "--scale", "smoke", "--only", "09",
                   "--output-dir", str(tmp_path / run / "figures")]
        (tmp_path / run).mkdir()
        log = open(tmp_path / run / "log", "w")        # a file, not a pipe: neither run waits on a reader
        procs.append((subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT), log))
    for p, log in procs:
        p.wait(timeout=900)
        log.close()
        assert p.returncode == 0, open(log.name).read()[-2000:]
    a, b = (json.loads((tmp_path / run / "figures" / "results.json").read_text()) for run in ("a", "b"))
    assert len(a) > 10 and [r for r in a if not compare.is_timing(r)] == [r for r in b if not compare.is_timing(r)]
    assert compare.agrees(compare.compare_results(a, b))
    if not any(map(compare.is_timing, a + b)):
        assert (tmp_path / "a" / "figures" / "results.json").read_bytes() == \
            (tmp_path / "b" / "figures" / "results.json").read_bytes()
    md_a, md_b = ((tmp_path / run / "figures" / "RESULTS.md").read_text() for run in ("a", "b"))
    assert md_a == md_b
