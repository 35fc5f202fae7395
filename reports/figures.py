"""Paper-style figures for the report, drawn with matplotlib's object API on the Agg canvas.

Every function takes plain arrays/DataFrames, draws one figure and writes it as a PNG
atomically (no pyplot state, no GUI backend, no timestamps in the file, so the same input gives
the same bytes). Metrics come from :mod:`bddoia_tools.pipelines.metrics`; nothing is recomputed here.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from bddoia_tools.pipelines.metrics import ece, reliability_bins, risk_coverage, roc_points
from bddoia_tools.tables import write_bytes_atomic

#: One colour per split / run, in a fixed order so a split keeps its colour across figures.
PALETTE: tuple[str, ...] = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                            "#e377c2", "#7f7f7f")
DPI = 110
#: Most vertices drawn per curve: a full-size audit has ~400k (image, label) entries per split, and
#: a 5-inch line cannot show more than about a thousand; metrics are computed on every entry.
MAX_CURVE_POINTS = 2000


def _new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically, without a timestamp (deterministic bytes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    p = Path(path)
    write_bytes_atomic(p, buf.getvalue())
    return p


def curve_points(x: np.ndarray, y: np.ndarray, limit: int = MAX_CURVE_POINTS
                 ) -> tuple[np.ndarray, np.ndarray]:
    """At most ``limit`` vertices of the curve ``(x, y)``, evenly spaced by index, first and
    last kept (a curve with at most ``limit`` points is returned as it is)."""
    x, y = np.asarray(x), np.asarray(y)
    if x.size <= limit:
        return x, y
    idx = np.unique(np.linspace(0, x.size - 1, limit).round().astype(np.int64))
    return x[idx], y[idx]


def _empty_note(ax, text: str = "no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="#777")
    ax.set_xticks([])
    ax.set_yticks([])


def label_distribution_chart(counts: pd.DataFrame, path: str | Path, title: str = "",
                       tick_labels: Sequence[str] | None = None) -> Path:
    """Grouped bars: the fraction of images with each label positive, one bar per split.

    Args:
        counts: index = label codes in index order, columns = splits, values = fraction of the
            split's images with the label set (0..1).
        path: PNG to write.
        title: figure title.
        tick_labels: names under the bars (default the codes of ``counts.index``).
    """
    names = list(tick_labels) if tick_labels is not None else [str(c) for c in counts.index]
    long = max((len(n) for n in names), default=0) > 4
    fig = _new_figure(max(8.0, 0.42 * len(counts) + 2), 3.6 + (0.055 * min(
        max((len(n) for n in names), default=0), 30) if long else 0.0))
    ax = fig.add_subplot()
    if counts.empty:
        _empty_note(ax)
    else:
        n = len(counts.columns)
        width = 0.8 / max(n, 1)
        x = np.arange(len(counts))
        for i, split in enumerate(counts.columns):
            ax.bar(x + (i - (n - 1) / 2) * width, counts[split].to_numpy(dtype=float), width,
                   label=str(split), color=PALETTE[i % len(PALETTE)])
        ax.set_xticks(x, names, rotation=40 if long else 0, ha="right" if long else "center",
                      rotation_mode="anchor", fontsize=7 if long else 8)
        ax.set_ylabel("fraction of images")
        ax.set_ylim(0, min(1.0, float(np.nanmax(counts.to_numpy(dtype=float))) * 1.15 + 0.02))
        ax.legend(fontsize=8, ncols=n, loc="upper right")
        ax.grid(axis="y", alpha=0.3)
    ax.set_title(title or "Positive labels per split")
    return save_figure(fig, path)


def _curve_columns(df: pd.DataFrame) -> list[str]:
    """Per-epoch metric columns worth a curve (not bookkeeping such as lr, timings, flags)."""
    skip = {"epoch", "phase", "step", "lr", "kl_weight", "best"}
    return [c for c in df.columns
            if c not in skip and not c.endswith(("_seconds", "_per_s", "seconds"))
            and pd.api.types.is_numeric_dtype(df[c]) and not pd.api.types.is_bool_dtype(df[c])
            and df[c].notna().any()]


#: Panels of the training-curve figure: (title, predicate on the column name), in order.
_PANELS: tuple[tuple[str, Any], ...] = (
    ("loss", lambda c: "loss" in c),
    ("actions", lambda c: "action" in c),
    ("explanations", lambda c: "reason" in c),
    ("uncertainty / AUC", lambda c: "auc" in c or "auroc" in c or "ece" in c),
)


def _curve_panels(columns: Sequence[str]) -> list[tuple[str, list[str]]]:
    """Group metric columns into panels: loss, actions, explanations, AUC; then the rest."""
    left = list(columns)
    panels = []
    for title, pick in _PANELS:
        cols = [c for c in left if pick(c)]
        left = [c for c in left if c not in cols]
        if cols:
            panels.append((title, cols))
    if left:
        panels.append(("other", left))
    return panels


def training_curves(runs: Mapping[str, pd.DataFrame], path: str | Path,
                    max_panels: int = 5) -> Path:
    """Per-epoch curves of each run (loss panel first, then up to ``max_panels - 1`` metrics).

    Args:
        runs: run name -> per-epoch table with an ``epoch`` column and numeric metric columns
            (``RUN/metrics.parquet``).
        path: PNG to write.
        max_panels: most panels to draw.
    """
    columns: list[str] = []
    for df in runs.values():
        for c in _curve_columns(df):
            if c not in columns:
                columns.append(c)
    panels = _curve_panels(columns)[:max_panels]
    n = max(len(panels), 1)
    fig = _new_figure(max(6.0, 3.0 * n), 3.4)
    axes = fig.subplots(1, n, squeeze=False)[0]
    if not panels:
        _empty_note(axes[0], "no per-epoch metrics")
    styles = {"train": "-", "val": "--"}
    for ax, (title, cols) in zip(axes, panels, strict=False):
        for ri, (name, df) in enumerate(runs.items()):
            epoch = df["epoch"].to_numpy() if "epoch" in df else np.arange(len(df))
            for ci, c in enumerate(cols):
                if c not in df or not df[c].notna().any():
                    continue
                ls = styles.get(c.split("_", 1)[0], "-")
                markers = "os^vD"
                ax.plot(epoch, df[c].to_numpy(dtype=float), ls, marker=markers[ci % 5], ms=3,
                        color=PALETTE[ri % len(PALETTE)], label=f"{name}: {c}")
        ax.set_title(title)
        ax.set_xlabel("epoch")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5)
    return save_figure(fig, path)


def reliability_diagrams(groups: Mapping[str, tuple[np.ndarray, np.ndarray]],
                         path: str | Path) -> tuple[Path, dict[str, float]]:
    """One reliability diagram per label group, with its ECE in the title.

    Args:
        groups: group name -> ``(y, p)`` arrays over that group's (image, label) entries.
        path: PNG to write.

    Returns:
        The PNG path and the ECE per group (from :func:`bddoia_tools.pipelines.metrics.ece`).
    """
    names = list(groups)
    n = max(len(names), 1)
    cols = min(n, 5)
    rows = int(np.ceil(n / cols))
    fig = _new_figure(2.9 * cols, 2.9 * rows)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    eces: dict[str, float] = {}
    if not names:
        _empty_note(axes[0])
    for ax, name in zip(axes, names, strict=False):
        y, p = groups[name]
        bins = reliability_bins(y, p)
        eces[name] = ece(y, p)
        edges = bins["edges"]
        centers = (edges[:-1] + edges[1:]) / 2
        acc = np.nan_to_num(bins["accuracy"], nan=0.0)
        ax.bar(centers, acc, width=edges[1] - edges[0], edgecolor="#333", color="#4c72b0",
               alpha=0.85, label="accuracy")
        ax.plot([0.5, 1.0], [0.5, 1.0], "--", color="#c44e52", label="perfect")
        ax.set_xlim(0.5, 1.0)
        ax.set_ylim(0.0, 1.0)
        ax.set_title(f"{name}: ECE {eces[name]:.3f}", fontsize=10)
        ax.set_xlabel("confidence max(p, 1-p)", fontsize=8)
        ax.set_ylabel("accuracy", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    if names:
        axes[0].legend(fontsize=7, loc="upper left")
    return save_figure(fig, path), eces


def uncertainty_histograms(values: Mapping[str, Mapping[str, np.ndarray]],
                           path: str | Path, bins: int = 30) -> Path:
    """Histograms of u (vacuity) and H (data entropy, bits) per split, as densities.

    Args:
        values: split -> {"u": array, "entropy": array} over the split's (image, label) entries.
        path: PNG to write.
        bins: histogram bins over [0, 1].
    """
    fig = _new_figure(9.0, 3.3)
    axes = fig.subplots(1, 2, squeeze=False)[0]
    edges = np.linspace(0.0, 1.0, bins + 1)
    for ax, key, title in ((axes[0], "u", "vacuity u = 2/S"),
                           (axes[1], "entropy", "data uncertainty H (bits)")):
        drawn = False
        for i, (split, vals) in enumerate(values.items()):
            v = np.asarray(vals.get(key, []), dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                ax.hist(v, bins=edges, density=True, histtype="step", lw=1.6,
                        color=PALETTE[i % len(PALETTE)], label=f"{split} (n={v.size})")
                drawn = True
        if drawn:
            ax.legend(fontsize=8)
            ax.set_ylabel("density")
            ax.grid(alpha=0.3)
        else:
            _empty_note(ax)
        ax.set_title(title)
        ax.set_xlabel(key)
    return save_figure(fig, path)


def risk_coverage_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
                         path: str | Path, title: str = "Risk–coverage of u"
                         ) -> tuple[Path, dict[str, float]]:
    """Risk–coverage of ``u``: the error rate of the most certain fraction of entries.

    Args:
        curves: name -> ``(errors, u)`` arrays over (image, label) entries.
        path: PNG to write.

    Returns:
        The PNG path and AURC per curve (from :func:`bddoia_tools.pipelines.metrics.risk_coverage`).
    """
    fig = _new_figure(5.2, 3.6)
    ax = fig.add_subplot()
    aurc: dict[str, float] = {}
    for i, (name, (errors, u)) in enumerate(curves.items()):
        rc = risk_coverage(errors, u)
        aurc[name] = float(rc["aurc"])
        if len(rc["coverage"]):
            ax.plot(*curve_points(rc["coverage"], rc["risk"]), color=PALETTE[i % len(PALETTE)],
                    lw=1.6, label=f"{name} (AURC {aurc[name]:.3f})")
    if aurc:
        ax.legend(fontsize=8)
        ax.set_xlim(0, 1)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    else:
        _empty_note(ax)
    ax.set_xlabel("coverage (most certain first)")
    ax.set_ylabel("risk (error rate)")
    ax.set_title(title)
    return save_figure(fig, path), aurc


def error_roc_curves(curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
                     path: str | Path, title: str = "ROC of u for errors") -> Path:
    """ROC curves of an uncertainty score for telling wrong predictions from right ones.

    Args:
        curves: name (with its AUROC, e.g. ``"actions (0.81)"``) -> ``(errors, score)``.
        path: PNG to write.
    """
    fig = _new_figure(5.2, 3.6)
    ax = fig.add_subplot()
    drawn = False
    for i, (name, (errors, score)) in enumerate(curves.items()):
        e = np.asarray(errors, dtype=bool).ravel()
        if e.all() or not e.any():
            continue
        fpr, tpr = roc_points(e, score)
        ax.plot(*curve_points(fpr, tpr), color=PALETTE[i % len(PALETTE)], lw=1.6, label=name)
        drawn = True
    if drawn:
        ax.plot([0, 1], [0, 1], ":", color="#777")
        ax.legend(fontsize=8, loc="lower right")
        ax.grid(alpha=0.3)
    else:
        _empty_note(ax, "no errors (or no right predictions)")
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.set_title(title)
    return save_figure(fig, path)
