"""Reported numbers: `figures/results.json` (one record per number) and Markdown tables that
put ours beside the paper's.

A record is `{"table", "row", "split", "metric", "value", "ci_low", "ci_high", "scale",
"seed"}`; re-reporting the same (table, row, split, metric, scale, seed) replaces it.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from .io import write_json

KEY = ("table", "row", "split", "metric", "scale", "seed")


@dataclass(frozen=True)
class Record:
    table: str
    row: str
    split: str
    metric: str
    value: float
    ci_low: float | None
    ci_high: float | None
    scale: str
    seed: int


def load_results(path: str | Path) -> list[dict]:
    path = Path(path)
    return json.loads(path.read_text()) if path.exists() else []


def update_results(path: str | Path, records: list[Record]) -> list[dict]:
    """Merge `records` into the JSON list at `path` (atomically); returns the new list."""
    new = [asdict(r) for r in records]
    for r in new:
        for k in ("value", "ci_low", "ci_high"):
            if r[k] is not None and not math.isfinite(r[k]):
                raise ValueError(f"non-finite {k} in {r}")
    fresh = {tuple(r[k] for k in KEY) for r in new}
    kept = [r for r in load_results(path) if tuple(r[k] for k in KEY) not in fresh]
    merged = sorted(kept + new, key=lambda r: tuple(str(r[k]) for k in KEY))
    write_json(path, merged)
    return merged


def _fmt(value: float | None, lo: float | None = None, hi: float | None = None) -> str:
    if value is None:
        return "–"
    text = f"{value:.1f}"
    return text + (f" [{lo:.1f}, {hi:.1f}]" if lo is not None and hi is not None else "")


def markdown_table(records: list[Record], metrics: tuple[str, ...], splits: tuple[str, ...],
                   paper: dict | None = None, paper_rows: dict[str, str] | None = None) -> str:
    """Rows x (split, metric) with 95% intervals; with `paper` (row -> split -> metric -> value)
    and `paper_rows` (our row -> the paper's row name) a 'paper' line follows each row."""
    by_key = {(r.row, r.split, r.metric): r for r in records}
    rows = list(dict.fromkeys(r.row for r in records))
    head = ["method"] + [f"{s} {m}" for s in splits for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in rows:
        cells = []
        for s in splits:
            for m in metrics:
                r = by_key.get((row, s, m))
                cells.append(_fmt(r.value, r.ci_low, r.ci_high) if r else "–")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
        ref = (paper_rows or {}).get(row)
        if paper and ref in paper:
            vals = [paper[ref].get(s, {}).get(m) for s in splits for m in metrics]
            lines.append(f"| *paper: {ref}* | " + " | ".join(f"*{_fmt(v)}*" for v in vals) + " |")
    return "\n".join(lines) + "\n"
