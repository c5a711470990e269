"""figures/RESULTS.md: the paper's claims checked against the records of
figures/results.json (paired-bootstrap differences or separated intervals), then every table
beside the paper's numbers, headed by the scale, seed, data and stand-ins the records came from.
"""
from __future__ import annotations

from pathlib import Path

from lfm3d.io import atomic_write_bytes
from lfm3d.report import Record, format_value, load_results, metric_order, records_table
from lfm3d.shapes import SEEN_CATEGORIES, UNSEEN_CATEGORIES

from . import paper
from .rows import (FIG4_SPLITS, FINETUNED_SPLITS, LEARNED_PAPER_ROWS, LFM3D_REFERENCES, LFM3D_SPLITS, PAPER_ROWS,
                   PRETRAINED_2D, REFERENCE_3D, TABLE1_LEARNED, TABLE2_PAPER_ROWS, seed_row)
from .scales import get_scale

SPLIT_ORDER = ("shoe", "camera", "unseen")
# one flat verdict a claim; a multi-seed claim's evidence carries each seed's reading
SIGNIFICANT = "holds"
REVERSED = "reversed"
UNRESOLVED = "not resolved (the interval contains 0)"
OVERLAP = "not resolved (the intervals overlap)"
DISAGREE = "not resolved (the training seeds disagree)"
MISSING = "not measured"
FLOOR = "not measurable (both at 0)"


def verdict(low: float | None, high: float | None) -> str:
    """A paired difference's 95% interval: above 0 holds, below 0 reversed, else unresolved."""
    if low is None or high is None:
        return MISSING
    return SIGNIFICANT if low > 0 else REVERSED if high < 0 else UNRESOLVED


def _find(records: list[dict], table: str, row: str, split: str, metric: str) -> dict | None:
    return next((r for r in records if (r["table"], r["row"], r["split"], r["metric"]) == (table, row, split, metric)),
                None)


def _cell(r: dict | None, digits: int = 1) -> str:
    return "–" if r is None else format_value(r["value"], r["ci_low"], r["ci_high"], digits)


def _both_zero(a: dict | None, b: dict | None) -> bool:
    return a is not None and b is not None and a["ci_high"] == 0 and b["ci_high"] == 0


def _separated(a: dict | None, b: dict | None) -> str:
    """Two unpaired estimates: a above b when their intervals do not overlap."""
    if a is None or b is None:
        return MISSING
    if _both_zero(a, b):
        return FLOOR
    if a["ci_low"] > b["ci_high"]:
        return SIGNIFICANT
    if a["ci_high"] < b["ci_low"]:
        return REVERSED
    return OVERLAP


def _below_paper(r: dict | None, paper_value: float | None) -> str:
    """'; smaller than the paper's' when the paper's number lies above our 95% interval."""
    if r is None or paper_value is None or r["ci_high"] is None or r["ci_high"] >= paper_value:
        return ""
    return f"; smaller than the paper's (+{paper_value:g} lies above the interval)"


def _seeds(records: list[dict], *rows: str) -> list[tuple[str, tuple[str, ...]]]:
    """(label, row names) of `rows` at the first training seed and at every other seed all of
    them have records of (`rows.seed_row`; the pretrained matcher has no seed)."""
    names = {r["row"] for r in records}
    seeded = [row for row in rows if row != PRETRAINED_2D]
    extra = sorted({int(n.rsplit("training seed ", 1)[1].rstrip(")")) for n in names
                    if seeded and n.startswith(f"{seeded[0]} (training seed ")})
    out = [("first training seed", rows)]
    for s in extra:
        if all(seed_row(row, s) in names for row in seeded):
            out.append((f"training seed {s}", tuple(row if row == PRETRAINED_2D else seed_row(row, s) for row in rows)))
    return out


def _over_seeds(parts: list[tuple[str, str, str, str]]) -> tuple[str, str]:
    """(evidence, verdict) from one (seed label, evidence, verdict, note) a training seed: the
    verdict stands only when every seed's instance-bootstrap verdict is the same (the seed
    spread counts), else DISAGREE; the evidence gives each seed's numbers, `note` (the paper's
    number beside ours) and, with several seeds, that seed's reading."""
    if len(parts) == 1:
        return parts[0][1] + parts[0][3], parts[0][2]
    evidence = "; ".join(f"{label}: {e}{note} → {v.split(' (')[0]}" for label, e, v, note in parts)
    verdicts = {v for _, _, v, _ in parts}
    return evidence, verdicts.pop() if len(verdicts) == 1 else DISAGREE


