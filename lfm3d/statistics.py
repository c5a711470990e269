"""Per-pair records (`lfm3d.evaluation`) -> table rows: Acc@N / AUC with bootstrap intervals
over object instances (the cluster bootstrap: a pair's errors are not independent of its
instance's other pairs; `clusters_of`), pooled match precision / recall, paired differences
between two methods on the same pairs, and the precision / recall curves of Fig. 4 with its
two statistics.

Precision with nothing predicted is undefined: NaN (the convention of `lfm3d.metrics`), in a
pair's record, in a pooled row and on a curve.
"""
from __future__ import annotations

import numpy as np

from . import metrics
from .textures import stable_seed

ACC_COLUMNS = tuple(f"Acc@{t:g}" for t in metrics.ACC_THRESHOLDS)


AUC_COLUMNS = tuple(f"AUC@{t:g}" for t in metrics.AUC_THRESHOLDS)


def _pooled(rows: np.ndarray) -> tuple[float, float]:
    """`metrics.pooled_precision_recall` of stacked (predicted, correct, gt) rows (P, 3)."""
    return metrics.pooled_precision_recall(dict(zip(("predicted", "correct", "gt"), rows.sum(0))))


def clusters_of(records: list[dict]) -> np.ndarray:
    """The bootstrap cluster of each record: its object instance ("category/instance") for a
    rendered pair, else the pair itself (a real photograph pair has no instance)."""
    return np.array([r.get("instance") or f"pair {r.get('pair', r.get('name', i))}" for i, r in enumerate(records)])


def _cluster_by_pair(records: list[dict]) -> dict:
    """pair index -> its bootstrap cluster (`clusters_of`), the same for every method's record."""
    return dict(zip((r["pair"] for r in records), clusters_of(records)))


def summarize(records: list[dict], n_boot: int = 1000, seed: int = 0) -> list[dict]:
    """One row per method (in order of appearance): pairs, Acc@5/10/15 and AUC@5/10/20 of the
    rotation error with 95% cluster-bootstrap intervals (`<col>_lo`, `<col>_hi`), median rotation error,
    mean and median matches, pooled match precision / recall with intervals (rendered pairs)."""
    rows = []
    for name in dict.fromkeys(r["method"] for r in records):
        rs = [r for r in records if r["method"] == name]
        err = np.array([r["rot_err"] for r in rs])
        clusters = clusters_of(rs)
        row = {"method": name, "pairs": len(rs), "instances": len(np.unique(clusters))}
        for col, (v, lo, hi) in metrics.pose_summary(err, n_boot, seed, clusters=clusters).items():
            row[col], row[f"{col}_lo"], row[f"{col}_hi"] = v, lo, hi
        row["median_rot_err"] = float(np.median(err))
        n = np.array([r["n_matches"] for r in rs], float)
        row["matches"] = float(np.nanmean(n)) if np.isfinite(n).any() else float("nan")
        row["median_matches"] = float(np.nanmedian(n)) if np.isfinite(n).any() else float("nan")
        counts = np.array([[r["predicted"], r["correct"], r["gt"]] for r in rs], float)
        for col, stat in (("precision", lambda c: _pooled(c)[0]), ("recall", lambda c: _pooled(c)[1])):
            if np.isfinite(counts).all() and len(counts):
                v, lo, hi = metrics.bootstrap_ci(counts, stat, n_boot, seed, clusters=clusters)
                row[col], row[f"{col}_lo"], row[f"{col}_hi"] = 100 * v, 100 * lo, 100 * hi
            else:
                row[col] = row[f"{col}_lo"] = row[f"{col}_hi"] = float("nan")
        rows.append(row)
    return rows


