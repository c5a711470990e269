"""Every figure of the project. Each function takes plain arrays/records and returns a
matplotlib Figure; `save_figure` writes it reproducibly."""
from __future__ import annotations

import sys
from io import BytesIO
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np

from .io import atomic_write_bytes


def save_figure(fig, path: str | Path, dpi: int = 110, display_dpi: int = 72) -> None:
    """Write a PNG with fixed metadata (no software/version stamp), so reruns do not churn,
    atomically (`io.atomic_write_bytes`: an interrupted save leaves the old file); inside a
    notebook kernel also show it inline, as a PNG at `display_dpi` (moderate: an executed
    notebook stays small; the same figure gives the same bytes). Returns nothing, so that a cell
    ending in it shows no path of this machine."""
    atomic_write_bytes(path, _png(fig, dpi))
    if _in_kernel():
        from IPython.display import Image, display

        display(Image(data=_png(fig, display_dpi), format="png"))
    plt.close(fig)


def _png(fig, dpi: int) -> bytes:
    buffer = BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": None})
    return buffer.getvalue()


def _in_kernel() -> bool:
    """True inside a Jupyter kernel (papermill, JupyterLab), not in a terminal IPython or a script."""
    ipython = sys.modules.get("IPython")
    shell = ipython.get_ipython() if ipython is not None else None
    return shell is not None and hasattr(shell, "kernel")


def signal_examples_figure(examples: list[dict], rows: list[tuple[str, str]], error_label: str = "error",
                           error_vmax: float | None = None, column_titles: list[str] | None = None):
    """A grid like the paper's Fig. 3 (NOCS) and appendix Fig. 6 (depth): one column per example,
    one row per (key, title) of `rows`. Each example maps a key to an image: (H,W,3) uint8 or
    float NOCS in [0,1] (NaN = background, shown white), (H,W) bool mask, or (H,W) float map
    (NaN = invalid; key "error" gets a shared colour bar labelled `error_label`)."""
    n_rows, n_cols = len(rows), max(1, len(examples))
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(1.9 * n_cols + 0.8, 1.9 * n_rows), squeeze=False)
    err_img = None
    if error_vmax is None:
        errs = [np.asarray(ex["error"])[np.isfinite(ex["error"])] for ex in examples if ex.get("error") is not None]
        errs = np.concatenate(errs) if errs else np.zeros(0)
        error_vmax = float(np.percentile(errs, 99)) if errs.size else 1.0
    for c, ex in enumerate(examples):
        for r, (key, title) in enumerate(rows):
            ax = axes[r, c]
            ax.set_xticks([]), ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(title, fontsize=9)
            img = ex.get(key)
            if img is None:
                ax.text(0.5, 0.5, "n/a", ha="center", va="center", transform=ax.transAxes, fontsize=8)
                continue
            img = np.asarray(img)
            if img.dtype == bool:
                ax.imshow(img, cmap="gray", vmin=0, vmax=1)
            elif img.ndim == 3:
                shown = img if img.dtype == np.uint8 else np.where(np.isnan(img), 1.0, np.clip(img, 0, 1))
                ax.imshow(shown)
            elif key == "error":
                err_img = ax.imshow(np.ma.masked_invalid(img), cmap="magma", vmin=0, vmax=error_vmax)
            else:  # maps of one column share the range of its ground truth ("gt") when it has one
                ref = np.asarray(ex["gt"]) if ex.get("gt") is not None and np.asarray(ex["gt"]).ndim == 2 else img
                lo, hi = (np.nanmin(ref), np.nanmax(ref)) if np.isfinite(ref).any() else (0, 1)
                ax.imshow(np.ma.masked_invalid(img), cmap="turbo", vmin=lo, vmax=hi)
        if column_titles:
            axes[0, c].set_title(column_titles[c], fontsize=8)
    if err_img is not None:
        fig.colorbar(err_img, ax=axes.ravel().tolist(), shrink=0.9 / n_rows, label=error_label)
    return fig


def gallery_figure(images: dict[str, list]):
    """Rows = categories, columns = instances; images (S,S,3) uint8 (`data.gallery_views`)."""
    cats = list(images)
    n_cols = max(len(v) for v in images.values())
    fig, axes = plt.subplots(len(cats), n_cols, figsize=(1.3 * n_cols + 0.6, 1.3 * len(cats)), squeeze=False)
    for r, cat in enumerate(cats):
        for c in range(n_cols):
            ax = axes[r, c]
            ax.set_xticks([]), ax.set_yticks([])
            for side in ax.spines.values():
                side.set_visible(False)
            if c < len(images[cat]):
                ax.imshow(images[cat][c])
            if c == 0:
                ax.set_ylabel(cat, fontsize=8)
            if r == 0:
                ax.set_title(f"#{c}", fontsize=8)
    return fig