def _paired_acc15(records: list[dict], label: str, split: str, row: str, ref: str) -> tuple[str, str, str, str]:
    """One seed's (label, evidence, verdict, note) for `row` beating `ref` in Acc@15 on `split`:
    the paired-bootstrap difference of Table 1 decides."""
    d = _find(records, "table1", row, split, f"acc@15 - {ref}")
    a, b = (_find(records, "table1", n, split, "acc@15") for n in (row, ref))
    return (label, f"Acc@15 {_cell(a)} vs {_cell(b)}; paired difference {_cell(d)}",
            FLOOR if _both_zero(a, b) else verdict(d and d["ci_low"], d and d["ci_high"]), "")


def claims(records: list[dict]) -> list[tuple[str, str, str]]:
    """The paper's claims checked against our records: (claim, our evidence, verdict)."""
    return [c[1:] for c in keyed_claims(records)]


def keyed_claims(records: list[dict]) -> list[tuple[str, str, str, str]]:
    """(key, claim, our evidence, verdict) for each claim checked; the key ("acc15 <row>",
    "recall <split>", "precision <split>", "pe <split>", "recall rendered", "finetune <split>",
    "noise", "sift", "nocs") names it for the README's summary. LFM-3D
    against the finetuned 2D matcher and the finetuned against the pretrained one use the
    paired-bootstrap differences of Table 1 and Fig. 4 (same pairs); other comparisons need
    non-overlapping intervals. Where the release matchers have several training seeds, each seed
    is checked and the verdicts must agree."""
    out = []
    for lfm, ref in LFM3D_REFERENCES.items():
        split = LFM3D_SPLITS[lfm]
        parts = [_paired_acc15(records, label, split, *pair) for label, pair in _seeds(records, lfm, ref)]
        what = ("beyond the paper: LFM-3D with the rendered (exact) NOCS beats" if lfm == REFERENCE_3D
                else f"Table 1: {lfm} beats") + f" {ref} on {split} 90–120° pairs (Acc@15)"
        out.append((f"acc15 {lfm}", what, *_over_seeds(parts)))
    for split, lfm, raw in (("shoe", "LFM-3D NOCS (shoe)", "SG + NOCS (shoe)"),
                            ("camera", "LFM-3D MDE (camera)", "SG + MDE (camera)"),
                            ("shoe", REFERENCE_3D, None)):
        if raw is None:     # beyond the paper: the upper bound's recall gain only
            gain = _find(records, "fig4", lfm, split, "recall_gain")
            out.append(("recall rendered", "beyond the paper: LFM-3D with the rendered NOCS raises the match recall (shoe, Fig. 4)",
                        f"max-recall gain {_cell(gain)} points", verdict(gain and gain["ci_low"], gain and gain["ci_high"])))
            continue
        ref = paper.FIG4.get(split, {})
        paper_txt = (f" (paper: +{ref['recall_gain_over_finetuned']} recall, "
                     f"+{ref['precision_gain_at_finetuned_max_recall']} precision)") if ref else ""
        recall, precision, pe = [], [], []
        for label, (lfm_s, raw_s) in _seeds(records, lfm, raw):
            gain = _find(records, "fig4", lfm_s, split, "recall_gain")
            prec = _find(records, "fig4", lfm_s, split, "precision_gain@baseline_max_recall")
            recall.append((label, f"max-recall gain {_cell(gain)} points",
                           verdict(gain and gain["ci_low"], gain and gain["ci_high"]),
                           _below_paper(gain, ref.get("recall_gain_over_finetuned"))))
            precision.append((label, f"precision gain {_cell(prec)} points (at the highest recall both curves reach)",
                              verdict(prec and prec["ci_low"], prec and prec["ci_high"]),
                              _below_paper(prec, ref.get("precision_gain_at_finetuned_max_recall"))))
            a, b = (_find(records, "fig4", n, split, "max_recall") for n in (lfm_s, raw_s))
            pe.append((label, f"max recall {_cell(a)} vs {_cell(b)}", _separated(a, b), ""))
        out.append((f"recall {split}", f"Fig. 4: LFM-3D raises the match recall over the finetuned 2D model ({split}){paper_txt}",
                    *_over_seeds(recall)))
        out.append((f"precision {split}", f"Fig. 4: LFM-3D is more precise at the finetuned model's maximum recall ({split})",
                    *_over_seeds(precision)))
        out.append((f"pe {split}", f"Fig. 4: the positional encoding helps: LFM-3D above +3D without PE ({split})",
                    *_over_seeds(pe)))
    for ft, split in FINETUNED_SPLITS.items():
        parts = [_paired_acc15(records, label, split, *pair) for label, pair in _seeds(records, ft, PRETRAINED_2D)]
        out.append((f"finetune {split}", f"Table 1: finetuning on object renders beats the pretrained 2D matcher ({split})",
                    *_over_seeds(parts)))
    noisy = [r for r in records if r["table"] == "signal_noise" and r["metric"] == "precision"
             and r["row"].startswith(f"{REFERENCE_3D}, fed rendered NOCS")]
    net = _find(records, "signal_noise", f"{REFERENCE_3D}, fed the NOCS network", "shoe", "precision")
    if noisy and net:
        def cm(row):
            r = _find(records, "signal_noise", row, "shoe", "nocs_cm")
            return f"{r['value']:.1f} cm" if r else "?"
        curve = ", ".join(f"{cm(r['row'])}: {r['value']:.1f}" for r in noisy)
        out.append(("noise", "beyond the paper: LFM-3D's gain needs an accurate NOCS (match precision of the rendered-NOCS "
                    "model as its input's NOCS error grows)",
                    f"precision by input error {curve}; with the NOCS network ({cm(net['row'])}): {_cell(net)}",
                    _separated(noisy[0], net)))
    sift = [_find(records, "table1", "SIFT + MNN", s, "acc@15") for s in ("shoe", "camera", "unseen")]
    if all(sift):
        low = all(r["value"] < 15 for r in sift)
        out.append(("sift", "Table 1: classical matching fails at 90–120° (SIFT + MNN Acc@15 ≤ 13.2 %)",
                    "SIFT + MNN Acc@15 " + ", ".join(_cell(r) for r in sift) + " (shoe, camera, unseen)",
                    SIGNIFICANT if low else REVERSED))
    nocs = _find(records, "nocs", "nocs_net, unseen instances", "synthetic", "nocs_cm")
    if nocs:
        lo, target = nocs["ci_low"], paper.NOCS_ERROR_CM
        reached = lo is not None and lo <= target
        nocs_verdict = (SIGNIFICANT if reached else
                        f"close, not reached (the interval lies above {target:g} cm, within 1.5 ×)"
                        if nocs["value"] <= 1.5 * target else "not reproduced at this scale")
        out.append(("nocs", f"Sec. 4.2: the NOCS network reaches {target} cm on unseen shoes",
                    f"{_cell(nocs, 2)} cm on unseen shoe instances", nocs_verdict))
    return out


