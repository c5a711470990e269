"""Run the paper notebooks with papermill, pair their .py/.ipynb twins, rewrite RESULTS.md.

`python -m lfm3d.experiments.nbrun --scale small` (what `make figures` runs) executes every
`notebooks/NN_name.py` in order; executed copies (with outputs) go to
`runs/<scale>/notebooks/`, the committed `.py`/`.ipynb` pair is never written.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import jupytext
import papermill as pm

from lfm3d import cli, report
from lfm3d.io import CorruptFileError

from .cache import REPO_ROOT, run_dir
from .results import write_results_markdown
from .scales import get_scale

NOTEBOOK_DIR = REPO_ROOT / "notebooks"


def discover(notebook_dir: Path = NOTEBOOK_DIR) -> list[Path]:
    """The paper notebooks `NN_name.py`, in order."""
    return sorted(p for p in notebook_dir.glob("[0-9][0-9]_*.py"))


def _cells(nb) -> list[tuple[str, str]]:
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


def unpaired(notebook_dir: Path = NOTEBOOK_DIR) -> list[str]:
    """Problems with the .py/.ipynb pairs: a missing twin, or cells that differ."""
    problems = []
    for py in discover(notebook_dir):
        ipynb = py.with_suffix(".ipynb")
        if not ipynb.exists():
            problems.append(f"{py.name}: no paired {ipynb.name}")
        elif _cells(jupytext.read(py)) != _cells(jupytext.read(ipynb)):
            problems.append(f"{py.name} and {ipynb.name} differ: run `python -m lfm3d.experiments.nbrun --pair`")
        elif any("id" in c or c.get("outputs") for c in json.loads(ipynb.read_text())["cells"]):
            problems.append(f"{ipynb.name} has cell ids or outputs: run `python -m lfm3d.experiments.nbrun --pair`")
    for ipynb in sorted(notebook_dir.glob("[0-9][0-9]_*.ipynb")):
        if not ipynb.with_suffix(".py").exists():
            problems.append(f"{ipynb.name}: no paired .py")
    return problems


def write_pair(py: Path) -> Path:
    """Write the clean `.ipynb` twin of a jupytext `.py` (no outputs, no random cell ids:
    nbformat 4.4, so re-pairing an unchanged notebook leaves the file byte-identical)."""
    nb = jupytext.read(py)
    nb.nbformat_minor = 4
    for cell in nb.cells:
        cell.pop("id", None)
    target = Path(py).with_suffix(".ipynb")
    jupytext.write(nb, target, fmt="ipynb")
    return target


def execute(py: Path, scale: str, output_dir: str | Path, seed: int = 0,
            executed_dir: Path | None = None, timeout: int = 3600) -> Path:
    """Execute one notebook with papermill; returns the executed copy's path."""
    nb = jupytext.read(py)
    if not any("parameters" in c.metadata.get("tags", []) for c in nb.cells):
        raise ValueError(f"{py.name} has no cell tagged 'parameters': papermill would ignore the scale")
    executed_dir = executed_dir or run_dir(get_scale(scale).name, "notebooks")
    Path(executed_dir).mkdir(parents=True, exist_ok=True)
    target = Path(executed_dir) / py.with_suffix(".ipynb").name
    pm.execute_notebook(
        nb, str(target), parameters={"scale": scale, "seed": seed, "output_dir": str(output_dir)},
        kernel_name="python3", execution_timeout=timeout, cwd=str(REPO_ROOT), progress_bar=False,
    )
    return target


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
    args = ap.parse_args(argv)
    if args.timeout < 1:
        ap.error(f"--timeout must be >= 1 second, got {args.timeout}")
    if not Path(args.output_dir).is_absolute():     # as the notebooks take it (notebook_setup)
        args.output_dir = str(REPO_ROOT / args.output_dir)
    if args.results:
        return write_results_md(args)
    notebooks = discover()
    if args.pair:
        for py in notebooks:
            print(write_pair(py))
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
    total = time.perf_counter()
    for py in notebooks:
        t = time.perf_counter()
        print(f"[nbrun] {py.name} (scale={args.scale}) ...", flush=True)
        execute(py, args.scale, args.output_dir, args.seed, timeout=args.timeout)
        print(f"[nbrun] {py.name} done in {time.perf_counter() - t:.0f} s", flush=True)
    print(f"[nbrun] {len(notebooks)} notebooks in {time.perf_counter() - total:.0f} s")
    previous.unlink(missing_ok=True)
    return write_results_md(args) if results.exists() else 0


def write_results_md(args) -> int:
    """RESULTS.md in the output folder from its results.json (lfm3d.experiments.results)."""
    if not (Path(args.output_dir) / "results.json").exists():
        return cli.fail("nbrun --results", f"no results.json in {args.output_dir}: run the notebooks first")
    try:
        print("[nbrun] wrote", write_results_markdown(args.output_dir))
    except (ValueError, CorruptFileError) as e:
        return cli.fail("nbrun --results", str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