def band_rows(records: list[dict], bands: tuple[tuple[float, float], ...], column: str = "Acc@15",
              n_boot: int = 1000, seed: int = 0) -> list[dict]:
    """`column` of each method within each band of the angle between the views (lo <= angle <
    hi, the last band closed), with its 95% cluster-bootstrap interval: rows {method, band,
    lo_deg, hi_deg, pairs, instances, <column>, <column>_lo, <column>_hi}; bands without pairs
    are left out."""
    out = []
    for name in dict.fromkeys(r["method"] for r in records):
        mine = [r for r in records if r["method"] == name]
        for k, (lo, hi) in enumerate(bands):
            inside = metrics.in_band([r["angle"] for r in mine], lo, hi, closed=k == len(bands) - 1)
            rs = [r for r, keep in zip(mine, inside) if keep]
            if not rs:
                continue
            clusters = clusters_of(rs)
            v, v_lo, v_hi = metrics.pose_summary(np.array([r["rot_err"] for r in rs]), n_boot, seed,
                                                 clusters=clusters)[column]
            out.append({"method": name, "band": f"{lo:.0f}–{hi:.0f}°", "lo_deg": lo, "hi_deg": hi, "pairs": len(rs),
                        "instances": len(np.unique(clusters)), column: v, f"{column}_lo": v_lo, f"{column}_hi": v_hi})
    return out


def paired_differences(records: list[dict], reference: str, column: str = "Acc@10", n_boot: int = 1000,
                       seed: int = 0) -> list[dict]:
    """For each method other than `reference`: its `column` minus the reference's, on the same
    pairs, with a 95% paired cluster-bootstrap interval (the same instances for both)."""
    thresholds = {f"Acc@{t:g}": (metrics.accuracy_at, t) for t in metrics.ACC_THRESHOLDS}
    thresholds.update({f"AUC@{t:g}": (metrics.pose_auc, t) for t in metrics.AUC_THRESHOLDS})
    fn, t = thresholds[column]
    by, cluster = {}, _cluster_by_pair(records)
    for r in records:
        by.setdefault(r["method"], {})[r["pair"]] = r["rot_err"]
    if reference not in by:
        return []
    out = []
    for name, errs in by.items():
        if name == reference:
            continue
        common = sorted(set(errs) & set(by[reference]))
        a = np.array([errs[p] for p in common])
        b = np.array([by[reference][p] for p in common])
        clusters = np.array([cluster[p] for p in common])
        d, lo, hi = metrics.paired_bootstrap_diff(a, b, lambda e: fn(e, t), n_boot, seed, clusters=clusters)
        out.append({"method": name, "reference": reference, "metric": column, "pairs": len(common),
                    "instances": len(np.unique(clusters)),
                    "difference": d, "lo": lo, "hi": hi})
    return out


