"""Run the paper notebooks with papermill, pair their .py/.ipynb twins, rewrite RESULTS.md.

`python -m lfm3d.experiments.nbrun --scale release` (what `make figures` runs) executes every
`notebooks/NN_name.py` in order; executed copies (with outputs, stripped of what changes
between runs) go to `runs/<scale>/notebooks/`. At scale `release` into `figures/` (`make
figures`) each one that ran through also replaces its committed `.ipynb` twin, so that the
twins open with the last release run's figures and tables; other scales never write them.
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import jupytext
import nbformat
import papermill as pm

from lfm3d import cli, report
from lfm3d.io import CorruptFileError

from . import compare
from .cache import REPO_ROOT, run_dir
from .results import write_readme_summary, write_results_markdown
from .scales import get_scale

NOTEBOOK_DIR = REPO_ROOT / "notebooks"


def discover(notebook_dir: Path = NOTEBOOK_DIR) -> list[Path]:
    """The paper notebooks `NN_name.py`, in order."""
    return sorted(p for p in notebook_dir.glob("[0-9][0-9]_*.py"))


INJECTED = "injected-parameters"     # papermill's tag of the cell it adds after the parameters cell


def _cells(nb) -> list[tuple[str, str]]:
    """The sources of a notebook, as (cell type, source): outputs and papermill's injected
    parameters cell aside (an executed twin pairs with its .py as the clean one does)."""
    return [(c.cell_type, c.source.strip()) for c in nb.cells if INJECTED not in c.metadata.get("tags", [])]


def unpaired(notebook_dir: Path = NOTEBOOK_DIR) -> list[str]:
    """Problems with the .py/.ipynb pairs: a missing twin, sources that differ, or cell ids
    (outputs are allowed: the twins hold the last release run's)."""
    problems = []
    for py in discover(notebook_dir):
        ipynb = py.with_suffix(".ipynb")
        if not ipynb.exists():
            problems.append(f"{py.name}: no paired {ipynb.name}")
        elif _cells(jupytext.read(py)) != _cells(jupytext.read(ipynb)):
            problems.append(f"{py.name} and {ipynb.name} differ: run `python -m lfm3d.experiments.nbrun --pair`")
        elif any("id" in c for c in json.loads(ipynb.read_text())["cells"]):
            problems.append(f"{ipynb.name} has cell ids: run `python -m lfm3d.experiments.nbrun --pair`")
    for ipynb in sorted(notebook_dir.glob("[0-9][0-9]_*.ipynb")):
        if not ipynb.with_suffix(".py").exists():
            problems.append(f"{ipynb.name}: no paired .py")
    return problems


def write_pair(py: Path) -> tuple[Path, bool]:
    """Write the `.ipynb` twin of a jupytext `.py` where their sources differ: the clean twin
    (no outputs, no random cell ids: nbformat 4.4, so re-pairing leaves the file byte-identical).
    A twin whose sources equal the .py's is left as it is, outputs and all. Returns (twin, written)."""
    nb = jupytext.read(py)
    target = Path(py).with_suffix(".ipynb")
    if target.exists() and _cells(jupytext.read(target)) == _cells(nb) and \
            not any("id" in c for c in json.loads(target.read_text())["cells"]):
        return target, False
    nb.nbformat_minor = 4
    for cell in nb.cells:
        cell.pop("id", None)
    jupytext.write(nb, target, fmt="ipynb")
    return target, True


def clean_executed(nb) -> None:
    """Strip what differs between two runs with the same numbers, in place: papermill's metadata
    and timings, execution timestamps, cell ids, the kernel's version, stderr streams (warnings,
    progress bars). Kept: sources, stdout, figures, tables, errors, execution counts."""
    nb.nbformat_minor = 4
    nb.metadata.pop("papermill", None)
    nb.metadata.pop("language_info", None)
    for cell in nb.cells:
        cell.pop("id", None)
        cell.metadata.pop("papermill", None)
        cell.metadata.pop("execution", None)
        if cell.cell_type == "code":
            cell.outputs = [o for o in cell.outputs if not (o.output_type == "stream" and o.name == "stderr")]


def _relative(path: str | Path) -> str:
    """`path` relative to the repository root where it lies inside it (the notebooks take it
    so): no machine's absolute path in an executed notebook."""
    path = Path(path)
    return str(path.relative_to(REPO_ROOT)) if path.is_absolute() and path.is_relative_to(REPO_ROOT) else str(path)


def execute(py: Path, scale: str, output_dir: str | Path, seed: int = 0,
            executed_dir: Path | None = None, timeout: int = 3600) -> Path:
    """Execute one notebook with papermill into `executed_dir` (default `runs/<scale>/notebooks/`),
    then strip the copy (`clean_executed`); returns its path."""
    nb = jupytext.read(py)
    if not any("parameters" in c.metadata.get("tags", []) for c in nb.cells):
        raise ValueError(f"{py.name} has no cell tagged 'parameters': papermill would ignore the scale")
    executed_dir = executed_dir or run_dir(get_scale(scale).name, "notebooks")
    Path(executed_dir).mkdir(parents=True, exist_ok=True)
    target = Path(executed_dir) / py.with_suffix(".ipynb").name
    pm.execute_notebook(
        nb, str(target), parameters={"scale": scale, "seed": seed, "output_dir": _relative(output_dir)},
        kernel_name="python3", execution_timeout=timeout, cwd=str(REPO_ROOT), progress_bar=False,
    )
    executed = nbformat.read(target, as_version=4)
    clean_executed(executed)
    nbformat.write(executed, target)
    return target


def publishes(scale: str, output_dir: str | Path) -> bool:
    """Whether a run's executed notebooks replace the committed twins `notebooks/NN_name.ipynb`:
    only at scale `release` into the committed `figures/` (what `make figures` runs); every
    other run (smoke, small, another folder) leaves them alone."""
    return get_scale(scale).name == "release" and Path(output_dir).resolve() == (REPO_ROOT / "figures").resolve()


def main(argv: list[str] | None = None) -> int:
    ap = cli.Parser(prog="python -m lfm3d.experiments.nbrun", description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=cli.scale, default="release")
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument("--output-dir", default="figures")
    ap.add_argument("--only", default="", help="comma-separated notebook names or NN prefixes")
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per cell")
    ap.add_argument("--pair", action="store_true", help="only rewrite each .ipynb from its .py")
    ap.add_argument("--results", action="store_true",
                    help="only rewrite RESULTS.md from results.json (headed by the records' own scale and seed)")
    ap.add_argument("--compare", nargs="+", metavar="JSON",
                    help="only compare two results files: A.json B.json [SUMMARY.json] (lfm3d.experiments.compare)")
    ap.add_argument("--about", help="with --compare: what the two runs are, written to SUMMARY.json for RESULTS.md")
    args = ap.parse_args(argv)
    if args.about and not args.compare:
        ap.error("--about describes the runs of --compare")
    if args.compare:
        return compare.cli(args.compare, args.about)
    if args.timeout < 1:
        ap.error(f"--timeout must be >= 1 second, got {args.timeout}")
    if not Path(args.output_dir).is_absolute():     # as the notebooks take it (notebook_setup)
        args.output_dir = str(REPO_ROOT / args.output_dir)
    if args.results:
        return write_results_md(args)
    notebooks = discover()
    if args.pair:
        for py in notebooks:
            target, written = write_pair(py)
            print(target, "written (no outputs)" if written else "unchanged (outputs kept)")
        return 0
    if args.only:
        wanted = [w.strip() for w in args.only.split(",") if w.strip()]
        notebooks = [p for p in notebooks if any(p.stem == w or p.stem.startswith(w) for w in wanted)]
        if not notebooks:
            ap.error(f"--only {args.only!r}: no notebook matches")
    results = Path(args.output_dir) / "results.json"
    try:
        report.load_results(results)     # a damaged one is refused before any notebook runs
    except CorruptFileError as e:
        ap.error(str(e))
    previous = results.with_name("results.previous.json")
    if len(notebooks) == len(discover()) and results.exists():
        # every notebook writes its records anew: a row no notebook makes now does not linger;
        # the old records stay aside until the run has finished
        results.replace(previous)
        print(f"[nbrun] every notebook runs: {results} starts empty (the old one: {previous.name} until the end)")
    dropped = report.drop_other_runs(results, get_scale(args.scale).name, args.seed)
    if dropped:
        print(f"[nbrun] dropped {dropped} records of another scale or seed from {args.output_dir}/results.json")
    publish = publishes(args.scale, args.output_dir)
    total = time.perf_counter()
    for py in notebooks:
        t = time.perf_counter()
        print(f"[nbrun] {py.name} (scale={args.scale}) ...", flush=True)
        executed = execute(py, args.scale, args.output_dir, args.seed, timeout=args.timeout)
        if publish:    # only a notebook that ran through replaces its committed twin
            shutil.copyfile(executed, NOTEBOOK_DIR / executed.name)
        print(f"[nbrun] {py.name} done in {time.perf_counter() - t:.0f} s", flush=True)
    print(f"[nbrun] {len(notebooks)} notebooks in {time.perf_counter() - total:.0f} s")
    previous.unlink(missing_ok=True)
    return write_results_md(args) if results.exists() else 0


def write_results_md(args) -> int:
    """RESULTS.md in the output folder from its results.json (lfm3d.experiments.results), and
    README.md's results block when that folder is the repository's figures/."""
    if not (Path(args.output_dir) / "results.json").exists():
        return cli.fail("nbrun --results", f"no results.json in {args.output_dir}: run the notebooks first")
    try:
        print("[nbrun] wrote", write_results_markdown(args.output_dir))
        if Path(args.output_dir).resolve() == (REPO_ROOT / "figures").resolve():
            print("[nbrun] wrote", write_readme_summary(REPO_ROOT / "README.md", args.output_dir))
    except (ValueError, CorruptFileError) as e:
        return cli.fail("nbrun --results", str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
