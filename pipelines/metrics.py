"""Metrics as the OIA code computes them (docs/CONTRACTS.md, Metrics), plus uncertainty quality.

Everything here is pure numpy: arrays in, numbers out. The definitions are scikit-learn's
calls, as the OIA code makes them; this module computes the same numbers without importing
scikit-learn (seconds of start-up for every ``train``, ``audit`` and ``evaluate``), and
``tests/test_metrics.py`` checks each against scikit-learn on random and degenerate inputs.

Definitions (threshold 0.5; ``yhat = p > 0.5``):

- **F1 per label**: ``sklearn.metrics.f1_score(y, yhat, average=None, zero_division=0)``.
- **mF1**: the mean of the per-label F1 of a group (4 actions or 21 explanations).
- **F1all**: ``f1_score(y, yhat, average="samples", zero_division=0)`` over all images at once
  (not per batch). An image whose ground truth is empty scores 0 (``zero_division=0``), as in the
  OIA code; ``F1all_nonempty`` is the same over images with at least one positive label.
- **accuracy**: the fraction of (image, label) entries predicted right (label-wise accuracy);
  ``subset_accuracy``: the fraction of images whose whole group vector is right.
- **precision / recall**: sample-averaged like F1all (``average="samples"``, zero_division=0).
- **AUROC of u for errors**: over all (image, label) entries of a group, how well ``u`` (or ``H``)
  ranks wrong predictions above right ones (``roc_auc_score(yhat != y, u)``); NaN when only one
  class is present.
- **ECE**: expected calibration error over the (image, label) entries of a group with 10 equal
  -width bins of the confidence ``max(p, 1 - p)``: ``sum_b n_b / N * |acc_b - conf_b|``.
- **risk-coverage**: entries sorted by increasing ``u``; the risk (error rate) of the most certain
  fraction ``c`` of entries, for every coverage ``c``; AURC is its mean.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, N_LABELS, LabelMap

THRESHOLD = 0.5
ECE_BINS = 10

#: Columns of the paper-style table (HRI '24 Tables 2 and 3), in print order.
PAPER_COLUMNS: tuple[str, ...] = (
    "action_F1_F",
    "action_F1_S",
    "action_F1_L",
    "action_F1_R",
    "action_mF1",
    "action_F1all",
    "action_F1all_nonempty",
    "action_accuracy",
    "action_precision",
    "action_recall",
    "reason_mF1",
    "reason_F1all",
    "reason_F1all_nonempty",
    "reason_accuracy",
    "reason_precision",
    "reason_recall",
    "auroc_u_errors",
    "ece_action",
    "ece_reason",
)

_SHORT = {"action_F1_F": "F", "action_F1_S": "S", "action_F1_L": "L", "action_F1_R": "R"}


def _check(y: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(y)
    p = np.asarray(p, dtype=np.float64)
    if y.shape != p.shape or y.ndim != 2:
        raise ValueError(f"y and p must be (N, L) arrays of one shape, got {y.shape}, {p.shape}")
    return y.astype(np.int8), p


def decide(p: np.ndarray) -> np.ndarray:
    """ŷ = 1 where p > 0.5 (docs/CONTRACTS.md)."""
    return (np.asarray(p) > THRESHOLD).astype(np.int8)


def _divide(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """``num / den`` with 0 where ``den`` is 0 (scikit-learn's ``zero_division=0``)."""
    num = np.asarray(num, dtype=np.float64)
    den = np.asarray(den, dtype=np.float64)
    out = np.zeros(np.broadcast(num, den).shape)
    np.divide(num, den, out=out, where=den != 0)
    return out


def f1_per_label(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """``f1_score(y, yhat, average=None, zero_division=0)``: 2·TP / (|y| + |ŷ|) per column."""
    y, yhat = np.asarray(y, bool), np.asarray(yhat, bool)
    return _divide(2 * (y & yhat).sum(axis=0), y.sum(axis=0) + yhat.sum(axis=0))


def samples_prf(y: np.ndarray, yhat: np.ndarray) -> tuple[float, float, float]:
    """Sample-averaged ``(precision, recall, F1)`` with ``zero_division=0``, as scikit-learn's
    ``*_score(y, yhat, average="samples", zero_division=0)``: an image with no true and no
    predicted label scores 0 on all three."""
    y, yhat = np.asarray(y, bool), np.asarray(yhat, bool)
    tp = (y & yhat).sum(axis=1)
    t, pr = y.sum(axis=1), yhat.sum(axis=1)
    return (float(_divide(tp, pr).mean()), float(_divide(tp, t).mean()),
            float(_divide(2 * tp, t + pr).mean()))


def roc_counts(y: np.ndarray, score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative ``(true positives, false positives)`` when everything scored at or above each
    distinct score is called positive, from the highest score down (ties cut together)."""
    y = np.asarray(y, dtype=bool).ravel()
    s = np.asarray(score, dtype=np.float64).ravel()
    if y.shape != s.shape:
        raise ValueError(f"labels and scores differ in size: {y.size} vs {s.size}")
    if not y.size:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), y.size - 1]  # end of each tied group
    tps = np.cumsum(y, dtype=np.int64)[last]
    return tps, last + 1 - tps


def roc_auc(y: np.ndarray, score: np.ndarray) -> float:
    """Binary AUROC (``roc_auc_score``): the probability that a random positive scores above a
    random negative, ties counting one half; exact (integer counts, one division). NaN when
    only one class is present."""
    if np.isnan(np.asarray(score, dtype=np.float64)).any():
        raise ValueError("scores contain NaN")
    tps, fps = roc_counts(y, score)
    n_pos, n_neg = (int(tps[-1]), int(fps[-1])) if tps.size else (0, 0)
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    pos, neg = np.diff(tps, prepend=0), np.diff(fps, prepend=0)  # per group of tied scores
    twice_u = int((neg * (2 * (tps - pos) + pos)).sum())  # positives above, ties one half
    return twice_u / (2 * n_pos * n_neg)


def roc_points(y: np.ndarray, score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(fpr, tpr)`` of the ROC curve, one point per distinct score from the highest down,
    starting at (0, 0): ``roc_curve``'s points (before it drops collinear ones)."""
    tps, fps = roc_counts(y, score)
    return (np.r_[0.0, fps / max(1, int(fps[-1]) if fps.size else 0)],
            np.r_[0.0, tps / max(1, int(tps[-1]) if tps.size else 0)])


def auroc(errors: np.ndarray, score: np.ndarray) -> float:
    """AUROC of ``score`` for ``errors`` (bool); NaN if only one class is present."""
    e = np.asarray(errors, dtype=bool).ravel()
    if e.size == 0:
        return float("nan")
    return roc_auc(e, score)


def ece(y: np.ndarray, p: np.ndarray, n_bins: int = ECE_BINS) -> float:
    """Expected calibration error of binary probabilities over all entries (see module doc)."""
    y = np.asarray(y).ravel().astype(np.int8)
    p = np.asarray(p, dtype=np.float64).ravel()
    if y.size == 0:
        return float("nan")
    conf = np.maximum(p, 1.0 - p)  # in [0.5, 1]
    correct = (decide(p) == y).astype(np.float64)
    # bins over [0.5, 1]; the top edge belongs to the last bin
    edges = np.linspace(0.5, 1.0, n_bins + 1)
    idx = np.clip(np.searchsorted(edges, conf, side="right") - 1, 0, n_bins - 1)
    total = 0.0
    for b in range(n_bins):
        m = idx == b
        if m.any():
            total += m.sum() / y.size * abs(correct[m].mean() - conf[m].mean())
    return float(total)


def reliability_bins(y: np.ndarray, p: np.ndarray, n_bins: int = ECE_BINS) -> dict[str, np.ndarray]:
    """Per-bin confidence, accuracy and count, for reliability diagrams."""
    y = np.asarray(y).ravel().astype(np.int8)
    p = np.asarray(p, dtype=np.float64).ravel()
    conf = np.maximum(p, 1.0 - p)
    correct = (decide(p) == y).astype(np.float64)
    edges = np.linspace(0.5, 1.0, n_bins + 1)
    idx = np.clip(np.searchsorted(edges, conf, side="right") - 1, 0, n_bins - 1)
    count = np.bincount(idx, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = np.bincount(idx, weights=correct, minlength=n_bins) / count
        cmean = np.bincount(idx, weights=conf, minlength=n_bins) / count
    return {"edges": edges, "confidence": cmean, "accuracy": acc, "count": count}


def risk_coverage(errors: np.ndarray, u: np.ndarray) -> dict[str, np.ndarray | float]:
    """Risk of the most certain fraction of entries for every coverage; AURC is the mean risk."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    s = np.asarray(u, dtype=np.float64).ravel()
    if e.size == 0:
        return {"coverage": np.array([]), "risk": np.array([]), "aurc": float("nan")}
    order = np.argsort(s, kind="stable")
    cum = np.cumsum(e[order])
    n = np.arange(1, e.size + 1)
    risk = cum / n
    return {"coverage": n / e.size, "risk": risk, "aurc": float(risk.mean())}


def _group_metrics(prefix: str, y: np.ndarray, yhat: np.ndarray) -> dict[str, float]:
    out: dict[str, float] = {}
    nonempty = y.any(axis=1)
    precision, recall, f1all = samples_prf(y, yhat)
    out[f"{prefix}_F1all"] = f1all
    out[f"{prefix}_F1all_nonempty"] = (
        samples_prf(y[nonempty], yhat[nonempty])[2] if nonempty.any() else float("nan"))
    out[f"{prefix}_accuracy"] = float((y == yhat).mean())
    out[f"{prefix}_subset_accuracy"] = float((y == yhat).all(axis=1).mean())
    out[f"{prefix}_precision"] = precision
    out[f"{prefix}_recall"] = recall
    return out


def classification_table(
    y: np.ndarray,
    p: np.ndarray,
    u: np.ndarray | None = None,
    entropy: np.ndarray | None = None,
    label_map: LabelMap = DEFAULT_LABEL_MAP,
) -> dict[str, float]:
    """Every metric of docs/CONTRACTS.md (Metrics) for one split.

    Args:
        y: (N, 25) ground truth 0/1 (4 actions then 21 explanations).
        p: (N, 25) predicted probabilities.
        u: (N, 25) per-label vacuity ``2/S`` (EDL); None for a BCE model.
        entropy: (N, 25) data entropy H in bits (optional; gives ``auroc_H_errors``).

    Returns:
        A flat dict: the :data:`PAPER_COLUMNS` plus per-label F1 (``F1_<code>``), subset
        accuracy, AUROC per group, AURC and ``n_images``.
    """
    y, p = _check(y, p)
    if y.shape[1] != N_LABELS:
        raise ValueError(f"expected {N_LABELS} label columns, got {y.shape[1]}")
    yhat = decide(p)
    ya, yr = y[:, :N_ACTIONS], y[:, N_ACTIONS:]
    pa, pr = yhat[:, :N_ACTIONS], yhat[:, N_ACTIONS:]
    f1 = f1_per_label(y, yhat)
    out: dict[str, float] = {"n_images": float(y.shape[0])}
    for code, v in zip(label_map.codes, f1, strict=True):
        out[f"F1_{code}"] = float(v)
    for key, i in zip(("F", "S", "L", "R"), range(N_ACTIONS), strict=True):
        out[f"action_F1_{key}"] = float(f1[i])
    out["action_mF1"] = float(f1[:N_ACTIONS].mean())
    out["reason_mF1"] = float(f1[N_ACTIONS:].mean())
    out.update(_group_metrics("action", ya, pa))
    out.update(_group_metrics("reason", yr, pr))
    out["ece_action"] = ece(ya, p[:, :N_ACTIONS])
    out["ece_reason"] = ece(yr, p[:, N_ACTIONS:])
    errors = yhat != y
    if u is not None:
        u = np.asarray(u, dtype=np.float64)
        out["auroc_u_errors"] = auroc(errors, u)
        out["auroc_u_errors_action"] = auroc(errors[:, :N_ACTIONS], u[:, :N_ACTIONS])
        out["auroc_u_errors_reason"] = auroc(errors[:, N_ACTIONS:], u[:, N_ACTIONS:])
        out["aurc_u"] = risk_coverage(errors, u)["aurc"]  # type: ignore[assignment]
    else:
        out["auroc_u_errors"] = float("nan")
    if entropy is not None:
        out["auroc_H_errors"] = auroc(errors, entropy)
    return out


def format_table(rows: Mapping[str, Mapping[str, float]], columns: tuple[str, ...] = PAPER_COLUMNS,
                 digits: int = 3) -> str:
    """Rows side by side like the paper: one line per run, one column per metric."""
    names = list(rows)
    heads = [_SHORT.get(c, c.replace("action_", "A.").replace("reason_", "R.")) for c in columns]
    w0 = max([len("run"), *map(len, names)])
    widths = [max(len(h), digits + 3) for h in heads]
    lines = ["  ".join(["run".ljust(w0)] + [h.rjust(w) for h, w in zip(heads, widths, strict=True)])]
    for name in names:
        cells = []
        for c, w in zip(columns, widths, strict=True):
            v = rows[name].get(c, float("nan"))
            cells.append(("—" if v is None or np.isnan(v) else f"{v:.{digits}f}").rjust(w))
        lines.append("  ".join([name.ljust(w0), *cells]))
    return "\n".join(lines)