def pair_figure(pair: dict):
    """The two views of a pair (rows): rgb, depth (m), mask, NOCS as RGB (white = background)."""
    fig, axes = plt.subplots(2, 4, figsize=(9.5, 5.0), squeeze=False)
    depths = [pair[f"depth{i}"][pair[f"mask{i}"]] for i in (0, 1)]
    lo = min(float(d.min()) for d in depths if d.size)
    hi = max(float(d.max()) for d in depths if d.size)
    for i in (0, 1):
        depth = np.where(pair[f"mask{i}"], pair[f"depth{i}"], np.nan)
        nocs = np.where(np.isnan(pair[f"nocs{i}"]), 1.0, pair[f"nocs{i}"])
        panels = [(pair[f"rgb{i}"], {}, "rgb"), (np.ma.masked_invalid(depth), dict(cmap="turbo", vmin=lo, vmax=hi), "depth"),
                  (pair[f"mask{i}"], dict(cmap="gray", vmin=0, vmax=1), "mask"), (nocs, {}, "NOCS (xyz as rgb)")]
        for c, (img, kw, title) in enumerate(panels):
            ax = axes[i, c]
            im = ax.imshow(img, **kw)
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(f"view {i}: {title}", fontsize=8)
            if title == "depth":
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, label="m")
    fig.suptitle(f"{pair['category']} #{pair['instance']}: optical axes {pair['angle']:.1f} deg apart", fontsize=9)
    return fig


def angle_histogram(angles: dict[str, "np.ndarray"], bands: dict[str, tuple[float, float]] | None = None):
    """Histogram (degrees) of the optical-axis angle of each labelled set of pairs; dashed lines
    mark each set's requested band."""
    fig, ax = plt.subplots(figsize=(5.0, 3.0))
    bins = np.arange(0, 181, 5)
    for label, a in angles.items():
        ax.hist(np.asarray(a), bins=bins, alpha=0.6, label=f"{label} (n={len(a)})")
    for k, (label, (lo, hi)) in enumerate((bands or {}).items()):
        colour = f"C{k}"
        ax.axvline(lo, color=colour, ls="--", lw=1)
        ax.axvline(hi, color=colour, ls="--", lw=1)
    ax.set_xlabel("angle between optical axes (deg)")
    ax.set_ylabel("pairs")
    ax.set_xlim(0, 180)
    ax.legend(fontsize=8)
    return fig


