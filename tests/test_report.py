import json

import pytest

from lfm3d.report import Record, markdown_table, update_results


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
    text = markdown_table([rec("ours", 30.0)], ("acc@15",), ("shoe",),
                          paper={"Theirs": {"shoe": {"acc@15": 40.2}}}, paper_rows={"ours": "Theirs"})
    lines = text.splitlines()
    assert lines[2] == "| ours | 30.0 [29.0, 31.0] |"
    assert lines[3] == "| *paper: Theirs* | *40.2* |"
