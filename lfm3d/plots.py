"""Every figure of the project. Each function takes plain arrays/records and returns a
matplotlib Figure; `save_figure` writes it reproducibly."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """Write a PNG with fixed metadata (no software/version stamp), so reruns do not churn."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    return path


def signal_examples_figure(examples: list[dict], rows: list[tuple[str, str]], error_label: str = "error",
                           error_vmax: float | None = None, column_titles: list[str] | None = None):
    """A grid like the paper's Fig. 3 (NOCS) and appendix Fig. 6 (depth): one column per example,
    one row per (key, title) of `rows`. Each example maps a key to an image: (H,W,3) uint8 or
    float NOCS in [0,1] (NaN = background, shown white), (H,W) bool mask, or (H,W) float map
    (NaN = invalid; key "error" gets a shared colour bar labelled `error_label`)."""
    import numpy as np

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
    import numpy as np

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
    import numpy as np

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
    """Matcher training curves (`lfm3d.train` history per model name): training loss (moving
    average over `smooth` steps), validation loss, validation match precision and recall."""
    import numpy as np

    fig, axes = plt.subplots(1, 3, figsize=(12.0, 3.2))
    for k, (name, history) in enumerate(histories.items()):
        colour = f"C{k % 10}"
        train = history.get("train", [])
        if train:
            steps = np.array([r["step"] for r in train])
            loss = np.array([r["loss"] for r in train])
            width = max(1, min(smooth, len(loss)))
            axes[0].plot(steps[width - 1:], np.convolve(loss, np.ones(width) / width, "valid"), color=colour, label=name)
        val = history.get("val", [])
        if val:
            steps = [r["step"] for r in val]
            axes[1].plot(steps, [r["loss"] for r in val], "o-", ms=3, color=colour, label=name)
            axes[2].plot(steps, [r["recall"] for r in val], "o-", ms=3, color=colour, label=f"{name} recall")
            axes[2].plot(steps, [r["precision"] for r in val], "s--", ms=3, color=colour, alpha=0.6)
    for ax, title in zip(axes, ("training loss", "validation loss", "validation recall (-), precision (--)")):
        ax.set_xlabel("step")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7)
    return fig
