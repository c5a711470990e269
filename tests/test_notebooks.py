"""Every paper notebook runs at `smoke` scale with papermill, and each .py/.ipynb pair is in sync."""
import pytest

from lfm3d.experiments import nbrun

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


def test_missing_parameters_cell_is_refused(tmp_path):
    py = tmp_path / "99_bad.py"
    py.write_text("# %%\nscale = 'small'\n")
    with pytest.raises(ValueError, match="parameters"):
        nbrun.execute(py, "smoke", tmp_path, executed_dir=tmp_path)
