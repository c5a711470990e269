"""The transcribed paper numbers agree with the LaTeX source, read independently."""
import re

import pytest

from lfm3d.experiments import paper
from lfm3d.experiments.cache import REPO_ROOT

TEX = REPO_ROOT.parent / "shared" / "paper" / "lfm3d-paper.tex"


def _tex_rows(label: str) -> list[list[float | None]]:
    """Numeric cells of each body row of the table with \\label{label}."""
    text = TEX.read_text()
    end = text.index(f"\\label{{{label}}}")
    start = text.rindex("\\begin{tabular}", 0, end)
    body = text[start:end].split("\\midrule", 1)[1].replace("\\midrule", "")
    rows = []
    for line in body.split("\\\\"):
        cells = [c.strip() for c in line.split("&")]
        nums = [re.sub(r"\\textbf\{([^}]*)\}", r"\1", c) for c in cells]
        nums = [c for c in nums if re.fullmatch(r"-|\d+(\.\d+)?", c)]
        if len(nums) >= 3:
            rows.append([None if c == "-" else float(c) for c in nums])
    return rows


@pytest.mark.skipif(not TEX.exists(), reason="paper source not beside the repository")
@pytest.mark.parametrize("label,table", [("tab:rel_pose_results", paper.TABLE1),
                                         ("tab:rel_pose_baselines_appendix", paper.TABLE2),
                                         ("tab:rel_pose_unseen_results", paper.TABLE3),
                                         ("tab:num_keypoints_ablation", paper.TABLE4)])
def test_tables_match_latex(label, table):
    ours = [[v for split in row.values() for v in split.values()] for row in table.values()]
    tex = _tex_rows(label)
    if label == "tab:rel_pose_results":  # its first column is the row number
        tex = [r[1:] for r in tex]
    if label == "tab:rel_pose_unseen_results":  # rows absent from our transcription are all '-'
        tex = [r for r in tex if any(v is not None for v in r)]
    assert ours == tex
