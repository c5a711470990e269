"""Two results.json of the same code, record by record: how many are identical, within a
tolerance, moved (and by how much), which appeared or vanished, and which of RESULTS.md's
verdicts (the claims and the targets of `lfm3d.experiments.results`) changed.

    python -m lfm3d.experiments.nbrun --compare A.json B.json [SUMMARY.json]

prints the comparison and, given SUMMARY.json (e.g. figures/rerun.json), writes it as JSON;
RESULTS.md quotes figures/rerun.json as the last measured rerun's agreement (`rerun_note`).
Exit code 0 when the two agree (every common record within the tolerance, none appeared or
vanished, no verdict changed), 1 when they do not, 2 for an unreadable input.
"""
from __future__ import annotations

import json
import math
import sys
from collections import Counter
from pathlib import Path

from lfm3d.io import write_json
from lfm3d.report import KEY

from .results import claims, targets

TOLERANCE = 1e-9
FIELDS = ("value", "ci_low", "ci_high")


def is_timing(record: dict) -> bool:
    """Records of how long something took (a metric in seconds) differ between runs by nature."""
    return record["metric"].endswith("_s") or "seconds" in record["metric"]


def _by_key(records: list[dict]) -> dict[tuple, dict]:
    return {tuple(r[k] for k in KEY): r for r in records if not is_timing(r)}


def _move(a: dict, b: dict) -> float:
    """The largest absolute change of value / ci_low / ci_high (inf where only one of the two
    is None or NaN)."""
    out = 0.0
    for f in FIELDS:
        x, y = a.get(f), b.get(f)
        missing = [v is None or math.isnan(v) for v in (x, y)]
        if all(missing) or x == y:
            continue
        out = max(out, math.inf if any(missing) else abs(x - y))
    return out


def _sorted(keys) -> list[tuple]:
    return sorted(keys, key=lambda k: tuple(map(str, k)))


def _verdicts(records: list[dict]) -> dict[str, str]:
    """claim or target -> its verdict (RESULTS.md's last column)."""
    out = {f"claim: {c}": v for c, _, v in claims(records)}
    out.update({f"target: {w}": m for w, _, _, _, m in targets(records)})
    return out


def compare_results(a: list[dict], b: list[dict], tolerance: float = TOLERANCE, top: int = 10) -> dict:
    """The comparison of records `a` and `b` (results.json lists; timing records left out):
    {common, identical, within_tolerance, moved, tolerance, largest_moves: the `top` moves, largest
    first, each {table, row, split, metric, a, b ([value, ci_low, ci_high]), move}, appeared /
    vanished: keys (table | row | split | metric) only in b / only in a, verdicts: {compared,
    changed: [{what, a, b}]}}."""
    ka, kb = _by_key(a), _by_key(b)
    common = _sorted(set(ka) & set(kb))
    moves = [(k, _move(ka[k], kb[k])) for k in common]
    identical = sum(m == 0 for _, m in moves)
    moved = sorted(((k, m) for k, m in moves if m > tolerance), key=lambda km: -km[1])
    va, vb = _verdicts(a), _verdicts(b)
    label = lambda k: " | ".join(map(str, k[:4]))    # noqa: E731  (scale and seed are the run's)
    return {
        "common": len(common), "identical": identical, "within_tolerance": len(common) - identical - len(moved),
        "moved": len(moved), "tolerance": tolerance,
        # where the moved records are: "table | split" -> how many
        "moved_where": dict(Counter(f"{k[0]} | {k[2]}" for k, _ in moved).most_common()),
        "largest_moves": [dict(zip(KEY[:4], k[:4]), a=[ka[k].get(f) for f in FIELDS], b=[kb[k].get(f) for f in FIELDS],
                               move=m) for k, m in moved[:top]],
        "appeared": [label(k) for k in _sorted(set(kb) - set(ka))],
        "vanished": [label(k) for k in _sorted(set(ka) - set(kb))],
        "verdicts": {"compared": len(set(va) | set(vb)),
                     "changed": [{"what": w, "a": va.get(w, "absent"), "b": vb.get(w, "absent")}
                                 for w in dict.fromkeys([*va, *vb]) if va.get(w) != vb.get(w)]},
    }


