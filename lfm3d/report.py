"""Reported numbers: `figures/results.json` (one record per number), the Markdown / CSV files
of a table (`write_results`), the conversions of table rows into records, and Markdown
tables of records with the paper's numbers beside ours.

A record is `{"table", "row", "split", "metric", "value", "ci_low", "ci_high", "scale",
"seed"}`; re-reporting the same (table, row, split, metric, scale, seed) replaces it.
"""
from __future__ import annotations

import csv
import fcntl
import io
import math
from contextlib import contextmanager
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from .io import CorruptFileError, atomic_write_bytes, read_json, write_json
from .statistics import ACC_COLUMNS, AUC_COLUMNS, FIG4_STATS, clusters_of, paired_differences, summarize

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


FIELDS = tuple(f.name for f in fields(Record))


def check_record(r, where: str) -> dict:
    """`r` if it is a record (a dict of every Record field, finite numbers), else ValueError
    (`where` names it)."""
    if not isinstance(r, dict):
        raise ValueError(f"{where}: a record is an object with {list(FIELDS)}, got a {type(r).__name__}")
    missing = [k for k in FIELDS if k not in r]
    if missing:
        raise ValueError(f"{where}: the record {dict(list(r.items())[:4])} lacks the fields {missing}")
    for k in ("value", "ci_low", "ci_high"):
        v = r[k]
        if not (v is None and k != "value" or isinstance(v, (int, float)) and math.isfinite(v)):
            raise ValueError(f"{where}: the record {r['table']} / {r['row']} / {r['metric']} has a non-finite or "
                             f"non-numeric {k}: {v!r}")
    return r


def load_results(path: str | Path) -> list[dict]:
    """The records of the results JSON at `path` ([] when absent), each checked (`check_record`);
    a file that is not such a list is a CorruptFileError naming it."""
    path = Path(path)
    if not path.exists():
        return []
    records = read_json(path)
    if not isinstance(records, list):
        raise CorruptFileError(f"corrupt {path}: a JSON {type(records).__name__}, not a list of records")
    try:
        return [check_record(r, f"record {k}") for k, r in enumerate(records)]
    except ValueError as e:
        raise CorruptFileError(f"corrupt {path}: {e}") from None


