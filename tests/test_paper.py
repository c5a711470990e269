"""The transcribed paper numbers, and where our rows sit beside them, agree with the paper's
LaTeX source (paper/lfm3d-paper.tex), read independently: each table's rows by name."""
import re

import pytest

from lfm3d.baselines import NOCS_FILTER_DISTANCES
from lfm3d.experiments import paper, rows
from lfm3d.experiments.cache import REPO_ROOT

TEX = (REPO_ROOT / "paper" / "lfm3d-paper.tex").read_text()


def _name(cell: str) -> str:
    """A LaTeX method cell as paper.py spells it: no \\textit, no math dollars, no copy note."""
    cell = re.sub(r"\\textit\{([^}]*)\}", r"(\1)" if "(" not in cell else r"\1", cell)
    cell = re.sub(r"\(\(([^)]*)\)\)", r"(\1)", cell).replace("$", "").replace(" (copied from Table 1)", "")
    return re.sub(r"\s+", " ", cell).strip()


def _tex_table(label: str) -> dict[str, list[float | None]]:
    """Method name -> numeric cells of each body row of the tabular before \\label{label}."""
    end = TEX.index(f"\\label{{{label}}}")
    start = TEX.rindex("\\begin{tabular}", 0, end)
    body = TEX[start:TEX.index("\\end{tabular}", start)].split("\\midrule", 1)[1]
    body = "\n".join(line.split("%")[0] for line in body.splitlines())      # no LaTeX comments
    table = {}
    for line in body.replace("\\midrule", "").replace("\\bottomrule", "").split("\\\\"):
        cells = [re.sub(r"\\textbf\{([^}]*)\}", r"\1", c).strip() for c in line.split("&")]
        cells = [c for c in cells if c]
        if label == "tab:rel_pose_results" and cells:
            cells = cells[1:]                 # Table 1's first column is the row number
        if len(cells) >= 4:
            table[_name(cells[0])] = [None if c == "-" else float(c) for c in cells[1:]]
    return table


TABLES = [("tab:rel_pose_results", paper.TABLE1), ("tab:rel_pose_baselines_appendix", paper.TABLE2),
          ("tab:rel_pose_unseen_results", paper.TABLE3), ("tab:num_keypoints_ablation", paper.TABLE4)]


@pytest.mark.parametrize("label,table", TABLES)
def test_tables_match_latex_row_by_row(label, table):
    tex = _tex_table(label)
    ours = {name: [v for split in row.values() for v in split.values()] for name, row in table.items()}
    # rows the paper leaves all '-' (Table 3's class-specific and PnP rows) are not transcribed
    assert ours == {name: vals for name, vals in tex.items() if any(v is not None for v in vals)}
    assert len(tex) >= len(ours) >= 6


def test_fig4_and_the_nocs_error_are_the_papers_text():
    recall, baseline, precision = re.search(r"on recall by \$([\d.]+)\\%\$ and at maximum recall for "
                                            r"\\textit\{SG-Finetuned\} \(\$([\d.]+)\\%\$\), it sees a \$([\d.]+)\\%\$",
                                            TEX).groups()
    assert paper.FIG4["shoe"] == {"recall_gain_over_finetuned": float(recall), "finetuned_max_recall": float(baseline),
                                  "precision_gain_at_finetuned_max_recall": float(precision)}
    assert paper.NOCS_ERROR_CM == float(re.search(r"regression error of \$([\d.]+)cm\$", TEX).group(1))


def test_every_row_of_ours_sits_beside_the_paper_row_it_stands_in_for():
    for placement, table in ((rows.PAPER_ROWS, paper.TABLE1), (rows.LEARNED_PAPER_ROWS, paper.TABLE1),
                             (rows.TABLE2_PAPER_ROWS, paper.TABLE2), (rows.table4_paper_rows("smoke"), paper.TABLE4)):
        assert set(placement.values()) <= set(table)
    # Table 1 row 8 is SG-MegaDepth, the default model; Table 2's "(ours)" is the same model unfinetuned
    assert r"\textit{SG-MegaDepth} - Default SuperPoint + SuperGlue model" in TEX
    assert "SuperGlue model trained on Megadepth, without finetuning (i.e. SuperPoint + SuperGlue (ours))" in TEX
    assert rows.LEARNED_PAPER_ROWS[rows.PRETRAINED_2D] == "SuperPoint + SG-MegaDepth"
    assert rows.TABLE2_PAPER_ROWS[rows.PRETRAINED_2D] == "SuperPoint + SuperGlue (ours)"
    # the filtering rows filter the finetuned model's candidates, as ours do
    assert "We use the SuperPoint+SuperGlue (finetuned) model to propose candidates" in TEX
    filtering = {o: p for o, p in rows.TABLE2_PAPER_ROWS.items() if "filtering" in p}
    assert len(filtering) == len(NOCS_FILTER_DISTANCES)
    assert all(o.startswith("SG-Finetuned (shoe) w/ NOCS filtering") for o in filtering)
    # class-specific rows stand in for class-specific ones, generic for generic
    for ours, theirs in rows.LEARNED_PAPER_ROWS.items():
        if ours != rows.PRETRAINED_2D:
            assert ("generic" in ours) == ("generic" in theirs), ours
            assert ("LFM-3D" in ours) == ("LFM-3D" in theirs) and ("NOCS" in ours) == ("NOCS" in theirs), ours