GROUND_TRUTH_ROW = "ALIKED + all ground-truth matches (upper bound)"


def _paper_acc15(row: str, split: str) -> float:
    return paper.TABLE1[LEARNED_PAPER_ROWS[row]][split]["acc@15"]


def targets(records: list[dict]) -> list[tuple[str, str, str, str, str]]:
    """The paper-regime issue's targets on the rendered 90-120 deg test pairs, read off the
    records: (what, the paper's, ours, target, met). A learned row is checked at every training
    seed it has records of and meets its target only at all of them; "–" where not measured."""
    ft, lfm = "SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)"
    fig4 = paper.FIG4["shoe"]
    checks = [  # what, paper, (table, row, split, metric), minimum value, interval above 0 needed
        ("ground-truth matches per shoe pair (median)", "–", ("table1", GROUND_TRUTH_ROW, "shoe", "median_matches"),
         40.0, False),
        ("pose from all ground-truth matches, shoe Acc@15 (%)", "–", ("table1", GROUND_TRUTH_ROW, "shoe", "acc@15"),
         85.0, False),
        (f"{ft} Fig. 4 max recall (%)", f"{fig4['finetuned_max_recall']:g}", ("fig4", ft, "shoe", "max_recall"),
         25.0, False),
        (f"{ft} Acc@15 (%)", f"{_paper_acc15(ft, 'shoe'):g}", ("table1", ft, "shoe", "acc@15"), 15.0, False),
        (f"{lfm} − {ft}: max-recall gain (points)", f"+{fig4['recall_gain_over_finetuned']:g}",
         ("fig4", lfm, "shoe", "recall_gain"), 5.0, True),
        (f"{lfm} − {ft}: precision at the 2D matcher's max recall (points)",
         f"+{fig4['precision_gain_at_finetuned_max_recall']:g}",
         ("fig4", lfm, "shoe", "precision_gain@baseline_max_recall"), None, True),
        (f"{lfm} − {ft}: Acc@15, paired (points)", f"+{_paper_acc15(lfm, 'shoe') - _paper_acc15(ft, 'shoe'):.1f}",
         ("table1", lfm, "shoe", f"acc@15 - {ft}"), None, True)]
    checks += [(f"{row} − {PRETRAINED_2D}: Acc@15 on {split}, paired (points)",
                f"+{_paper_acc15(row, split) - _paper_acc15(PRETRAINED_2D, split):.1f}",
                ("table1", row, split, f"acc@15 - {PRETRAINED_2D}"), None, True) for row, split in FINETUNED_SPLITS.items()]
    out = []
    for what, paper_value, (table, row, split, metric), minimum, above_zero in checks:
        found = []
        for label, (row_s, *others) in _seeds(records, row, *([ft] if row == lfm else [])):
            metric_s = metric if not others else metric.replace(ft, others[0])
            r = _find(records, table, row_s, split, metric_s)
            if r is not None:
                found.append((label, r))
        if not found:
            out.append((what, paper_value, "–", _target_text(minimum, above_zero), MISSING))
            continue
        ours = "; ".join((f"{label}: " if len(found) > 1 else "") + _cell(r) for label, r in found)
        out.append((what, paper_value, ours, _target_text(minimum, above_zero),
                    _shortfall([r for _, r in found], minimum, above_zero)))
    return out


