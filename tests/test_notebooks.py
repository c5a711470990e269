"""Every paper notebook runs at `smoke` scale with papermill, each .py/.ipynb pair is in sync, and
the committed twins hold the outputs of a `release` run (figures, no error)."""
import json

import jupytext
import nbformat
import pytest

from lfm3d.experiments import nbrun, sections
from lfm3d.report import load_results
from lfm3d.experiments.results import claims

# Raise as notebooks land: fewer found than this means discovery broke.
EXPECTED_AT_LEAST = 10
NOTEBOOKS = nbrun.discover()


def test_notebooks_discovered():
    assert len(NOTEBOOKS) >= EXPECTED_AT_LEAST, [p.name for p in NOTEBOOKS]


def test_pairs_in_sync():
    assert nbrun.unpaired() == []


@pytest.mark.notebooks
@pytest.mark.parametrize("py", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_at_smoke_scale(py, tmp_path):
    executed = nbrun.execute(py, "smoke", tmp_path / "figures", executed_dir=tmp_path, timeout=600)
    import nbformat

    nb = nbformat.read(executed, as_version=4)
    injected = [c for c in nb.cells if "injected-parameters" in c.metadata.get("tags", [])]
    assert injected and "smoke" in injected[0].source
    assert any((tmp_path / "figures").iterdir()), "the notebook wrote no figure or table"
    # the executed copy is stripped of what changes between runs and pairs with its .py
    raw = json.loads(executed.read_text())
    assert "papermill" not in raw["metadata"]
    assert not any("id" in c or "papermill" in c["metadata"] or "execution" in c["metadata"] for c in raw["cells"])
    assert str(nbrun.REPO_ROOT) not in executed.read_text(), "an absolute path of this machine in the outputs"
    assert nbrun._cells(jupytext.read(executed)) == nbrun._cells(jupytext.read(py))
    results = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "execute_result"]
    assert all("text/markdown" in o.data for o in results), "a cell ends in a value (a path, records) shown raw"
    saved = list((tmp_path / "figures").glob("*.png"))
    assert bool(saved) == bool(_images(nb)), "a saved figure is not shown inline (or one is shown but not saved)"


def test_missing_parameters_cell_is_refused(tmp_path):
    py = tmp_path / "99_bad.py"
    py.write_text("# %%\nscale = 'small'\n")
    with pytest.raises(ValueError, match="parameters"):
        nbrun.execute(py, "smoke", tmp_path, executed_dir=tmp_path)


def _images(nb) -> list[str]:
    return [o["data"]["image/png"] for c in nb.cells if c.cell_type == "code" for o in c.outputs
            if "image/png" in o.get("data", {})]


def _errors(nb) -> list[str]:
    return [f"{o.get('ename')}: {o.get('evalue')}" for c in nb.cells if c.cell_type == "code" for o in c.outputs
            if o.output_type == "error"]


@pytest.mark.parametrize("py", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_committed_twin_holds_a_release_run(py):
    """The committed .ipynb opens with the figures and tables of the last `make figures` (release):
    every figure the notebook draws, and for a table-only section its table."""
    nb = nbformat.read(py.with_suffix(".ipynb"), as_version=4)
    injected = [c for c in nb.cells if nbrun.INJECTED in c.metadata.get("tags", [])]
    assert injected and 'scale = "release"' in injected[0].source, \
        f"{py.with_suffix('.ipynb').name} holds no release run: run `make figures`"
    assert _errors(nb) == []
    draws = "save_figure(" in py.read_text()
    assert bool(_images(nb)) == draws, "a figure the notebook draws is not shown" if draws else "a stray figure"
    if not draws:   # a table-only section (Table 4): its table is shown
        assert any("text/markdown" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


def test_committed_twins_are_small():
    total = sum(p.with_suffix(".ipynb").stat().st_size for p in NOTEBOOKS)
    assert total <= 10 * 2 ** 20, f"executed notebooks take {total / 2 ** 20:.1f} MB (at most 10)"


def test_clean_executed_drops_what_changes_between_runs():
    nb = nbformat.v4.new_notebook(metadata={"papermill": {"duration": 1.5}, "language_info": {"name": "python", "version": "3.x"}})
    cell = nbformat.v4.new_code_cell("print(1)", metadata={"papermill": {"duration": 0.1},
                                                           "execution": {"iopub.status.busy": "2026-01-01"}})
    cell.outputs = [nbformat.v4.new_output("stream", name="stdout", text="1\n"),
                    nbformat.v4.new_output("stream", name="stderr", text="100%|####| 3/3 [00:01<00:00]\r")]
    nb.cells = [cell]
    nbrun.clean_executed(nb)
    assert nb.metadata == {} and cell.metadata == {} and "id" not in cell
    assert [o.name for o in cell.outputs] == ["stdout"]


def test_pair_keeps_outputs_of_an_unchanged_twin(tmp_path):
    py = tmp_path / "01_x.py"
    py.write_text("# %% tags=[\"parameters\"]\nscale = 'smoke'\n\n# %%\nprint(scale)\n")
    twin, written = nbrun.write_pair(py)
    assert written and nbrun.unpaired(tmp_path) == []
    nb = nbformat.read(twin, as_version=4)
    nb.cells[1].outputs = [nbformat.v4.new_output("stream", name="stdout", text="smoke\n")]
    nb.cells.insert(1, nbformat.v4.new_code_cell("scale = 'release'", metadata={"tags": [nbrun.INJECTED]}))
    for c in nb.cells:
        c.pop("id", None)
    nbformat.write(nb, twin)
    assert nbrun.unpaired(tmp_path) == [], "outputs and the injected parameters are not sources"
    assert nbrun.write_pair(py) == (twin, False) and "smoke" in twin.read_text()
    py.write_text(py.read_text().replace("print(scale)", "print(scale, 1)"))
    assert nbrun.unpaired(tmp_path) != []
    assert nbrun.write_pair(py) == (twin, True)
    assert nbrun.unpaired(tmp_path) == [] and not _images(nbformat.read(twin, as_version=4))
    assert all(not c.get("outputs") for c in nbformat.read(twin, as_version=4).cells)


def test_only_a_release_run_into_figures_publishes(tmp_path):
    assert nbrun.publishes("release", nbrun.REPO_ROOT / "figures")
    assert not nbrun.publishes("smoke", nbrun.REPO_ROOT / "figures")
    assert not nbrun.publishes("small", nbrun.REPO_ROOT / "figures")
    assert not nbrun.publishes("release", tmp_path)


def test_every_claim_closes_one_notebook():
    """Each claim of RESULTS.md appears in exactly one notebook's 'Against the paper' cell."""
    records = load_results(nbrun.REPO_ROOT / "figures" / "results.json")
    shown = [c for s in sections.SECTION_CLAIMS for c in sections.section_claims(records, s)]
    assert sorted(map(tuple, claims(records))) == sorted(c for c in shown if not c[0].startswith("Table 4"))
    text = sections.against_the_paper(nbrun.REPO_ROOT / "figures" / "results.json", "07")
    assert text.count("| Table 4:") == 3