def pr_counts(records: list[dict], thresholds: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pair counts behind the pooled precision / recall curve of records kept with `keep_matches`: pair (P,),
    predicted (P, T) and correct (P, T) matches with score >= threshold (ignored keypoints
    excluded), gt (P,) ground-truth matches. Pooled sums give the pooled curve."""
    t = np.asarray(thresholds, float)
    pred, corr, gt, pair = [], [], [], []
    for r in records:
        if "matches0" not in r:
            raise ValueError(f"record of {r['method']!r} (pair {r.get('pair')}) has no matches: evaluate with keep_matches=True")
        m, s, g = np.asarray(r["matches0"]), np.asarray(r["scores0"]), np.asarray(r["gt0"])
        kept = s[None, :] >= t[:, None]
        predicted = (m >= 0) & (g != -2)
        pred.append((kept & predicted).sum(1))
        corr.append((kept & predicted & (m == g)).sum(1))
        gt.append(int((g >= 0).sum()))
        pair.append(r["pair"])
    return {"pair": np.array(pair), "predicted": np.array(pred, float).reshape(-1, len(t)),
            "correct": np.array(corr, float).reshape(-1, len(t)), "gt": np.array(gt, float)}


def _curve(counts: dict, rows: np.ndarray | slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Pooled (precision (T,), recall (T,)) of the counts' `rows`."""
    pred, corr, gt = counts["predicted"][rows].sum(0), counts["correct"][rows].sum(0), counts["gt"][rows].sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(pred > 0, corr / pred, np.nan)
    return precision, (corr / gt if gt else np.full(len(pred), np.nan))


def pr_curve(records: list[dict], thresholds: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The pooled precision / recall curve of records kept with `keep_matches` while the
    confidence threshold sweeps [0, 1] (paper Fig. 4): thresholds (T,), precision (T,) (NaN
    where nothing is kept), recall (T,)."""
    t = np.linspace(0.0, 1.0, 101) if thresholds is None else np.asarray(thresholds, float)
    precision, recall = _curve(pr_counts(records, t))
    return {"thresholds": t, "precision": precision, "recall": recall}


def max_recall(recall: np.ndarray) -> float:
    """The highest recall a curve reaches (at its lowest threshold)."""
    return float(np.nanmax(recall)) if np.isfinite(recall).any() else float("nan")


def precision_at_recall(precision: np.ndarray, recall: np.ndarray, target: float) -> float:
    """Interpolated precision at recall `target`: the best precision among the thresholds whose
    recall is >= target (NaN if the curve never reaches it)."""
    ok = np.isfinite(precision) & (recall >= target - 1e-12)
    return float(precision[ok].max()) if ok.any() else float("nan")


def fig4_statistics(precision: np.ndarray, recall: np.ndarray, ref_precision: np.ndarray,
                    ref_recall: np.ndarray) -> dict[str, float]:
    """The two numbers of the paper's Fig. 4 text for one curve against the reference (the 2D
    finetuned model), in percent: max recall, its gain over the reference's max recall, and
    both curves' precision at the reference's max recall with the gain there. Rule: the
    precision is read at the highest recall both curves reach, min(max recall, reference's max
    recall): the reference's max recall itself unless this curve stops short of it, so that it
    is defined for every curve that has a recall and never turns undefined by one match."""
    r_ref, r = max_recall(ref_recall), max_recall(recall)
    target = float(np.minimum(r, r_ref))        # NaN when either curve has no recall
    p = precision_at_recall(precision, recall, target)
    p_ref = precision_at_recall(ref_precision, ref_recall, target)
    return {"max_recall": 100 * r, "recall_gain": 100 * (r - r_ref),
            "precision@baseline_max_recall": 100 * p, "precision_gain@baseline_max_recall": 100 * (p - p_ref)}


def pr_summary(records: list[dict], reference: str, n_boot: int = 1000, seed: int = 0,
               thresholds: np.ndarray | None = None) -> dict:
    """Pooled PR curves per method (records from `evaluation.evaluate_pairs(..., keep_matches=True)`) and the Fig. 4
    statistics of each against `reference`, with 95% bootstrap intervals over instances (the same
    resampled instances for a method and the reference; each method's resamples seeded by
    (seed, its name), whatever the other methods). Returns {"curves": {method: {thresholds,
    precision, recall}}, "rows": [{method, <stat>, <stat>_lo, <stat>_hi, ...}]}."""
    t = np.linspace(0.0, 1.0, 101) if thresholds is None else np.asarray(thresholds, float)
    names = list(dict.fromkeys(r["method"] for r in records))
    if reference not in names:
        raise ValueError(f"reference {reference!r} not among the methods {names}")
    by_method = {n: [r for r in records if r["method"] == n] for n in names}
    counts = {n: pr_counts(rs, t) for n, rs in by_method.items()}
    curves = {n: pr_curve(rs, t) for n, rs in by_method.items()}
    ref = counts[reference]
    cluster = _cluster_by_pair(records)
    rows = []
    for n in names:
        c = counts[n]
        common = np.intersect1d(c["pair"], ref["pair"])
        ia = np.array([list(c["pair"]).index(p) for p in common], int)      # rows of the common pairs
        ib = np.array([list(ref["pair"]).index(p) for p in common], int)
        row = {"method": n, "pairs": len(common)}
        point = fig4_statistics(*_curve(c, ia), *_curve(ref, ib))
        boots = [fig4_statistics(*_curve(c, ia[k]), *_curve(ref, ib[k]))
                 for k in metrics.bootstrap_indices(len(common), n_boot, stable_seed("fig4", seed, n),
                                                    np.array([cluster[p] for p in common]))]
        for stat, v in point.items():
            lo, hi = metrics.percentile_interval([b[stat] for b in boots])
            row[stat], row[f"{stat}_lo"], row[f"{stat}_hi"] = v, lo, hi
        rows.append(row)
    return {"curves": curves, "rows": rows}


FIG4_STATS = ("max_recall", "recall_gain", "precision@baseline_max_recall", "precision_gain@baseline_max_recall")