def _shortfall(found: list[dict], minimum: float | None, above_zero: bool) -> str:
    """Met when every seed's record meets the target, else missed, and by how much at the worst
    seed: the value's distance below `minimum`, the interval's lower end (at or below 0)."""
    worst, lows = min(r["value"] for r in found), [r["ci_low"] for r in found]
    short = [f"by {minimum - worst:.1f}"] if minimum is not None and worst < minimum else []
    if above_zero and (None in lows or min(lows) <= 0):
        short.append("no interval" if None in lows else f"lower end {min(lows):.1f}")
    return f"missed ({'; '.join(short)})" if short else "met"


def _target_text(minimum: float | None, above_zero: bool) -> str:
    parts = ([f"≥ {minimum:g}"] if minimum is not None else []) + (["interval above 0"] if above_zero else [])
    return ", ".join(parts)


def results_markdown(records: list[dict], header: str) -> str:
    """figures/RESULTS.md: `header` (scale, seed, data, stand-ins), the claims, then every table
    of `records` beside the paper's numbers (italic rows)."""
    recs = [Record(**r) for r in records]

    def table(name):
        return [r for r in recs if r.table == name and " - " not in r.metric]

    def splits_of(rs):
        present = list(dict.fromkeys(r.split for r in rs))
        return tuple(sorted(present, key=lambda s: (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER),
                                                    present.index(s))))

    parts = [header.rstrip() + "\n", "## Which of the paper's claims hold here\n",
             "| claim | ours (95% interval) | verdict |", "| --- | --- | --- |"]
    parts += [f"| {c} | {e} | {v} |" for c, e, v in claims(records)]
    parts += ["", "## Targets (rendered 90–120° test pairs)\n",
              "A missed one says by how much at its worst training seed (the shortfall below the "
              "minimum, the interval's lower end); the release matchers' cards (`models/`) and "
              "`figures/training_curves.png` show the validation curves it comes from.\n",
              "| what | paper | ours (95% interval) | target | |", "| --- | --- | --- | --- | --- |"]
    parts += [f"| {w} | {p} | {o} | {t} | {m} |" for w, p, o, t, m in targets(records)]
    parts.append("")
    row_maps = {"table1": {**PAPER_ROWS, **LEARNED_PAPER_ROWS}, "table2": TABLE2_PAPER_ROWS, "table3": LEARNED_PAPER_ROWS,
                "table4": {**{f"SG-Finetuned ({n})": f"SP ({p}) + SG" for n, p in _table4_counts(recs)},
                           **{f"LFM-3D ({n})": f"SP ({p}) + LFM-3D" for n, p in _table4_counts(recs)}}}
    titles = {"table1": ("Table 1: relative pose, rendered 90–120° test pairs (rotation error Acc@N, %)", paper.TABLE1),
              "table2": ("Table 2: NOCS filtering of the finetuned 2D matcher (shoe)", paper.TABLE2),
              "table3": ("Table 3: per unseen category", paper.TABLE3),
              "table4": ("Table 4: keypoints per view at test time, no retraining (shoe)", paper.TABLE4),
              "temple": ("Real photographs: the Middlebury temple ring, by optical-axis angle", None),
              "fig4": ("Fig. 4: match precision / recall against the finetuned 2D matcher (%)", None),
              "signal_noise": ("Beyond the paper: LFM-3D against the error of its NOCS input (shoe)", None),
              "angle_bands": ("Beyond the paper: Acc@15 by the angle between the views (shoe)", None),
              "nocs": ("NOCS network (Sec. 4.2; paper: 1.4 cm on unseen shoes)", None),
              "depth": ("Inverse-depth network (scale/shift-aligned)", None)}
    for name, (title, paper_table) in titles.items():
        rs = table(name)
        if not rs:
            continue
        metrics = tuple(sorted(dict.fromkeys(r.metric for r in rs), key=metric_order))
        if name.startswith("table") or name == "temple":
            metrics = paper.ACC           # the paper's columns; AUCs are in results.json and <table>.md
        digits = {"depth": 3, "nocs": 2}.get(name, 1)
        parts += [f"## {title}\n", records_table(rs, metrics, splits_of(rs), paper_table, row_maps.get(name), digits)]
    diffs = [r for r in recs if " - " in r.metric]
    if diffs:
        parts += ["## Paired differences on the same pairs: LFM-3D minus the finetuned 2D matcher, the finetuned "
                  "minus the pretrained one (paired bootstrap)\n",
                  "| split | method | metric | difference [95% interval] | verdict |", "| --- | --- | --- | --- | --- |"]
        parts += [f"| {r.split} | {r.row} | {r.metric} | {format_value(r.value, r.ci_low, r.ci_high)} | "
                  f"{verdict(r.ci_low, r.ci_high)} |" for r in diffs]
        parts.append("")
    return "\n".join(parts)


