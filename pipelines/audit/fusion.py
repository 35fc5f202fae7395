"""The fused "review first" score: every kind of evidence the audit holds, in one number per image.

Evidence per image (each an error score, higher = more likely a label is wrong):

- ``label_quality``: the model's view, cleanlab's multilabel label quality on p (self-confidence
  pooled with ``softmin`` at T = 0.1, :data:`bddoia_tools.pipelines.noise_scores.DEFAULT_TEMPERATURE`), as ``1 − quality``
  (:func:`bddoia_tools.pipelines.noise_scores.label_quality_error`);
- ``neighbours``: label disagreement with the :data:`NEIGHBOURS` most similar train images in the
  model's own penultimate features, pooled the same way
  (:func:`bddoia_tools.pipelines.noise_scores.neighbour_disagreement`);
- ``rule_violation``: the annotation breaks a learned ``R_k ⇒ A_j`` rule (1/0);
- ``duplicate_conflict``: the image's duplicate group carries other labels (1/0);
- ``dynamics``: the training run's cartography, ``1 − confidence`` per label (the mean over
  epochs of the probability given to the annotated value) pooled the same way.

The combination is a logistic model, ``P(a label is wrong) = σ(b + Σ_f w_f·x_f)`` with ``x_f`` the
logit of a score (clipped to [1e-4, 1 − 1e-4]) or the 0/1 flag. Its coefficients ship here
(:data:`FUSION_MODELS`, one per set of available evidence: a predictions file has no features,
val and test rows have no training dynamics) and were fitted by ``benchmarks/bench_noise.py
fit-fusion`` on synthetic data with planted errors from tuning seeds that the benchmark never
scores (docs/AUDIT.md). Every image's ``evidence`` line names the evidence that says "wrong" on
its own among the terms that raise its score.

Pure numpy.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from bddoia_tools.pipelines.noise_scores import (
    DEFAULT_TEMPERATURE,
    label_quality_error,
    nearest_neighbours,
    neighbour_disagreement,
    softmax_pool,
)

#: Evidence columns, in the order of the ``evidence`` text.
FEATURES: tuple[str, ...] = ("label_quality", "neighbours", "rule_violation",
                             "duplicate_conflict", "dynamics")
#: Flags (0/1) among them; the others are scores in [0, 1] entered as logits.
FLAGS: frozenset[str] = frozenset({"rule_violation", "duplicate_conflict"})
#: Neighbours per image in the penultimate features (fixed in advance, not tuned).
NEIGHBOURS = 10
_CLIP = 1e-4
#: The evidence line of an image on which no single piece of evidence says "wrong" on its own.
NO_SINGLE_EVIDENCE = "no single evidence above 1/2"


@dataclass(frozen=True)
class FusionModel:
    """A logistic model over some of :data:`FEATURES`: ``σ(intercept + Σ weights[f]·x_f)``."""

    intercept: float
    weights: Mapping[str, float]

    @property
    def features(self) -> frozenset[str]:
        return frozenset(self.weights)


#: The shipped coefficients, one model per set of available evidence: logistic regressions
#: (scikit-learn, L2, C = 1) fitted by ``benchmarks/bench_noise.py fit-fusion`` on the tuning
#: seed 1000 of both noise generators (2,260 train images, 188 with a planted error), which the
#: benchmark never scores (docs/AUDIT.md). The dynamics term is negative beside a larger label
#: quality weight: a label the final model doubts more than it did on average while training.
FUSION_MODELS: tuple[FusionModel, ...] = (
    FusionModel(-3.209, {"label_quality": 1.734, "neighbours": 0.526, "rule_violation": 3.201,
                         "duplicate_conflict": 0.187, "dynamics": -2.063}),
    FusionModel(-3.521, {"label_quality": 0.424, "neighbours": 0.501, "rule_violation": 3.295,
                         "duplicate_conflict": 0.224}),
    FusionModel(-3.032, {"label_quality": 0.991, "rule_violation": 3.170,
                         "duplicate_conflict": 0.212}),
)


@dataclass(frozen=True)
class Evidence:
    """The evidence of one split's images, each ``(N,)``; None where the audit has none."""

    label_quality: np.ndarray
    rule_violation: np.ndarray  # bool
    duplicate_conflict: np.ndarray  # bool
    neighbours: np.ndarray | None = None
    dynamics: np.ndarray | None = None  # NaN for rows the run did not train on

    @property
    def n(self) -> int:
        return len(self.label_quality)

    def column(self, name: str) -> np.ndarray | None:
        return getattr(self, name)


def dynamics_error(confidence: np.ndarray,
                   temperature: float = DEFAULT_TEMPERATURE) -> np.ndarray:
    """``(N,)`` pooled ``1 − confidence`` over labels; NaN where a row was never recorded."""
    c = np.asarray(confidence, dtype=np.float64)
    seen = np.isfinite(c).all(axis=1)  # (N,)
    out = np.full(len(c), np.nan)
    if seen.any():
        out[seen] = softmax_pool(1.0 - c[seen], temperature)
    return out