@contextmanager
def locked(path: Path):
    """Hold an exclusive lock (`fcntl.flock` on `<path>.lock` beside it) for a read-merge-write
    of `path`, so that concurrent writers (two notebook runs into one folder) lose nothing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def update_results(path: str | Path, records: list[Record]) -> list[dict]:
    """Merge `records` into the JSON list at `path` (under `locked`, written atomically);
    returns the new list."""
    new = [check_record(asdict(r), "update_results") for r in records]
    fresh = {tuple(r[k] for k in KEY) for r in new}
    with locked(Path(path)):
        kept = [r for r in load_results(path) if tuple(r[k] for k in KEY) not in fresh]
        merged = sorted(kept + new, key=lambda r: tuple(str(r[k]) for k in KEY))
        write_json(path, merged)
    return merged


def drop_other_runs(path: str | Path, scale: str, seed: int) -> int:
    """Remove from the results JSON at `path` the records of another (scale, seed) than the run
    about to write there (one results.json, one RESULTS.md, describe one run); returns how many."""
    with locked(Path(path)):
        records = load_results(path)
        kept = [r for r in records if (r["scale"], r["seed"]) == (scale, seed)]
        if len(kept) < len(records):
            write_json(path, kept)
    return len(records) - len(kept)


def format_value(value: float | None, lo: float | None = None, hi: float | None = None, digits: int = 1) -> str:
    if value is None:
        return "–"
    text = f"{value:.{digits}f}"
    return text + (f" [{lo:.{digits}f}, {hi:.{digits}f}]" if lo is not None and hi is not None else "")


def metric_order(metric: str) -> tuple:
    """Sort key: acc@N by N, then auc@N by N, then every other metric."""
    kind, _, n = metric.partition("@")
    if kind in ("acc", "auc") and n.replace(".", "", 1).isdigit():
        return (0 if kind == "acc" else 1), float(n)
    return 2, 0.0


def records_table(records: list[Record], metrics: tuple[str, ...], splits: tuple[str, ...],
                   paper: dict | None = None, paper_rows: dict[str, str] | None = None, digits: int = 1) -> str:
    """Rows x (split, metric) with 95% intervals (`digits` decimals); with `paper` (row -> split ->
    metric -> value) and `paper_rows` (our row -> the paper's row name) a 'paper' line follows each row."""
    by_key = {(r.row, r.split, r.metric): r for r in records}
    rows = list(dict.fromkeys(r.row for r in records))
    head = ["method"] + [f"{s} {m}" for s in splits for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for row in rows:
        cells = []
        for s in splits:
            for m in metrics:
                r = by_key.get((row, s, m))
                cells.append(format_value(r.value, r.ci_low, r.ci_high, digits) if r else "–")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
        ref = (paper_rows or {}).get(row)
        if paper and ref in paper:
            vals = [paper[ref].get(s, {}).get(m) for s in splits for m in metrics]
            lines.append(f"| *paper: {ref}* | " + " | ".join(f"*{format_value(v)}*" for v in vals) + " |")
    return "\n".join(lines) + "\n"


def format_cell(row: dict, col: str) -> str:
    """`row[col]` as 'v [lo, hi]' (intervals `<col>_lo/_hi` where present), '–' when missing."""
    v = row.get(col, float("nan"))
    if v is None or not np.isfinite(v):
        return "–"
    lo, hi = row.get(f"{col}_lo"), row.get(f"{col}_hi")
    if lo is not None and hi is not None and np.isfinite(lo) and np.isfinite(hi):
        return f"{v:.1f} [{lo:.1f}, {hi:.1f}]"
    return f"{v:.1f}"


def summary_table(rows: list[dict]) -> str:
    """`statistics.summarize` rows as a Markdown table (Acc, AUC, precision, recall with intervals)."""
    cols = ACC_COLUMNS + AUC_COLUMNS + ("precision", "recall")
    head = ["method", "pairs", *cols, "median rot. err", "matches"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        cells = [r["method"], str(r["pairs"]), *(format_cell(r, c) for c in cols),
                 format_cell({"x": r["median_rot_err"]}, "x"), format_cell({"x": r["matches"]}, "x")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _csv_text(rows: list[dict]) -> str:
    if not rows:
        return ""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(dict.fromkeys(k for r in rows for k in r)), lineterminator="\n")
    writer.writeheader()
    for r in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


def write_results(splits: dict[str, list[dict]], out_dir: str | Path, stem: str, title: str,
                  reference: str | None = None, n_boot: int = 1000, seed: int = 0,
                  notes: str = "") -> dict[str, list[dict]]:
    """Write `<stem>.md` (one table per split, then paired differences to `reference`),
    `<stem>.csv` (summary rows with a `split` column) and `<stem>_pairs.csv` (every record)
    into out_dir. Returns the summary rows per split."""
    out_dir = Path(out_dir)
    md = [f"# {title}\n", notes + "\n" if notes else ""]
    summary_rows, pair_rows, summaries = [], [], {}
    for split, records in splits.items():
        rows = summarize(records, n_boot, seed)
        summaries[split] = rows
        angles = [r["angle"] for r in records]
        md.append(f"## {split}\n")
        if angles:
            instances = len(set(clusters_of(records)))
            md.append(f"{len(set(r['pair'] for r in records))} pairs of {instances} clusters (object instances; a "
                      f"real pair is its own), optical-axis angle {min(angles):.0f}–{max(angles):.0f}°. Rotation "
                      "errors; 95% bootstrap intervals over those clusters.\n")
        md.append(summary_table(rows))
        diffs = paired_differences(records, reference, "Acc@10", n_boot, seed) if reference else []
        if diffs:
            md.append(f"\nAcc@10 minus that of {reference} on the same pairs (paired bootstrap over instances):\n")
            md.append("| method | difference | 95% interval |\n| --- | --- | --- |")
            md.extend(f"| {d['method']} | {d['difference']:+.1f} | [{d['lo']:+.1f}, {d['hi']:+.1f}] |" for d in diffs)
            md.append("")
        md.append("")
        summary_rows += [{"split": split, **r} for r in rows]
        pair_rows += [{"split": split, **{k: v for k, v in r.items() if not isinstance(v, np.ndarray)}}
                      for r in records]
    atomic_write_bytes(out_dir / f"{stem}.md", "\n".join(md).encode())
    atomic_write_bytes(out_dir / f"{stem}.csv", _csv_text(summary_rows).encode())
    atomic_write_bytes(out_dir / f"{stem}_pairs.csv", _csv_text(pair_rows).encode())
    return summaries


def summary_records(summaries: dict[str, list[dict]], table: str, scale: str, seed: int = 0) -> list:
    """`Record`s (Acc@5/10/15 and AUC@5/10/20 with intervals, lower-case metric names
    as in lfm3d.experiments.paper: "acc@10", "auc@10"; the median matches a pair, no interval, where
    defined) of `summaries` (split -> rows from `summarize`), for figures/results.json."""
    out = []
    for split, rows in summaries.items():
        for r in rows:
            for col in ACC_COLUMNS + AUC_COLUMNS:
                out.append(Record(table, r["method"], split, col.lower(), float(r[col]), float(r[f"{col}_lo"]),
                                  float(r[f"{col}_hi"]), scale, seed))
            if np.isfinite(r.get("median_matches", np.nan)):
                out.append(Record(table, r["method"], split, "median_matches", float(r["median_matches"]), None, None,
                                  scale, seed))
    return out


def finite_or_none(v) -> float | None:
    return float(v) if v is not None and np.isfinite(v) else None


def pr_records(rows: list[dict], table: str, split: str, scale: str, seed: int = 0) -> list:
    """`report.Record`s of `pr_summary` rows (non-finite values are left out)."""
    out = []
    for r in rows:
        for stat in FIG4_STATS:
            if finite_or_none(r[stat]) is not None:
                lo, hi = finite_or_none(r[f"{stat}_lo"]), finite_or_none(r[f"{stat}_hi"])
                out.append(Record(table, r["method"], split, stat, float(r[stat]), lo if hi is not None else None,
                                  hi if lo is not None else None, scale, seed))
    return out


def difference_records(diffs: dict[str, list[dict]], table: str, scale: str, seed: int = 0) -> list:
    """Records (metric `<col> difference vs <reference>`) of `statistics.paired_differences` rows per split."""
    return [Record(table, d["method"], split, f"{d['metric'].lower()} - {d['reference']}", float(d["difference"]),
                   float(d["lo"]), float(d["hi"]), scale, seed)
            for split, ds in diffs.items() for d in ds if np.isfinite(d["difference"])]