README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"


def _seed_cells(records: list[dict], table: str, split: str, metric: str, row: str, ref: str | None = None,
                digits: int = 1) -> str:
    """`row`'s record at each training seed ('a; seed 1: b'); with `ref`, 'row vs ref (paired d)'
    where the metric's paired difference is `metric - ref`."""
    cells = []
    for label, rows in _seeds(records, row, *([ref] if ref else [])):
        text = _cell(_find(records, table, rows[0], split, metric), digits)
        if ref:
            b = _find(records, table, rows[1], split, metric)
            d = _find(records, table, rows[0], split, f"{metric} - {rows[1]}")
            text = f"{_cell(_find(records, table, rows[0], split, metric))} vs {_cell(b)} (paired {_cell(d)})"
        cells.append(text if label == "first training seed" else f"{label.replace('training ', '')}: {text}")
    return "; ".join(cells)


def readme_summary(records: list[dict]) -> str:
    """The README's 'paper vs here' table (<= 10 rows), every number from `records` or
    lfm3d.experiments.paper, each claim's verdict from `keyed_claims`."""
    verdicts = {key: v for key, _, _, v in keyed_claims(records)}
    t1, ft, lfm, pre = paper.TABLE1, "SG-Finetuned (shoe)", "LFM-3D NOCS (shoe)", PRETRAINED_2D
    gen, gen_ft = "LFM-3D MDE (generic)", "SG-Finetuned (generic)"
    fig4 = paper.FIG4["shoe"]

    def p15(row, split="shoe"):
        return f"{t1[row][split]['acc@15']:g}"

    rows = [  # what, the paper's, ours, verdict key
        ("Table 1: classical matching fails (SIFT + MNN, shoe Acc@15 %)", p15("SIFT + MNN"),
         _cell(_find(records, "table1", "SIFT + MNN", "shoe", "acc@15")), "sift"),
        ("Table 1: finetuning beats the pretrained 2D matcher (shoe Acc@15 %)",
         f"{p15(LEARNED_PAPER_ROWS[ft])} vs {p15(LEARNED_PAPER_ROWS[pre])}",
         _seed_cells(records, "table1", "shoe", "acc@15", ft, pre), "finetune shoe"),
        ("Table 1: LFM-3D (NOCS) beats the finetuned 2D matcher (shoe Acc@15 %)",
         f"{p15(LEARNED_PAPER_ROWS[lfm])} vs {p15(LEARNED_PAPER_ROWS[ft])}",
         _seed_cells(records, "table1", "shoe", "acc@15", lfm, ft), f"acc15 {lfm}"),
        ("Fig. 4: LFM-3D (NOCS) raises the max recall (gain, points)", f"+{fig4['recall_gain_over_finetuned']:g}",
         _seed_cells(records, "fig4", "shoe", "recall_gain", lfm), "recall shoe"),
        ("Fig. 4: precision at the finetuned model's max recall (gain, points)",
         f"+{fig4['precision_gain_at_finetuned_max_recall']:g}",
         _seed_cells(records, "fig4", "shoe", "precision_gain@baseline_max_recall", lfm), "precision shoe"),
        ("Table 1: LFM-3D (MDE, generic) beats the finetuned 2D matcher (unseen Acc@15 %)",
         f"{p15(LEARNED_PAPER_ROWS[gen], 'unseen')} vs {p15(LEARNED_PAPER_ROWS[gen_ft], 'unseen')}",
         _seed_cells(records, "table1", "unseen", "acc@15", gen, gen_ft), f"acc15 {gen}"),
        ("Sec. 4.2: NOCS network error on unseen shoes (cm)", f"{paper.NOCS_ERROR_CM:g}",
         _cell(_find(records, "nocs", "nocs_net, unseen instances", "synthetic", "nocs_cm"), 2), "nocs"),
        ("Bound: LFM-3D fed the exact (rendered) NOCS (shoe Acc@15 %)", "–",
         _seed_cells(records, "table1", "shoe", "acc@15", REFERENCE_3D, ft), f"acc15 {REFERENCE_3D}"),
        ("Bound: all ground-truth matches (shoe Acc@15 %)", "–",
         _cell(_find(records, "table1", GROUND_TRUTH_ROW, "shoe", "acc@15")), None)]
    made_at = sorted({(r["scale"], r["seed"]) for r in records})
    at = ", ".join(f"scale `{s}`, seed {seed}" for s, seed in made_at)
    lines = [f"Here: {at}; 95% intervals over the test instances; `seed 1:` is the second training seed. "
             "Written by `nbrun` from `figures/results.json` (all of it: `figures/RESULTS.md`).", "",
             "| claim or bound | paper | here | verdict |", "| --- | --- | --- | --- |"]
    lines += [f"| {w} | {p} | {o} | {verdicts.get(k, MISSING) if k else '–'} |" for w, p, o, k in rows]
    return "\n".join(lines)