def agrees(summary: dict) -> bool:
    return not (summary["moved"] or summary["appeared"] or summary["vanished"] or summary["verdicts"]["changed"])


def _triple(v: list) -> str:
    return f"{v[0]!r} [{v[1]!r}, {v[2]!r}]"


def summary_text(summary: dict, name_a: str = "A", name_b: str = "B") -> str:
    """The comparison as the lines `--compare` prints."""
    s = summary
    lines = [f"{name_a} vs {name_b}: {s['common']} records in common: {s['identical']} identical, "
             f"{s['within_tolerance']} within {s['tolerance']:g}, {s['moved']} moved"]
    if s.get("moved_where"):
        lines.append("  moved records by table | split: " + "; ".join(f"{w}: {n}" for w, n in s["moved_where"].items()))
    for m in s["largest_moves"]:
        lines.append(f"  moved by {m['move']:.3g}: {m['table']} | {m['row']} | {m['split']} | {m['metric']}: "
                     f"{_triple(m['a'])} -> {_triple(m['b'])}")
    for what in ("appeared", "vanished"):
        lines.append(f"{len(s[what])} {what}" + (":" if s[what] else ""))
        lines += [f"  {k}" for k in s[what]]
    v = s["verdicts"]
    lines.append(f"verdicts: {v['compared']} compared, {len(v['changed'])} changed" + (":" if v["changed"] else ""))
    lines += [f"  {c['what']}: {c['a']} -> {c['b']}" for c in v["changed"]]
    return "\n".join(lines)


def rerun_note(path: str | Path) -> str:
    """RESULTS.md's sentence on the last measured rerun from a written summary (`cli`), "" when
    there is none."""
    path = Path(path)
    if not path.exists():
        return ""
    try:
        s = json.loads(path.read_text())
        v = s["verdicts"]
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a rerun summary of `nbrun --compare` ({e.__class__.__name__}: {e})") from e
    about = s.get("about") or "the last measured rerun of the same code against another"
    return (f"\n**Rerun agreement** ({about}, `{path.name}`): of {s['common']} records in common, "
            f"{s['identical']} identical, "
            f"{s['within_tolerance']} within {s['tolerance']:g}, {s['moved']} moved"
            + (f" (at most by {s['largest_moves'][0]['move']:.3g}; by table | split: "
               + "; ".join(f"{w} {n}" for w, n in s.get("moved_where", {}).items()) + ")" if s["largest_moves"] else "")
            + f"; {len(s['appeared'])} appeared, {len(s['vanished'])} vanished; "
            f"{v['compared'] - len(v['changed'])} of {v['compared']} verdicts the same.\n")


def _load(path: str) -> list[dict]:
    try:
        records = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable results JSON ({e.__class__.__name__}: {e})") from e
    if not isinstance(records, list) or not all(isinstance(r, dict) and set(KEY) | set(FIELDS) <= set(r)
                                                for r in records):
        raise ValueError(f"{path}: not a results.json (a list of records with {', '.join(KEY + FIELDS)})")
    return records


def cli(paths: list[str], about: str | None = None) -> int:
    """`--compare A.json B.json [SUMMARY.json]`: print the comparison, write the summary (with
    `about`, what the two runs are, when given: RESULTS.md quotes it)."""
    if len(paths) not in (2, 3):
        print(f"--compare: give A.json B.json and optionally SUMMARY.json, got {len(paths)} paths", file=sys.stderr)
        return 2
    try:
        a, b = _load(paths[0]), _load(paths[1])
    except ValueError as e:
        print(f"--compare: {e}", file=sys.stderr)
        return 2
    summary = compare_results(a, b)
    print(summary_text(summary, paths[0], paths[1]))
    if len(paths) == 3:
        write_json(paths[2], {**summary, **({"about": about} if about else {})})
        print(f"wrote {paths[2]}")
    return 0 if agrees(summary) else 1
