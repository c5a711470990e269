"""The closing "Against the paper" cell of each notebook: the paper's claims of its section,
checked against the records of `figures/results.json` (`results.claims`, `results.targets`),
as markdown. Nothing here is typed by hand: every number is a record's (or the paper's, from
`paper.py`).
"""
from __future__ import annotations

from pathlib import Path

from lfm3d.report import load_results

from . import paper
from .results import _cell, _find, _separated, claims, targets

# The claims of each notebook's section, by how their text (`results.claims`) begins.
SECTION_CLAIMS = {
    "02": ("Sec. 4.2:",),
    "05": ("Fig. 4:", "beyond the paper: LFM-3D with the rendered NOCS raises"),
    "06": ("Table 1:", "beyond the paper: LFM-3D with the rendered (exact) NOCS beats"),
    "09": ("beyond the paper: LFM-3D's gain needs",),
}
# The paper-regime targets (`results.targets`) each section reads: by the metric they name.
SECTION_TARGETS = {
    "05": ("max recall", "max-recall", "precision at"),
    "06": ("Acc@15", "ground-truth"),
}


def _section_of(text: str, table: dict[str, tuple[str, ...]], starts: bool) -> str | None:
    return next((s for s, keys in table.items()
                 if any(text.startswith(k) if starts else k in text for k in keys)), None)


def section_claims(records: list[dict], section: str) -> list[tuple[str, ...]]:
    """(claim, ours, verdict) of `section` ("02", "05", ...): `results.claims` of that section,
    and for "07" Table 4's claim at each keypoint count (`table4_claims`)."""
    found = [c for c in claims(records) if _section_of(c[0], SECTION_CLAIMS, True) == section]
    return found + (table4_claims(records) if section == "07" else [])


def section_targets(records: list[dict], section: str) -> list[tuple[str, ...]]:
    """(what, the paper's, ours, target, met) of `section` (`results.targets`)."""
    return [t for t in targets(records) if _section_of(t[0], SECTION_TARGETS, False) == section]


def table4_claims(records: list[dict]) -> list[tuple[str, str, str]]:
    """Table 4's claim at each of our keypoint counts: LFM-3D above the finetuned 2D matcher in
    Acc@15 (unpaired intervals: the table has no paired differences), beside the paper's at
    the count in the same place of the 1:2:4 ratio."""
    counts = sorted({int(r["row"].rsplit("(", 1)[1].rstrip(")")) for r in records if r["table"] == "table4"})
    out = []
    for ours, theirs in zip(counts, (1024, 2048, 4096)):
        a, b = (_find(records, "table4", f"{name} ({ours})", "shoe", "acc@15") for name in ("LFM-3D", "SG-Finetuned"))
        p_lfm, p_sg = (paper.TABLE4[f"SP ({theirs}) + {n}"]["shoe"]["acc@15"] for n in ("LFM-3D", "SG"))
        out.append((f"Table 4: LFM-3D above the finetuned 2D matcher with {ours} keypoints a view "
                    f"(paper, {theirs}: Acc@15 {p_lfm:g} vs {p_sg:g})",
                    f"Acc@15 {_cell(a)} vs {_cell(b)}", _separated(a, b)))
    return out


def against_the_paper(results: str | Path, section: str) -> str:
    """The markdown of a notebook's closing cell from the records in `results` (a results.json):
    its section's claims with our evidence and verdict, then the targets it reads."""
    records = load_results(results)
    made_at = ", ".join(f"scale `{s}`, seed {n}" for s, n in sorted({(r["scale"], r["seed"]) for r in records}))
    found = section_claims(records, section)
    lines = [f"Read from `{Path(results).name}` ({made_at or 'no records'}). A verdict says whether our 95% "
             "interval (instance bootstrap; paired where both rows ran on the same pairs) resolves the claim.\n"]
    if found:
        lines += ["| the paper's claim | ours (95% interval) | verdict |", "| --- | --- | --- |"]
        lines += [f"| {' | '.join(c)} |" for c in found]
    else:
        lines.append("No record of this section's claims.")
    found = section_targets(records, section)
    if found:
        lines += ["", "Targets of the paper's regime (a missed one says by how much at its worst training seed):\n",
                  "| what | paper | ours (95% interval) | target | |", "| --- | --- | --- | --- | --- |"]
        lines += [f"| {' | '.join(t)} |" for t in found]
    return "\n".join(lines) + "\n"