def write_readme_summary(readme: str | Path, figures_dir: str | Path) -> Path:
    """Rewrite the block between README_BEGIN and README_END of `readme` with `readme_summary`
    of `figures_dir/results.json`."""
    readme = Path(readme)
    text = readme.read_text()
    if text.count(README_BEGIN) != 1 or text.count(README_END) != 1 or text.index(README_BEGIN) > text.index(README_END):
        raise ValueError(f"{readme}: needs one {README_BEGIN} line before one {README_END} line")
    head, rest = text.split(README_BEGIN)
    block = readme_summary(load_results(Path(figures_dir) / "results.json"))
    atomic_write_bytes(readme, f"{head}{README_BEGIN}\n{block}\n{README_END}{rest.split(README_END, 1)[1]}".encode())
    return readme


def _table4_counts(recs: list[Record]) -> list[tuple[int, int]]:
    """Our Table-4 keypoint counts (from the row names) paired with the paper's 1024/2048/4096."""
    counts = sorted({int(r.row.rsplit("(", 1)[1].rstrip(")")) for r in recs if r.table == "table4"})
    return list(zip(counts, (1024, 2048, 4096)))


def write_results_markdown(figures_dir: str | Path) -> Path:
    """Write `figures_dir/RESULTS.md` from `figures_dir/results.json`, headed by the scale and
    seed the records were made at (records of several scales or seeds are refused) and by the
    agreement of the last measured rerun where `figures_dir/rerun.json` says it."""
    records = load_results(Path(figures_dir) / "results.json")
    made_at = sorted({(r["scale"], r["seed"]) for r in records})
    if len(made_at) != 1:
        raise ValueError(f"{Path(figures_dir) / 'results.json'} holds records of {len(made_at)} (scale, seed) "
                         f"combinations {made_at}: one RESULTS.md describes one")
    scale, seed = made_at[0]
    path = Path(figures_dir) / "RESULTS.md"
    from .compare import rerun_note     # here: compare imports this module
    header = results_header(scale, seed) + power_note(records, scale) + rerun_note(Path(figures_dir) / "rerun.json")
    atomic_write_bytes(path, results_markdown(records, header).encode())
    return path


