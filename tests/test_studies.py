"""benchmarks/ holds the speed benchmarks only; each study of studies/ writes its own page; the
documentation's local links resolve."""
import re
import subprocess
import sys

from lfm3d.experiments.cache import REPO_ROOT

STUDIES = sorted(p for p in (REPO_ROOT / "studies").glob("*.py") if p.name != "page.py")


def test_benchmarks_are_speed_benchmarks_and_studies_write_their_page():
    assert all(p.name.startswith("bench_") for p in (REPO_ROOT / "benchmarks").glob("*.py"))
    assert len(STUDIES) >= 9
    for study in STUDIES:
        source = study.read_text()
        compile(source, str(study), "exec")
        assert "from page import tee" in source and "tee(__file__" in source, study.name
        assert "benchmarks/" not in source, study.name


def test_a_study_page_holds_its_command_and_output(tmp_path):
    code = ("import sys; sys.path.insert(0, 'studies'); from pathlib import Path; from page import tee; "
            f"sys.argv = ['x', '--pairs', '3']; tee('studies/sweep_x.py', Path({str(tmp_path)!r})); print('row 1')")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    assert out.stdout == "row 1\n"
    page = (tmp_path / "sweep_x.md").read_text()
    assert page == "# sweep_x\n\nWritten by `python studies/sweep_x.py --pairs 3` (docs/studies.md reads it).\n\n" \
                   "```\nrow 1\n```\n"
    # another page of the same study (another band, another split) is its own file
    code = code.replace(f"Path({str(tmp_path)!r})", f"Path({str(tmp_path)!r}), suffix='-0-30'")
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    assert (tmp_path / "sweep_x-0-30.md").read_text().startswith("# sweep_x-0-30\n\nWritten by `python studies/sweep_x.py")
    assert (tmp_path / "sweep_x.md").read_text() == page
    # an argument with spaces is quoted, so the command runs as written
    code = code.replace("'--pairs', '3'", "'--recipes', 'lr 1e-4'")
    subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True)
    assert "`python studies/sweep_x.py --recipes 'lr 1e-4'`" in (tmp_path / "sweep_x-0-30.md").read_text()


def test_documentation_links_resolve():
    pages = [REPO_ROOT / "README.md", REPO_ROOT / "CHANGELOG.md", REPO_ROOT / "models" / "README.md",
             REPO_ROOT / "data" / "README.md", *(REPO_ROOT / "docs").glob("*.md"),
             *(REPO_ROOT / "studies" / "results").glob("*.md")]
    for page in pages:
        for link in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" not in link:
                assert (page.parent / link).exists(), f"{page.name}: {link}"
    for page in pages[1:]:          # what a user reads speaks of the project, not its runs
        assert not re.search(r"\b(lent|this session|issue [0-9]+)\b", page.read_text(), re.I), page.name