def training_curves_figure(histories: dict[str, dict], smooth: int = 10):
    """Matcher training curves (`lfm3d.train` history per model name, or a log of window means):
    training loss (moving average over `smooth` steps), validation loss (a star at the history's
    `selected_step`, where it names one: the step whose weights the model kept), validation match
    precision and recall."""
    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.2))
    for k, (name, history) in enumerate(histories.items()):
        colour = f"C{k % 10}"
        train = history.get("train", [])
        if train:
            steps = np.array([r["step"] for r in train])
            loss = np.array([r["loss"] for r in train])
            spacing = max(1, int(np.median(np.diff(steps)))) if len(steps) > 1 else 1   # logs of window means
            width = max(1, min(smooth // spacing, len(loss)))
            axes[0].plot(steps[width - 1:], np.convolve(loss, np.ones(width) / width, "valid"), color=colour, label=name)
        val = history.get("val", [])
        if val:
            steps = [r["step"] for r in val]
            axes[1].plot(steps, [r["loss"] for r in val], "o-", ms=3, color=colour, label=name)
            kept = [r for r in val if "selected_step" in history and r["step"] == history["selected_step"]]
            if kept:
                axes[1].plot(kept[0]["step"], kept[0]["loss"], "*", ms=10, color=colour)
            axes[2].plot(steps, [r["recall"] for r in val], "o-", ms=3, color=colour, label=f"{name} recall")
            axes[2].plot(steps, [r["precision"] for r in val], "s--", ms=3, color=colour, alpha=0.6)
    for ax, title in zip(axes, ("training loss", "validation loss", "validation recall (-), precision (--)")):
        ax.set_xlabel("step")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7)
    return fig


def pr_curves_figure(curves_by_split: dict[str, dict[str, dict]]):
    """Match precision vs recall (paper Fig. 4), one panel per split: curves_by_split[split][method]
    = {precision (T,), recall (T,)} as from `lfm3d.statistics.pr_summary`."""
    fig, axes = plt.subplots(1, len(curves_by_split), figsize=(5.0 * len(curves_by_split), 4.0), squeeze=False)
    for ax, (split, curves) in zip(axes[0], curves_by_split.items()):
        for k, (name, c) in enumerate(curves.items()):
            ok = np.isfinite(c["precision"]) & np.isfinite(c["recall"])
            ax.plot(100 * c["recall"][ok], 100 * c["precision"][ok], color=f"C{k % 10}", label=name)
        ax.set_xlabel("recall (%)"), ax.set_ylabel("precision (%)")
        ax.set_xlim(0, None), ax.set_ylim(0, 100)
        ax.set_title(split, fontsize=9)
        ax.legend(fontsize=7)
    return fig


def matches_figure(pair: dict, panels: list[dict], max_lines: int = 150, seed: int = 0):
    """Matches drawn on the two views side by side, one row per method (Figs. 1 and 5): panels
    from `lfm3d.experiments.tables.qualitative_matches` ({method, keypoints0, keypoints1, matches0, correct,
    rot_err}). Correct matches green, wrong red; random colours where `correct` is None."""
    h0, w0 = pair["rgb0"].shape[:2]
    h1, w1 = pair["rgb1"].shape[:2]
    canvas = np.full((max(h0, h1), w0 + w1, 3), 255, np.uint8)
    canvas[:h0, :w0], canvas[:h1, w0:] = pair["rgb0"], pair["rgb1"]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.0, 3.4 * len(panels)), squeeze=False)
    rng = np.random.default_rng(seed)
    for ax, p in zip(axes[:, 0], panels):
        ax.imshow(canvas)
        idx = np.flatnonzero(p["matches0"] >= 0)
        if len(idx) > max_lines:
            idx = np.sort(rng.choice(idx, max_lines, replace=False))
        for i in idx:
            (x0, y0), (x1, y1) = p["keypoints0"][i], p["keypoints1"][p["matches0"][i]]
            colour = rng.random(3) if p["correct"] is None else ("limegreen" if p["correct"][i] else "red")
            ax.plot([x0, x1 + w0], [y0, y1], "-", color=colour, lw=0.7)
        n = int((p["matches0"] >= 0).sum())
        text = f"{p['method']}: {n} matches"
        if p["correct"] is not None:
            text += f", {int(p['correct'].sum())} correct"
        ax.set_title(text + f", rotation error {p['rot_err']:.1f}°", fontsize=8)
        ax.set_xticks([]), ax.set_yticks([])
    return fig


def noise_curve_figure(rows: list[dict], columns: tuple[str, ...] = ("Acc@10", "precision"),
                       baseline: dict | None = None):
    """LFM-3D accuracy / match precision against the NOCS error of its signal (cm): noisy-oracle
    rows (finite `sigma`) as a curve with intervals, the estimated NOCS (NaN sigma) as markers,
    `baseline` (a `summarize` row, e.g. the 2D model) as a dashed line; one legend below."""
    fig, axes = plt.subplots(1, len(columns), figsize=(4.6 * len(columns), 3.6), squeeze=False)
    curve = sorted((r for r in rows if np.isfinite(r["sigma"])), key=lambda r: r["nocs_cm"])
    est = [r for r in rows if not np.isfinite(r["sigma"])]
    for ax, col in zip(axes[0], columns):
        x = [r["nocs_cm"] for r in curve]
        y = np.array([r[col] for r in curve])
        err = np.array([[r[col] - r[f"{col}_lo"], r[f"{col}_hi"] - r[col]] for r in curve]).T
        ax.errorbar(x, y, yerr=np.nan_to_num(err), fmt="o-", ms=4, capsize=2, label="rendered NOCS + noise")
        for r in curve:
            ax.annotate(f"σ={r['sigma']:g}", (r["nocs_cm"], r[col]), fontsize=6, xytext=(3, 3), textcoords="offset points")
        for i, r in enumerate(est):
            ax.plot([r["nocs_cm"]], [r[col]], "*^"[i % 2], ms=10, color=f"C{3 + i}", label=r["method"])
        if baseline is not None:
            ax.axhline(baseline[col], color="grey", ls="--", lw=1, label=f"{baseline['method']}, no signal")
        ax.set_xlabel("mean NOCS error of the signal (cm)"), ax.set_ylabel(f"{col} (%)")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=7,
               bbox_to_anchor=(0.5, -0.02))
    fig.subplots_adjust(bottom=0.32, wspace=0.25)
    return fig