def power_note(records: list[dict], scale) -> str:
    """RESULTS.md's sentence on the size of the test set: the widths the headline comparison's
    paired Acc@15 intervals (Table 1, LFM-3D minus the finetuned 2D matcher, shoe, every training
    seed) have at its instances, what the square-root rule predicts for four times as many, and
    where that set is evaluated; "" when the records have no such interval."""
    d = get_scale(scale).data
    row = "LFM-3D NOCS (shoe)"
    found = [_find(records, "table1", rows[0], "shoe", f"acc@15 - {rows[1]}")
             for _, rows in _seeds(records, row, LFM3D_REFERENCES[row])]
    halves = [(r["ci_high"] - r["ci_low"]) / 2 for r in found
              if r is not None and r["ci_low"] is not None and r["ci_high"] is not None]
    if not halves:
        return ""
    predicted = max(halves) / 2
    return (f"\n**Test-set size.** {d.test_pairs} pairs a seen class, of {d.test_instances} instances: the paired "
            f"Acc@15 intervals of {row} against {LFM3D_REFERENCES[row]} are ±{min(halves):.1f}–{max(halves):.1f} "
            "points wide here. A cluster-bootstrap interval narrows with the square root of the instances, so four "
            f"times as many ({4 * d.test_instances} instances, {4 * d.test_pairs} pairs) should give about "
            f"±{min(halves) / 2:.1f}–{predicted:.1f}"
            + (", enough to tell a 6-point effect from 0" if predicted < 6 else "")
            + ". That set is evaluated by `studies/headline_power.py`, outside `make figures`, whose time on 2 cores "
            "it would lengthen by half or more (docs/studies.md gives its measured widths and time).\n")


def _release_steps(r) -> str:
    """'750 steps', or with `variant_recipes`: '750 steps (1500: A, B; 6000, pairs 8192: C)' (a
    MatcherReleaseScale)."""
    by_recipe = {}
    for name, recipe in r.variant_recipes:
        by_recipe.setdefault(recipe, []).append(name)
    say = lambda recipe: ", ".join(  # noqa: E731  (with a patience, `steps` is the schedule's length: at most)
        (f"up to {v}" if dict(recipe).get("patience") else str(v)) if k == "steps" else f"{k} {v}" for k, v in recipe)
    return f"{r.steps} steps" + "".join(f" ({say(recipe)}: {', '.join(names)})" for recipe, names in by_recipe.items())


