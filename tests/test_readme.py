"""The README front page: its results block is what `nbrun` writes from figures/results.json,
every number of it a record there or a number of the paper; no run history in it."""
import re

import pytest

from lfm3d.experiments import paper, results
from lfm3d.experiments.cache import REPO_ROOT
from lfm3d.report import load_results

README = REPO_ROOT / "README.md"
RECORDS = load_results(REPO_ROOT / "figures" / "results.json")
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def _block(text: str) -> str:
    return text.split(results.README_BEGIN, 1)[1].split(results.README_END, 1)[0].strip()


def _paper_numbers() -> set[float]:
    tables = (paper.TABLE1, paper.TABLE2, paper.TABLE3, paper.TABLE4)
    found = {v for t in tables for row in t.values() for split in row.values() for v in split.values() if v is not None}
    return found | set(paper.FIG4["shoe"].values()) | {paper.NOCS_ERROR_CM}


def test_readme_block_is_the_one_nbrun_writes_from_the_records():
    assert _block(README.read_text()) == results.readme_summary(RECORDS)


def test_every_number_of_the_block_is_a_record_or_the_papers():
    ours = {round(abs(r[k]), d) for r in RECORDS for k in ("value", "ci_low", "ci_high") if r[k] is not None
            for d in (1, 2)}
    rows = [line.split(" | ") for line in _block(README.read_text()).splitlines() if line.startswith("| ")][2:]
    assert 5 <= len(rows) <= 10
    for _, paper_cell, here, _ in rows:
        for n in NUMBER.findall(paper_cell):
            assert float(n.lstrip("+")) in _paper_numbers(), (paper_cell, n)
        for n in NUMBER.findall(re.sub(r"seed \d+:", "", here)):
            assert round(abs(float(n)), 2) in ours, (here, n)


def test_readme_is_a_front_page():
    text = README.read_text()
    assert len(text.encode()) <= 12 * 1024
    assert not re.search(r"\b(lent|this session|issue [0-9]+)\b", text, re.I)
    assert not re.search(r"\b[0-9a-f]{7,40}\b", text)          # no commit hashes
    for link in re.findall(r"\]\(([^)#]+)\)", text):            # every local link resolves
        if "://" not in link:
            assert (REPO_ROOT / link).exists(), link


def test_the_block_is_rewritten_in_place(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("intro\n")
    with pytest.raises(ValueError, match="needs one"):
        results.write_readme_summary(readme, REPO_ROOT / "figures")
    readme.write_text(f"intro\n{results.README_BEGIN}\nOLD BLOCK\n{results.README_END}\nrest\n")
    text = results.write_readme_summary(readme, REPO_ROOT / "figures").read_text()
    assert text.startswith(f"intro\n{results.README_BEGIN}\n") and text.endswith(f"{results.README_END}\nrest\n")
    assert "OLD BLOCK" not in text and "| Sec. 4.2: NOCS network error on unseen shoes (cm) | 1.4 | 1.68" in text