def angle_band_figure(rows: list[dict], column: str = "Acc@15"):
    """`column` against the angle between the views: one line per method over the band centres
    (`statistics.band_rows`), 95% intervals as error bars, pairs per band on the top axis."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for i, name in enumerate(methods):
        rs = [r for r in rows if r["method"] == name]
        x = np.array([(r["lo_deg"] + r["hi_deg"]) / 2 for r in rs]) + (i - (len(methods) - 1) / 2) * 1.5
        y = np.array([r[column] for r in rs])
        err = np.array([[r[column] - r[f"{column}_lo"], r[f"{column}_hi"] - r[column]] for r in rs]).T
        ax.errorbar(x, y, yerr=np.nan_to_num(err), fmt="o-", ms=4, capsize=2, label=name)
    first = [r for r in rows if r["method"] == methods[0]]
    ax.set_xticks([(r["lo_deg"] + r["hi_deg"]) / 2 for r in first],
                  [f"{r['band']}\n{r['pairs']} pairs" for r in first], fontsize=7)
    ax.set_xlabel("angle between the views"), ax.set_ylabel(f"{column} (%)"), ax.set_ylim(-3, 103)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def photo_matches_figure(image0: np.ndarray, image1: np.ndarray, result: dict, title: str = "",
                         max_lines: int = 300):
    """Matches of `matching.match_images` on two photos, coloured by confidence (viridis, a
    colour bar beside), and below each image the 3D signal the matcher used (NOCS as RGB,
    inverse depth min-max normalized), when it used one."""
    h0, w0 = image0.shape[:2]
    h1, w1 = image1.shape[:2]
    canvas = np.full((max(h0, h1), w0 + w1, 3), 255, np.uint8)
    canvas[:h0, :w0], canvas[:h1, w0:] = image0, image1
    signals = [result.get("signal0"), result.get("signal1")]
    with_signal = signals[0] is not None and signals[1] is not None
    fig = plt.figure(figsize=(8.0, 6.4 if with_signal else 3.6))
    grid = fig.add_gridspec(2 if with_signal else 1, 2, height_ratios=[1, 0.8] if with_signal else [1])
    ax = fig.add_subplot(grid[0, :])
    ax.imshow(canvas)
    matches, confidence = np.asarray(result["matches"]).reshape(-1, 2), np.asarray(result["confidence"])
    order = np.argsort(-confidence)[:max_lines]                   # the most confident drawn
    cmap = plt.get_cmap("viridis")
    for k in order[::-1]:
        i, j = matches[k]
        (x0, y0), (x1, y1) = result["keypoints0"][i], result["keypoints1"][j]
        ax.plot([x0, x1 + w0], [y0, y1], "-", color=cmap(float(np.clip(confidence[k], 0, 1))), lw=0.7)
    mappable = plt.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0, 1))
    fig.colorbar(mappable, ax=ax, fraction=0.03, pad=0.01, label="confidence")
    ax.set_title((title + ": " if title else "") + result.get("message", ""), fontsize=8)
    ax.set_xticks([]), ax.set_yticks([])
    if with_signal:
        for c, sig in enumerate(signals):
            a = fig.add_subplot(grid[1, c])
            if sig.shape[-1] == 3:
                a.imshow(np.nan_to_num(np.clip(sig, 0, 1), nan=1.0))
                a.set_title(f"NOCS used, view {c}", fontsize=8)
            else:
                d = sig[..., 0]
                lo, hi = (np.nanmin(d), np.nanmax(d)) if np.isfinite(d).any() else (0.0, 1.0)
                a.imshow((d - lo) / max(hi - lo, 1e-9), cmap="magma")
                a.set_title(f"inverse depth used (normalized), view {c}", fontsize=8)
            a.set_xticks([]), a.set_yticks([])
    return fig


def validation_curve_figure(curves: dict[str, list[dict]], ylabel: str, baseline: float | None = None,
                            baseline_label: str = "baseline"):
    """Validation error against training steps: `curves` = {label: [{"step", "val_cm"}, ...]}
    (a network's train.json curve), `baseline` a dashed horizontal line."""
    fig, ax = plt.subplots(figsize=(4.6, 3.2))
    for label, curve in curves.items():
        ax.plot([c["step"] for c in curve], [c["val_cm"] for c in curve], "o-", ms=3, label=label)
    if baseline is not None:
        ax.axhline(baseline, color="grey", ls="--", lw=1, label=baseline_label)
    ax.set_xlabel("training steps"), ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7)
    return fig