def gather_evidence(y: np.ndarray, p: np.ndarray, *, rule_violation: np.ndarray,
                    duplicate_conflict: np.ndarray, features: np.ndarray | None = None,
                    ref_features: np.ndarray | None = None, ref_y: np.ndarray | None = None,
                    same_rows: bool = False, dyn_confidence: np.ndarray | None = None,
                    temperature: float = DEFAULT_TEMPERATURE,
                    k: int = NEIGHBOURS) -> Evidence:
    """The evidence of one split from its arrays.

    Args:
        y, p: ``(N, 25)`` annotation and model probability.
        rule_violation, duplicate_conflict: ``(N,)`` bool flags.
        features: ``(N, F)`` penultimate features of the rows, or None (no neighbours' view).
        ref_features, ref_y: the train rows the neighbours are taken from.
        same_rows: ``features`` are the reference rows (train itself).
        dyn_confidence: ``(N, 25)`` cartography confidence (NaN: not recorded), or None.
    """
    lq = label_quality_error(y, p, temperature)
    nb = None
    if (features is not None and ref_features is not None and ref_y is not None and len(y)
            and len(ref_y) > k + int(same_rows)):
        idx = nearest_neighbours(features, ref_features, k, same=same_rows)
        nb = neighbour_disagreement(y, idx, ref_y, temperature)[0]
    dyn = None if dyn_confidence is None else dynamics_error(dyn_confidence, temperature)
    return Evidence(lq, np.asarray(rule_violation, bool), np.asarray(duplicate_conflict, bool),
                    nb, dyn)


def _x(name: str, v: np.ndarray) -> np.ndarray:
    if name in FLAGS:
        return np.asarray(v, dtype=np.float64)
    q = np.clip(np.asarray(v, dtype=np.float64), _CLIP, 1.0 - _CLIP)
    return np.log(q) - np.log1p(-q)


def design(ev: Evidence, names: Sequence[str]) -> np.ndarray:
    """``(N, len(names))`` inputs of a logistic model (logits of scores, flags as 0/1)."""
    return np.stack([_x(f, ev.column(f)) for f in names], axis=1) if ev.n else \
        np.zeros((0, len(names)))


def _available(ev: Evidence) -> np.ndarray:
    """``(N, len(FEATURES))`` bool: which evidence each row has."""
    cols = []
    for f in FEATURES:
        v = ev.column(f)
        cols.append(np.zeros(ev.n, bool) if v is None else np.isfinite(np.asarray(v, float)))
    return np.stack(cols, axis=1)


def choose_model(have: frozenset[str],
                 models: Sequence[FusionModel] = FUSION_MODELS) -> FusionModel:
    """The first model whose features are all available (the last needs only the model's view)."""
    for m in models:
        if m.features <= have:
            return m
    raise ValueError(f"no fusion model uses only {sorted(have)}")


@dataclass(frozen=True)
class Fused:
    """The fused score of one split's images and what raised it."""

    score: np.ndarray  # (N,) P(a label is wrong) under the fusion model
    # (N,) the evidence that says "wrong" on its own (a flag set, or a score above 1/2) among the
    # terms that raise the score, largest term first, e.g. "rule_violation; label_quality 0.930"
    evidence: list[str]
    model: np.ndarray  # (N,) int: index into the models used


def fuse(ev: Evidence, models: Sequence[FusionModel] = FUSION_MODELS) -> Fused:
    """The fused score per image, each row with the model its available evidence allows."""
    avail = _available(ev)
    score = np.zeros(ev.n)
    which = np.zeros(ev.n, dtype=np.int64)
    terms: list[list[tuple[float, str]]] = [[] for _ in range(ev.n)]
    keys = [frozenset(f for f, a in zip(FEATURES, row, strict=True) if a) for row in avail]
    for have in sorted(set(keys), key=sorted):
        rows = np.array([i for i, k_ in enumerate(keys) if k_ == have], dtype=np.int64)
        m = choose_model(have, models)
        names = [f for f in FEATURES if f in m.weights]
        sub = Evidence(*(None if (v := ev.column(f)) is None else np.asarray(v)[rows]
                         for f in ("label_quality", "rule_violation", "duplicate_conflict",
                                   "neighbours", "dynamics")))
        x = design(sub, names)
        w = np.array([m.weights[f] for f in names])
        z = m.intercept + x @ w
        score[rows] = 1.0 / (1.0 + np.exp(-z))
        which[rows] = list(models).index(m)
        for r, i in enumerate(rows):
            for c, f in enumerate(names):
                if w[c] <= 0:
                    continue  # a term that lowers the score never "puts a row there"
                v = float(sub.column(f)[r])
                if (f in FLAGS and v) or (f not in FLAGS and v > 0.5):
                    terms[i].append((float(w[c] * x[r, c]), f if f in FLAGS else f"{f} {v:.3f}"))
    text = ["; ".join(t for _, t in sorted(ts, key=lambda c: -c[0])) or NO_SINGLE_EVIDENCE
            for ts in terms]
    return Fused(score, text, which)


def rule_violation_matrix(y: np.ndarray, rules: Sequence, codes: Sequence[str]) -> np.ndarray:
    """``(N, n_rules)`` bool: the annotation has ``if_code = 1`` and ``then_code = 0``."""
    y = np.asarray(y)
    if not len(rules):
        return np.zeros((len(y), 0), dtype=bool)
    ri = np.array([codes.index(r.if_code) for r in rules])
    rt = np.array([codes.index(r.then_code) for r in rules])
    return (y[:, ri] == 1) & (y[:, rt] == 0)