def results_header(scale, seed: int) -> str:
    """RESULTS.md's opening: how it was made, the scale, seed, data sources and stand-ins."""
    S = get_scale(scale)
    d, f, m, t = S.data, S.features, S.matcher, S.train
    released = ("; the committed release models of `models/`, loaded, not trained: each card says how it "
                "was made") if S.signals.released else ""
    r = S.matcher_release
    seeds = ", ".join(map(str, r.seeds))
    one_seed = f"; {', '.join(r.one_seed_variants)} at seed {r.seeds[0]}" if r.one_seed_variants else ""
    release_matchers = (f" The release matchers ({', '.join(r.variants)} at training seeds {seeds}{one_seed}; "
                        f"`models/`, trained by "
                        f"`make train`) are finetuned for {_release_steps(r)} on their own pair set, {r.pairs} pairs a "
                        f"class of {r.instances[1] - r.instances[0]} instances ({r.image_size} px; the generic ones: "
                        "every seen class's), validated "
                        "on 90–120° pairs of held-out training-range instances; a second seed's row is marked "
                        "`(training seed 1)`.") if r.names else ""
    unreleased = sorted({n for rows in (*FIG4_SPLITS.values(), *TABLE1_LEARNED.values()) for n in rows} - set(r.names))
    small_recipe = f" for {t.stage2_steps} steps at batch {t.batch_size}"
    if r.names and unreleased:
        release_matchers += f" The other variants ({', '.join(unreleased)}) train{small_recipe}."
    small_recipe = small_recipe if unreleased else ""
    train_size = d.train_image_size or d.image_size
    unseen_pairs = f" and {d.unseen_test_pairs} per unseen one" if d.unseen_test_pairs else ""
    # Where every matcher is released, the scale's own training split is only drawn (01_data).
    train_split = (f"{d.train_instances} training instances each, {d.train_pairs} training pairs at "
                   f"{d.train_angle[0]:g}–{d.train_angle[1]:g}°" + ("" if unreleased else
                   ": the scale's own training split, drawn in 01_data and used by no loaded model; the release "
                   "matchers' pair sets are under Stand-ins"))
    threshold = (f" The trained matchers and \"{PRETRAINED_2D}\" take their mutual matches above probability "
                 f"{S.match_threshold:g}, the wheel's ALIKED + LightGlue baseline LightGlue's default 0.1 (at 0.1 the "
                 "finetuned 2D shoe matcher returned no match on most held-out training-range 90–120° pairs: "
                 "studies/sweep_match_threshold.py, which chose the value).") if S.match_threshold is not None else ""
    layers = f"all {m.layers} of its layers" if m.layers == 9 else f"its first {m.layers} layers"
    reference = (f"; it is not a release matcher (trained here{small_recipe}): its gains over "
                 "the release SG-Finetuned (shoe) mix the recipe with the signal") if r.names and \
        REFERENCE_3D not in r.names else ""
    return f"""# Results at scale `{S.name}`, seed {seed}

Written by `make figures` (`python -m lfm3d.experiments.nbrun --scale {S.name} --seed {seed}`) from
`figures/results.json`; every number below is a record there. Intervals are 95% bootstrap
intervals over the test pairs' object instances (the cluster bootstrap, 1000 resamples; a
real photograph pair is its own cluster; with {d.test_instances} test instances a category the
intervals are coarse); italic rows are the paper's numbers. The paper
evaluates on Objectron and GSO renders; our numbers are on different data, so compare the
*orderings and gaps*, not the absolute values.

**Data.** Procedural textured objects rendered with pyrender (EGL, longer side {d.image_size} px
for the test pairs, {train_size} px for the training pairs): seen categories {", ".join(SEEN_CATEGORIES)} ({train_split}), unseen
categories {", ".join(UNSEEN_CATEGORIES)}; test pairs are {d.test_pairs} per seen category{unseen_pairs} of
{d.test_instances} held-out instances at {d.test_angle[0]:g}–{d.test_angle[1]:g}° between the
optical axes. Real photographs: the Middlebury temple ring (`data/templeSparseRing`).

**Stand-ins.** SuperPoint → pretrained ALIKED-n16 ({f.max_keypoints} keypoints per view at
test, {t.max_keypoints} in training); SG-MegaDepth → the pretrained ALIKED LightGlue
("2D matcher (pretrained)"); SuperGlue finetuning → {layers}
finetuned{small_recipe}.{release_matchers} The paper's NOCS U-Net and DPT → small
U-Nets trained on single crops rendered for them (`lfm3d.signaldata`: {S.signals.instances}
instances of their own id range, {S.signals.train_crops} crops, {S.signals.steps} steps; no pair-set
instance among them{released}); Objectron → held-out renders and the temple.
LoFTR and the official SuperPoint/SuperGlue weights are not available offline: those rows
are absent.

**Recipe deviations at `{S.name}`** (each chosen on held-out *training* pairs, never the test
pairs): the 3D term is bounded (gate × LayerNorm, gate starting at 0:
`signal_gate={m.signal_gate}`), gradients are clipped at {t.grad_clip:g}, stage-2 lr {t.lr:g} with
the 3D branch at ×{t.signal_lr_factor:g}.{threshold} "LFM-3D NOCS (shoe, rendered NOCS)" is beyond the paper:
trained and tested with the exact rendered NOCS, the upper bound of what the 3D input adds{reference}.
"""
