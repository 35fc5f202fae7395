"""The audit after phase 1 (DESIGN.md §4, §5, §7): per-image uncertainty and what to do about it.

From a model's Beta evidence per (image, label) the audit computes u = 2/S, the data entropy H and
its split into E[H] and mutual information (:mod:`pipelines.uncertainty`), then turns them into
the three things a researcher acts on:

- **reweighting** for phase 2 (``bddoia train --phase 2 --reweight``): wrong images and right
  images with high u are weighted up, images with very high data entropy down; weights have mean
  1 over the train rows and are clipped; ``rule`` says which rule set each weight;
- **augmentation candidates** (``--augment``): for each uncertain train image, the variant of a
  small grid of label-preserving transforms on which the model is most uncertain;
- **ambiguity**: a ranked list of annotations to look at (confident disagreement with the label,
  ambiguous scenes, duplicate groups with conflicting labels, learned-rule violations).

Image-level scores. ``scope`` (default ``"actions"``) names the labels that score an image:
``u_score`` / ``h_score`` are the mean u / H over them and an image is ``wrong`` when any of them
is predicted wrong (ŷ = p > 0.5). ``uncertain = u_score >= u_threshold`` and
``high_entropy = h_score >= h_threshold``. Thresholds are chosen on the validation split:
u by Youden's J (the ``u_score`` cut that maximises TPR − FPR for telling wrong from right
validation images), H as an upper quantile of the validation ``h_score``; both can be overridden.

Everything above is pure (arrays in, Arrow tables out) and is what phase 2's ``--audit-every``
calls through :func:`recompute_tables`. :func:`run_audit` is the I/O edge: it reads the splits,
manifest and clean report, runs the model (``pipelines.predict``, imported lazily), and writes
each table as ``OUT/<table>/part-<i>-of-<n>.parquet`` (``--shard i/n``; ``part-0-of-1`` when not
sharded) plus ``OUT/audit.duckdb`` (:mod:`reports.db`).
"""

from __future__ import annotations

import json
import math
import re
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from bddoia_tools.errors import CheckpointError, ConfigError, ManifestError, OutputExistsError
from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, N_LABELS, LabelMap
from bddoia_tools.schema import AUDIT_TABLES, SPLITS, Issue
from bddoia_tools.sharding import parse_shard, shard_mask, shard_of  # noqa: F401 (re-exported)
from bddoia_tools.tables import hash_files, provenance, read_table, write_json_atomic, write_parquet
from pipelines.uncertainty import EvidentialScores, evidential_scores

# ----------------------------------------------------------------------------- names and schemas

TABLES: tuple[str, ...] = AUDIT_TABLES

SCOPES: dict[str, tuple[int, ...]] = {
    "actions": tuple(range(N_ACTIONS)),
    "reasons": tuple(range(N_ACTIONS, N_LABELS)),
    "all": tuple(range(N_LABELS)),
}

# Ambiguity kinds, in the order used to break score ties.
KIND_CONFIDENT_DISAGREEMENT = "confident_disagreement"
KIND_HIGH_DATA_UNCERTAINTY = "high_data_uncertainty"
KIND_DUPLICATE_LABEL_CONFLICT = "duplicate_label_conflict"
KIND_RULE_VIOLATION = "rule_violation"
AMBIGUITY_KINDS: tuple[str, ...] = (
    KIND_CONFIDENT_DISAGREEMENT,
    KIND_HIGH_DATA_UNCERTAINTY,
    KIND_DUPLICATE_LABEL_CONFLICT,
    KIND_RULE_VIOLATION,
)

# Reweighting rules, in order of precedence (the first that applies sets the weight).
RULE_HIGH_ENTROPY = "high_entropy_down"
RULE_WRONG = "wrong_up"
RULE_UNCERTAIN_RIGHT = "uncertain_right_up"
RULE_DEFAULT = "default"
REWEIGHT_RULES: tuple[str, ...] = (RULE_HIGH_ENTROPY, RULE_WRONG, RULE_UNCERTAIN_RIGHT, RULE_DEFAULT)

_STR = pa.string()
_F64 = pa.float64()

LABEL_SCORES_SCHEMA = pa.schema(
    [
        ("split", _STR),
        ("file_name", _STR),
        ("label", _STR),
        ("label_group", _STR),
        ("y", pa.int8()),
        ("alpha", _F64),
        ("beta", _F64),
        ("S", _F64),
        ("p", _F64),
        ("u", _F64),
        ("entropy", _F64),
        ("expected_entropy", _F64),
        ("mutual_info", _F64),
        ("y_hat", pa.int8()),
        ("correct", pa.bool_()),
    ]
)

_AGG_COLUMNS: tuple[str, ...] = tuple(
    f"{metric}_{how}{suffix}"
    for metric in ("u", "entropy")
    for suffix in ("", "_actions", "_reasons")
    for how in ("mean", "max")
)

IMAGE_SCORES_SCHEMA = pa.schema(
    [
        ("split", _STR),
        ("file_name", _STR),
        ("n_errors", pa.int16()),
        ("n_action_errors", pa.int16()),
        ("n_reason_errors", pa.int16()),
        *[(c, _F64) for c in _AGG_COLUMNS],
        ("expected_entropy_mean", _F64),
        ("mutual_info_mean", _F64),
        ("u_score", _F64),
        ("h_score", _F64),
        ("wrong", pa.bool_()),
        ("uncertain", pa.bool_()),
        ("high_entropy", pa.bool_()),
        ("confident_disagreement", pa.bool_()),
        ("ambiguous_scene", pa.bool_()),
        ("augment", pa.bool_()),
    ]
)

REWEIGHTING_SCHEMA = pa.schema(
    [("split", _STR), ("file_name", _STR), ("weight", pa.float32()), ("rule", _STR)]
)

AUGMENTATION_SCHEMA = pa.schema(
    [
        ("split", _STR),
        ("file_name", _STR),
        ("transform", _STR),
        ("params", _STR),
        ("u_before", _F64),
        ("u_after", _F64),
        ("label_remap", pa.bool_()),
    ]
)

AMBIGUITY_SCHEMA = pa.schema(
    [
        ("rank", pa.int32()),
        ("split", _STR),
        ("file_name", _STR),
        ("kind", _STR),
        ("score", _F64),
        ("labels", pa.list_(_STR)),
        ("detail", _STR),
    ]
)

THRESHOLDS_SCHEMA = pa.schema(
    [
        ("name", _STR),
        ("value", _F64),
        ("method", _STR),
        ("score_column", _STR),
        ("scope", _STR),
        ("fit_split", _STR),
        ("n_images", pa.int32()),
        ("n_positive", pa.int32()),
        ("criterion_value", _F64),
        ("detail", _STR),
    ]
)

SCHEMAS: dict[str, pa.Schema] = {
    "label_scores": LABEL_SCORES_SCHEMA,
    "image_scores": IMAGE_SCORES_SCHEMA,
    "reweighting": REWEIGHTING_SCHEMA,
    "augmentation_candidates": AUGMENTATION_SCHEMA,
    "ambiguity": AMBIGUITY_SCHEMA,
    "thresholds": THRESHOLDS_SCHEMA,
}


# ----------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class Variant:
    """One label-preserving transform of the augmentation grid.

    ``transform``/``params`` are passed to ``pipelines.data.apply_transform``; ``label_remap`` is
    True for the horizontal flip, whose labels are remapped left↔right (DESIGN §7).
    """

    transform: str
    params: Mapping[str, Any] = field(default_factory=dict)
    label_remap: bool = False

    @property
    def params_json(self) -> str:
        return json.dumps(dict(self.params), sort_keys=True)


#: The default search grid (parameters as ``pipelines.data.apply_transform`` takes them): the
#: ends of the phase-1 AG ranges (``pipelines.data.AG_RANGES``: mild enough that a red light stays
#: red), fixed-seed noise so the search is deterministic, and the flip with the label remap.
DEFAULT_GRID: tuple[Variant, ...] = (
    Variant("brightness", {"delta": -0.12}),
    Variant("brightness", {"delta": 0.12}),
    Variant("contrast", {"factor": 0.8}),
    Variant("contrast", {"factor": 1.2}),
    Variant("colour", {"factor": 0.8}),
    Variant("colour", {"factor": 1.2}),
    Variant("noise", {"sigma": 0.03, "seed": 0}),
    Variant("hflip", {}, label_remap=True),
)


@dataclass(frozen=True)
class AuditRules:
    """How scores become thresholds, weights, candidates and the ambiguity list (pure part)."""

    scope: str = "actions"  # labels that score an image (u_score, h_score, wrong); see SCOPES
    u_threshold: float | None = None  # None: Youden's J on validation u_score
    h_threshold: float | None = None  # None: the h_quantile of validation h_score
    h_quantile: float = 0.9  # "very high" data entropy = the top 10% of validation images
    fallback_u_quantile: float = 0.8  # u cut when validation has only right (or only wrong) images
    weight_wrong: float = 2.0  # raw weight of a wrongly predicted image (before normalising)
    weight_uncertain_right: float = 1.5  # raw weight of a right image with u_score >= u_threshold
    weight_high_entropy: float = 0.5  # raw weight of an image with h_score >= h_threshold
    weight_min: float = 0.1  # clip range of the normalised weights
    weight_max: float = 10.0
    augment_max: int | None = None  # most uncertain train images searched (None: all uncertain)
    grid: tuple[Variant, ...] = DEFAULT_GRID

    def validate(self) -> None:
        """Raise :class:`ConfigError` for values that cannot work."""
        if self.scope not in SCOPES:
            raise ConfigError(f"scope {self.scope!r} is not one of {sorted(SCOPES)}")
        for name in ("u_threshold", "h_threshold"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"--{name.replace('_', '-')} must be a finite number >= 0")
        for name in ("h_quantile", "fallback_u_quantile"):
            if not 0.0 < getattr(self, name) < 1.0:
                raise ConfigError(f"{name} must be between 0 and 1 (exclusive)")
        for name in ("weight_wrong", "weight_uncertain_right", "weight_high_entropy"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0")
        if not 0 < self.weight_min <= 1.0 <= self.weight_max:
            raise ConfigError("weights are clipped to [weight_min, weight_max] with min <= 1 <= max")
        if self.augment_max is not None and self.augment_max < 0:
            raise ConfigError("--augment-max must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["grid"] = [
            {"transform": v.transform, "params": dict(v.params), "label_remap": v.label_remap}
            for v in self.grid
        ]
        return d


# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class ScoredSplit:
    """Evidence and scores of one split (or shard of it), rows in the split table's order."""

    split: str
    file_name: np.ndarray  # (N,) object array of str
    y: np.ndarray  # (N, 25) int8 annotation
    alpha: np.ndarray  # (N, 25) float64
    beta: np.ndarray  # (N, 25) float64
    scores: EvidentialScores

    @property
    def n(self) -> int:
        return len(self.file_name)

    @property
    def y_hat(self) -> np.ndarray:
        return (self.scores.p > 0.5).astype(np.int8)  # DESIGN §5: ŷ = 1 where p > 0.5

    @property
    def wrong_labels(self) -> np.ndarray:
        return self.y_hat != self.y  # (N, 25) bool


def score_split(
    split: str,
    file_names: Sequence[str],
    y: np.ndarray,
    alpha: np.ndarray,
    beta: np.ndarray,
) -> ScoredSplit:
    """Check shapes and compute the per-label scores of one split.

    Raises:
        CheckpointError: evidence of the wrong shape or range (the model produced it).
        ManifestError: labels that are not 0/1 or do not match the file names.
    """
    names = np.asarray(list(file_names), dtype=object)
    y = np.asarray(y)
    n = len(names)
    if y.shape != (n, N_LABELS):
        raise ManifestError(
            f"{split}: expected labels of shape ({n}, {N_LABELS}), got {y.shape}"
        )
    if y.size and not np.isin(y, (0, 1)).all():
        raise ManifestError(f"{split}: labels must be 0/1")
    alpha = np.asarray(alpha, dtype=np.float64)
    beta = np.asarray(beta, dtype=np.float64)
    if alpha.shape != (n, N_LABELS):
        raise CheckpointError(
            f"{split}: the model gave evidence of shape {alpha.shape}, expected ({n}, {N_LABELS})"
        )
    try:
        scores = evidential_scores(alpha, beta)
    except ValueError as exc:
        raise CheckpointError(f"{split}: unusable model evidence: {exc}") from exc
    return ScoredSplit(split, names, y.astype(np.int8), alpha, beta, scores)


def image_scores(s: ScoredSplit, scope: str) -> dict[str, np.ndarray]:
    """Per-image aggregates (columns of ``image_scores`` without the threshold flags)."""
    sc = s.scores
    wrong = s.wrong_labels
    out: dict[str, np.ndarray] = {
        "n_errors": wrong.sum(axis=1).astype(np.int16),
        "n_action_errors": wrong[:, :N_ACTIONS].sum(axis=1).astype(np.int16),
        "n_reason_errors": wrong[:, N_ACTIONS:].sum(axis=1).astype(np.int16),
    }
    parts = {"": slice(None), "_actions": slice(0, N_ACTIONS), "_reasons": slice(N_ACTIONS, None)}
    empty = s.n == 0
    for metric, arr in (("u", sc.u), ("entropy", sc.entropy)):
        for suffix, sl in parts.items():
            sub = arr[:, sl]
            out[f"{metric}_mean{suffix}"] = sub.mean(axis=1) if not empty else np.zeros(0)
            out[f"{metric}_max{suffix}"] = sub.max(axis=1) if not empty else np.zeros(0)
    idx = list(SCOPES[scope])
    if empty:
        zeros = np.zeros(0)
        out.update(expected_entropy_mean=zeros, mutual_info_mean=zeros, u_score=zeros,
                   h_score=zeros, wrong=np.zeros(0, dtype=bool))
        return out
    out["expected_entropy_mean"] = sc.expected_entropy.mean(axis=1)
    out["mutual_info_mean"] = sc.mutual_info.mean(axis=1)
    out["u_score"] = sc.u[:, idx].mean(axis=1)
    out["h_score"] = sc.entropy[:, idx].mean(axis=1)
    out["wrong"] = wrong[:, idx].any(axis=1)
    return out


def disagreement_scores(s: ScoredSplit) -> tuple[np.ndarray, np.ndarray]:
    """Per-label and per-image confident-disagreement scores.

    A label disagrees confidently when the model is far from the annotation *and* has evidence:
    ``d = |y − p| · (1 − u)`` (in [0, 1)); an image scores the max over its 25 labels. Unlike a
    score from ``p`` alone, a large ``|y − p|`` on a label the model has little evidence about
    (high u, an ambiguous or unfamiliar scene) is discounted.

    Returns:
        ``(d, image_score)`` of shapes ``(N, 25)`` and ``(N,)``.
    """
    d = np.abs(s.y - s.scores.p) * (1.0 - s.scores.u)
    return d, (d.max(axis=1) if s.n else np.zeros(0))


# ----------------------------------------------------------------------------- thresholds


@dataclass(frozen=True)
class Threshold:
    """A chosen threshold and how it was chosen (one row of the ``thresholds`` table)."""

    name: str
    value: float
    method: str  # youden_j | quantile | fallback_quantile | override
    score_column: str
    scope: str
    fit_split: str
    n_images: int
    n_positive: int
    criterion_value: float
    detail: str


def youden_threshold(score: np.ndarray, positive: np.ndarray) -> tuple[float, float]:
    """The cut ``t`` maximising Youden's J = TPR − FPR for the rule ``score >= t``.

    Candidates are the distinct values of ``score``; among equal J the highest ``t`` wins (flag
    fewer images).

    Args:
        score: ``(N,)`` scores (higher = more likely positive).
        positive: ``(N,)`` bool, the class to detect (a wrong prediction).

    Returns:
        ``(t, J)``.

    Raises:
        ValueError: ``positive`` is all True or all False.
    """
    score = np.asarray(score, dtype=np.float64)
    positive = np.asarray(positive, dtype=bool)
    n_pos = int(positive.sum())
    n_neg = int(len(positive) - n_pos)
    if n_pos == 0 or n_neg == 0:
        raise ValueError("Youden's J needs both positive and negative examples")
    order = np.argsort(-score, kind="stable")
    s_sorted = score[order]
    tp = np.cumsum(positive[order])
    fp = np.cumsum(~positive[order])
    # last index of each run of equal scores: the cut "score >= s" flags everything up to it
    last = np.r_[np.nonzero(np.diff(s_sorted))[0], len(s_sorted) - 1]
    j = tp[last] / n_pos - fp[last] / n_neg
    best = int(np.argmax(j))  # first max = highest threshold among ties
    return float(s_sorted[last[best]]), float(j[best])


def choose_thresholds(
    val: dict[str, np.ndarray] | None, rules: AuditRules, fit_split: str = "val"
) -> tuple[Threshold, Threshold]:
    """The u and H thresholds (DESIGN §7: chosen on validation), or the overrides.

    Args:
        val: ``image_scores`` of the validation split (needs ``u_score``, ``h_score``, ``wrong``);
            may be None only when both thresholds are overridden.
        rules: the audit rules.
        fit_split: the split ``val`` came from (recorded).

    Raises:
        ConfigError: no validation images and a threshold to choose.
    """
    scope = rules.scope
    n = 0 if val is None else len(val["u_score"])
    n_wrong = 0 if val is None else int(val["wrong"].sum())
    if (rules.u_threshold is None or rules.h_threshold is None) and n == 0:
        raise ConfigError(
            f"thresholds are chosen on the {fit_split} split, which has no images here; audit "
            f"{fit_split} too (--splits) or pass both --u-threshold and --h-threshold"
        )
    if rules.u_threshold is not None:
        u_thr = Threshold("u_threshold", float(rules.u_threshold), "override", "u_score", scope,
                          "", n, n_wrong, float("nan"), "set by --u-threshold")
    elif 0 < n_wrong < n:
        t, j = youden_threshold(val["u_score"], val["wrong"])
        u_thr = Threshold(
            "u_threshold", t, "youden_j", "u_score", scope, fit_split, n, n_wrong, j,
            f"u_score >= t flags an image as uncertain; t maximises Youden's J = TPR - FPR for "
            f"telling the {n_wrong} wrong from the {n - n_wrong} right {fit_split} images "
            f"(J = {j:.4f})",
        )
    else:
        q = rules.fallback_u_quantile
        t = float(np.quantile(val["u_score"], q))
        u_thr = Threshold(
            "u_threshold", t, "fallback_quantile", "u_score", scope, fit_split, n, n_wrong, q,
            f"{fit_split} has {n_wrong} wrong of {n} images, so Youden's J is undefined; "
            f"t is the {q:g} quantile of u_score",
        )
    if rules.h_threshold is not None:
        h_thr = Threshold("h_threshold", float(rules.h_threshold), "override", "h_score", scope,
                          "", n, 0, float("nan"), "set by --h-threshold")
    else:
        q = rules.h_quantile
        t = float(np.quantile(val["h_score"], q))
        n_high = int((val["h_score"] >= t).sum())
        h_thr = Threshold(
            "h_threshold", t, "quantile", "h_score", scope, fit_split, n, n_high, q,
            f"h_score >= t marks very high data entropy; t is the {q:g} quantile (linear) of "
            f"the {n} {fit_split} images' h_score (bits)",
        )
    return u_thr, h_thr


def thresholds_table(thresholds: Sequence[Threshold]) -> pa.Table:
    cols = {f: [getattr(t, f) for t in thresholds] for f in THRESHOLDS_SCHEMA.names}
    return pa.table(cols, schema=THRESHOLDS_SCHEMA)


# ----------------------------------------------------------------------------- reweighting


def normalise_weights(raw: np.ndarray, lo: float, hi: float, iters: int = 100) -> np.ndarray:
    """Scale ``raw`` to mean 1, clipped to ``[lo, hi]``, re-scaling the unclipped ones so the
    mean stays 1 (exact unless clipping makes it impossible). Returns float64."""
    w = np.asarray(raw, dtype=np.float64)
    if w.size == 0:
        return w
    for _ in range(iters):
        w = np.clip(w / w.mean(), lo, hi)
        if abs(w.mean() - 1.0) < 1e-12:
            break
    return w


def reweight(
    wrong: np.ndarray, uncertain: np.ndarray, high_entropy: np.ndarray, rules: AuditRules
) -> tuple[np.ndarray, np.ndarray]:
    """Phase-2 weights (HRI '24 RW) and the rule that set each.

    Precedence: very high data entropy → down (an ambiguous scene is not pushed on), else a
    wrong prediction → up, else right but uncertain → up, else 1. Raw weights are then normalised
    to mean 1 over the given rows (train) and clipped (:func:`normalise_weights`).

    Returns:
        ``(weight float32 (N,), rule object (N,))``.
    """
    wrong, uncertain, high = (np.asarray(a, dtype=bool) for a in (wrong, uncertain, high_entropy))
    rule = np.full(len(wrong), RULE_DEFAULT, dtype=object)
    raw = np.ones(len(wrong))
    sel = uncertain & ~wrong
    rule[sel], raw[sel] = RULE_UNCERTAIN_RIGHT, rules.weight_uncertain_right
    rule[wrong], raw[wrong] = RULE_WRONG, rules.weight_wrong
    rule[high], raw[high] = RULE_HIGH_ENTROPY, rules.weight_high_entropy
    w = normalise_weights(raw, rules.weight_min, rules.weight_max)
    return w.astype(np.float32), rule


def reweighting_table(split: str, file_names: np.ndarray, weight: np.ndarray,
                      rule: np.ndarray) -> pa.Table:
    return pa.table(
        {
            "split": pa.array([split] * len(file_names), _STR),
            "file_name": pa.array(list(file_names), _STR),
            "weight": pa.array(weight, pa.float32()),
            "rule": pa.array(list(rule), _STR),
        },
        schema=REWEIGHTING_SCHEMA,
    )


# ----------------------------------------------------------------------------- augmentation

#: ``scorer(rows, variants) -> (len(rows), len(variants))`` image u_score of each variant.
VariantScorer = Callable[[Sequence[int], Sequence[Variant]], np.ndarray]


def search_augmentations(
    split: str,
    file_names: np.ndarray,
    u_before: np.ndarray,
    rows: Sequence[int],
    scorer: VariantScorer,
    grid: Sequence[Variant] = DEFAULT_GRID,
    batch_size: int = 32,
    progress: Callable | None = None,
) -> pa.Table:
    """Keep, for each selected image, the grid variant with the highest u (HRI '24 AG).

    Args:
        split: the split of the rows (train).
        file_names: ``(N,)`` names of the split.
        u_before: ``(N,)`` the original images' u_score.
        rows: indices into ``file_names`` to search (the uncertain images).
        scorer: runs the model on the variants of a batch of rows.
        grid: the transforms to try; ties keep the earlier variant.
        batch_size: rows per scorer call.
        progress: optional wrapper ``progress(iterable, total=..., desc=...)``.

    Returns:
        The ``augmentation_candidates`` table, rows in the order of ``rows``.
    """
    if not grid:
        raise ConfigError("the augmentation grid is empty")
    rows = list(rows)
    batches = [rows[i : i + batch_size] for i in range(0, len(rows), batch_size)]
    it = progress(batches, total=len(batches), desc="augment") if progress else batches
    best_v: list[int] = []
    best_u: list[float] = []
    for batch in it:
        u = np.asarray(scorer(batch, grid), dtype=np.float64)
        if u.shape != (len(batch), len(grid)):
            raise CheckpointError(f"variant scorer returned shape {u.shape}, expected "
                                  f"({len(batch)}, {len(grid)})")
        k = np.argmax(u, axis=1)  # first max: earlier grid entries win ties
        best_v.extend(int(x) for x in k)
        best_u.extend(float(x) for x in u[np.arange(len(batch)), k])
    return pa.table(
        {
            "split": pa.array([split] * len(rows), _STR),
            "file_name": pa.array([file_names[r] for r in rows], _STR),
            "transform": pa.array([grid[v].transform for v in best_v], _STR),
            "params": pa.array([grid[v].params_json for v in best_v], _STR),
            "u_before": pa.array([float(u_before[r]) for r in rows], _F64),
            "u_after": pa.array(best_u, _F64),
            "label_remap": pa.array([grid[v].label_remap for v in best_v], pa.bool_()),
        },
        schema=AUGMENTATION_SCHEMA,
    )


def augmentation_rows(img: dict[str, np.ndarray], uncertain: np.ndarray,
                      limit: int | None) -> list[int]:
    """Uncertain images, most uncertain first (ties by row), at most ``limit``."""
    idx = np.nonzero(uncertain)[0]
    order = idx[np.lexsort((idx, -img["u_score"][idx]))]
    return [int(i) for i in (order if limit is None else order[:limit])]


# ----------------------------------------------------------------------------- ambiguity


@dataclass(frozen=True)
class Rule:
    """A learned consistency rule ``if_code = 1 ⇒ then_code = 1`` with its confidence."""

    if_code: str
    then_code: str
    confidence: float
    support: int = 0


_RULE_TEXT = re.compile(r"^\s*([AR]\d+)\s*(?:=>|⇒|->|→)\s*([AR]\d+)\s*$")
_CODE = re.compile(r"\b([AR]\d{1,2})\b")


def parse_rules(report: Mapping[str, Any], codes: Sequence[str]) -> list[Rule]:
    """Learned rules from a ``clean_report.json`` (tolerant of the exact layout).

    Accepts, under any top-level key containing ``rule``: a list of objects with an antecedent
    (``if``/``antecedent``/``reason``/``premise``/``lhs``/``from``), a consequent
    (``then``/``consequent``/``action``/``conclusion``/``rhs``/``to``) and a confidence
    (``confidence``/``p``/``conf``/``probability``), or of strings ``"R3 => A1"``; or a mapping
    ``{"R3 => A1": confidence}``. Entries with ``holds: false`` are skipped.
    """
    found: list[Rule] = []
    for key, val in report.items():
        if "rule" not in str(key).lower():
            continue
        items: list[Any]
        if isinstance(val, Mapping):
            inner = next((val[k] for k in ("rules", "table", "items") if k in val), None)
            items = list(inner) if isinstance(inner, list) else [
                {"rule": k, "confidence": v} for k, v in val.items()
                if isinstance(k, str) and _RULE_TEXT.match(k)
            ]
        elif isinstance(val, list):
            items = val
        else:
            continue
        for it in items:
            r = _parse_rule_item(it)
            if r and r.if_code in codes and r.then_code in codes and r.if_code != r.then_code:
                found.append(r)
    uniq = {(r.if_code, r.then_code): r for r in found}
    return [uniq[k] for k in sorted(uniq, key=lambda k: (codes.index(k[0]), codes.index(k[1])))]


def _parse_rule_item(it: Any) -> Rule | None:
    if isinstance(it, str):
        m = _RULE_TEXT.match(it)
        return Rule(m.group(1), m.group(2), 1.0) if m else None
    if not isinstance(it, Mapping) or it.get("holds", True) is False:
        return None
    def pick(keys: Sequence[str]) -> Any:
        return next((it[k] for k in keys if k in it), None)
    a = pick(("if", "antecedent", "reason", "premise", "lhs", "from"))
    b = pick(("then", "consequent", "action", "conclusion", "rhs", "to"))
    if (a is None or b is None) and isinstance(it.get("rule"), str):
        m = _RULE_TEXT.match(it["rule"])
        if m:
            a, b = m.group(1), m.group(2)
    if not (isinstance(a, str) and isinstance(b, str)):
        return None
    conf = pick(("confidence", "p", "conf", "probability"))
    sup = pick(("support", "n", "count"))
    try:
        c = float(conf) if conf is not None else 1.0
        n = int(sup) if sup is not None else 0
    except (TypeError, ValueError):
        return None
    return Rule(a.strip(), b.strip(), c, n)


def learn_rules(y: np.ndarray, codes: Sequence[str], min_confidence: float = 0.98,
                min_support: int = 20) -> list[Rule]:
    """Fallback when no clean report is found: the clean step's rule learner
    (:func:`bddoia_tools.rules.learn_rules`, ``R_k ⇒ A_j`` where P(A_j | R_k) ≥ 0.98 over at
    least ``min_support`` images with R_k) run on ``y`` (N, 25)."""
    from bddoia_tools.rules import RuleConfig
    from bddoia_tools.rules import learn_rules as _learn

    y = np.asarray(y, dtype=np.int64).reshape(-1, N_LABELS)
    table = _learn(y[:, :N_ACTIONS], y[:, N_ACTIONS:], RuleConfig(min_confidence, min_support))
    return [Rule(str(r.reason), str(r.action), float(r.confidence), int(r.support))
            for r in table.itertuples(index=False) if r.reason in codes and r.action in codes]


@dataclass(frozen=True)
class DuplicateConflict:
    """An audited image whose duplicate group (from the manifest) has other labels."""

    split: str
    file_name: str
    labels: tuple[str, ...]  # codes on which some member disagrees with this image
    members: tuple[str, ...]  # "split/file_name" of the disagreeing members


def duplicate_conflicts(manifest: Any, codes: Sequence[str]) -> dict[tuple[str, str], DuplicateConflict]:
    """For each kept record of a duplicate group, the labels its group members disagree on.

    Args:
        manifest: the clean manifest DataFrame (``split, file_name, dup_group, keep, actions,
            reasons``).
        codes: the 25 label codes.

    Returns:
        ``{(split, file_name): DuplicateConflict}`` for records with a conflict.
    """
    import pandas as pd

    if manifest is None or len(manifest) == 0:
        return {}
    m = manifest[manifest["dup_group"].notna()]
    out: dict[tuple[str, str], DuplicateConflict] = {}
    for _, g in m.groupby("dup_group", sort=True):
        vecs = []
        for row in g.itertuples(index=False):
            a, r = row.actions, row.reasons
            ok = a is not None and r is not None and not (isinstance(a, float) and pd.isna(a))
            vec = tuple(int(v) for v in list(a) + list(r)) if ok else None
            if vec is not None and len(vec) != N_LABELS:
                vec = None
            vecs.append((str(row.split), str(row.file_name), bool(row.keep), vec))
        for split, fname, _keep, vec in vecs:
            if vec is None:
                continue
            diff: set[int] = set()
            members = []
            for s2, f2, _, v2 in vecs:
                if v2 is None or (s2, f2) == (split, fname):
                    continue
                d = {i for i in range(N_LABELS) if v2[i] != vec[i]}
                if d:
                    diff |= d
                    members.append(f"{s2}/{f2}")
            if diff:
                out[(split, fname)] = DuplicateConflict(
                    split, fname, tuple(codes[i] for i in sorted(diff)), tuple(sorted(members))
                )
    return out


def inconsistent_label_flags(manifest: Any) -> dict[tuple[str, str], tuple[str, ...]]:
    """Records the clean step flagged ``inconsistent_labels``, with the codes its detail names."""
    if manifest is None or len(manifest) == 0 or "issues" not in manifest.columns:
        return {}
    out = {}
    code = Issue.INCONSISTENT_LABELS.value
    for row in manifest.itertuples(index=False):
        issues = list(row.issues) if row.issues is not None else []
        if code not in issues:
            continue
        raw = getattr(row, "details", None)  # a numpy array when read from Parquet
        details = list(raw) if raw is not None else []
        text = " ".join(d for d in details if str(d).startswith(code))
        out[(str(row.split), str(row.file_name))] = tuple(dict.fromkeys(_CODE.findall(text)))
    return out


def _fmt_label(codes: Sequence[str], s: ScoredSplit, i: int, j: int) -> str:
    return (f"{codes[j]}: y={int(s.y[i, j])} p={s.scores.p[i, j]:.3f} "
            f"u={s.scores.u[i, j]:.3f}")


def find_ambiguity(
    s: ScoredSplit,
    img: dict[str, np.ndarray],
    u_thr: float,
    h_thr: float,
    *,
    scope: str,
    label_map: LabelMap = DEFAULT_LABEL_MAP,
    conflicts: Mapping[tuple[str, str], DuplicateConflict] | None = None,
    rules: Sequence[Rule] = (),
    flagged_inconsistent: Mapping[tuple[str, str], tuple[str, ...]] | None = None,
) -> tuple[list[dict[str, Any]], np.ndarray, np.ndarray]:
    """The ambiguity rows of one split (unranked) and two image flags.

    Kinds (score in [0, 1], higher = look first):

    - ``confident_disagreement`` (likely mislabeled): some label has |y − p| > 0.5 (p on the
      other side of 0.5) with u < u_thr;
      score = max over those labels of |y − p| · (1 − u).
    - ``high_data_uncertainty`` (ambiguous scene): h_score ≥ h_thr while u_score < u_thr — the
      model has evidence, and it is split; score = h_score · (1 − u_score).
    - ``duplicate_label_conflict``: the manifest's duplicate group has other labels for the same
      picture; score = 0.5 + 0.5 · mean |y − p| over the conflicting labels (≥ 0.5: one of the
      copies is certainly wrong; higher when the model backs the other copy).
    - ``rule_violation``: the annotation has ``if_code = 1`` and ``then_code = 0`` for a learned
      rule; score = confidence · max(p[then], 1 − p[if]) (the model's support for a fix). Records
      the clean step flagged ``inconsistent_labels`` without a parseable rule score 0.5.

    Returns:
        ``(rows, confident_disagreement (N,) bool, ambiguous_scene (N,) bool)``.
    """
    codes = label_map.codes
    p, u = s.scores.p, s.scores.u
    rows: list[dict[str, Any]] = []

    def add(i: int, kind: str, score: float, labels: Sequence[str], detail: str) -> None:
        rows.append({"split": s.split, "file_name": str(s.file_name[i]), "kind": kind,
                     "score": float(score), "labels": list(labels), "detail": detail})

    d, _ = disagreement_scores(s)
    # (N, 25) confident disagreements: p strictly on the other side of 0.5 from y, little u
    mask = (np.abs(s.y - p) > 0.5) & (u < u_thr)
    dis = np.where(mask, d, -1.0)
    cd_flag = mask.any(axis=1) if s.n else np.zeros(0, dtype=bool)
    for i in np.nonzero(cd_flag)[0]:
        js = [int(j) for j in np.argsort(-dis[i], kind="stable") if mask[i, j]]
        add(i, KIND_CONFIDENT_DISAGREEMENT, dis[i, js[0]], [codes[j] for j in js],
            "; ".join(_fmt_label(codes, s, i, j) for j in js[:3]))

    scope_idx = list(SCOPES[scope])
    amb_flag = (img["h_score"] >= h_thr) & (img["u_score"] < u_thr) if s.n else cd_flag.copy()
    ent = s.scores.entropy
    for i in np.nonzero(amb_flag)[0]:
        js = [j for j in sorted(scope_idx, key=lambda j: (-ent[i, j], j)) if ent[i, j] >= h_thr]
        js = js or [max(scope_idx, key=lambda j: (ent[i, j], -j))]
        add(i, KIND_HIGH_DATA_UNCERTAINTY, img["h_score"][i] * (1.0 - img["u_score"][i]),
            [codes[j] for j in js],
            f"h_score={img['h_score'][i]:.3f} bits >= {h_thr:.3f} with u_score="
            f"{img['u_score'][i]:.3f} < {u_thr:.3f}; "
            + "; ".join(f"{codes[j]}: H={ent[i, j]:.3f} p={p[i, j]:.3f}" for j in js[:3]))

    if conflicts or rules or flagged_inconsistent:
        pos = {str(f): i for i, f in enumerate(s.file_name)}
        for (split, fname), c in sorted((conflicts or {}).items()):
            i = pos.get(fname)
            if split != s.split or i is None:
                continue
            js = [codes.index(c_) for c_ in c.labels]
            score = 0.5 + 0.5 * float(np.mean(np.abs(s.y[i, js] - p[i, js])))
            add(i, KIND_DUPLICATE_LABEL_CONFLICT, score, list(c.labels),
                f"differs from {', '.join(c.members[:3])}"
                + (f" and {len(c.members) - 3} more" if len(c.members) > 3 else "")
                + "; " + "; ".join(_fmt_label(codes, s, i, j) for j in js[:3]))
        if rules:
            ri = np.array([codes.index(r.if_code) for r in rules])
            rt = np.array([codes.index(r.then_code) for r in rules])
            conf = np.array([r.confidence for r in rules])
            viol = (s.y[:, ri] == 1) & (s.y[:, rt] == 0)  # (N, n_rules)
            support = conf * np.maximum(p[:, rt], 1.0 - p[:, ri])  # (N, n_rules)
            for i in np.nonzero(viol.any(axis=1))[0]:
                ks = [int(k) for k in np.argsort(-np.where(viol[i], support[i], -1.0),
                                                 kind="stable") if viol[i, k]]
                labels = list(dict.fromkeys(c_ for k in ks for c_ in
                                            (rules[k].if_code, rules[k].then_code)))
                add(i, KIND_RULE_VIOLATION, support[i, ks[0]], labels,
                    "; ".join(f"{rules[k].if_code}=1 but {rules[k].then_code}=0 (rule "
                              f"confidence {rules[k].confidence:.3f}; model p[{rules[k].then_code}]"
                              f"={p[i, rt[k]]:.3f}, p[{rules[k].if_code}]={p[i, ri[k]]:.3f})"
                              for k in ks[:3]))
        elif flagged_inconsistent:
            for (split, fname), labs in sorted(flagged_inconsistent.items()):
                i = pos.get(fname)
                if split != s.split or i is None:
                    continue
                add(i, KIND_RULE_VIOLATION, 0.5, [c_ for c_ in labs if c_ in codes],
                    "flagged inconsistent_labels by bddoia clean (no rule table found)")
    return rows, cd_flag, amb_flag


def ambiguity_table(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """Rank ambiguity rows: score desc, then kind order, split order, file name."""
    split_order = {s: i for i, s in enumerate(SPLITS)}
    kind_order = {k: i for i, k in enumerate(AMBIGUITY_KINDS)}
    ranked = sorted(rows, key=lambda r: (-r["score"], kind_order[r["kind"]],
                                         split_order.get(r["split"], 99), r["split"],
                                         r["file_name"]))
    cols: dict[str, list] = {c: [] for c in AMBIGUITY_SCHEMA.names}
    for k, r in enumerate(ranked, start=1):
        cols["rank"].append(k)
        for c in AMBIGUITY_SCHEMA.names[1:]:
            cols[c].append(r[c])
    return pa.table(cols, schema=AMBIGUITY_SCHEMA)


# ----------------------------------------------------------------------------- tables


def label_scores_table(s: ScoredSplit, label_map: LabelMap = DEFAULT_LABEL_MAP) -> pa.Table:
    """One row per (image, label), image-major in split order, labels in index order."""
    n = s.n
    sc = s.scores
    y_hat = s.y_hat
    split_arr = pa.DictionaryArray.from_arrays(pa.array(np.zeros(n * N_LABELS, np.int32)),
                                               pa.array([s.split]))
    codes = pa.DictionaryArray.from_arrays(pa.array(np.tile(np.arange(N_LABELS, dtype=np.int32), n)),
                                           pa.array(list(label_map.codes)))
    groups = pa.DictionaryArray.from_arrays(
        pa.array(np.tile(np.arange(N_LABELS, dtype=np.int32), n)), pa.array(list(label_map.groups)))
    names = pa.DictionaryArray.from_arrays(
        pa.array(np.repeat(np.arange(n, dtype=np.int32), N_LABELS)),
        pa.array(list(s.file_name), _STR))

    def flat(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(a).reshape(-1)

    arrays = [
        split_arr.cast(_STR), names.cast(_STR), codes.cast(_STR), groups.cast(_STR),
        pa.array(flat(s.y), pa.int8()),
        pa.array(flat(s.alpha), _F64), pa.array(flat(s.beta), _F64),
        pa.array(flat(sc.S), _F64), pa.array(flat(sc.p), _F64), pa.array(flat(sc.u), _F64),
        pa.array(flat(sc.entropy), _F64), pa.array(flat(sc.expected_entropy), _F64),
        pa.array(flat(sc.mutual_info), _F64),
        pa.array(flat(y_hat), pa.int8()), pa.array(flat(y_hat == s.y), pa.bool_()),
    ]
    return pa.Table.from_arrays(arrays, schema=LABEL_SCORES_SCHEMA)


def image_scores_table(s: ScoredSplit, img: Mapping[str, np.ndarray]) -> pa.Table:
    cols: dict[str, Any] = {"split": pa.array([s.split] * s.n, _STR),
                            "file_name": pa.array(list(s.file_name), _STR)}
    for f in IMAGE_SCORES_SCHEMA.names[2:]:
        cols[f] = pa.array(np.asarray(img[f]), IMAGE_SCORES_SCHEMA.field(f).type)
    return pa.table(cols, schema=IMAGE_SCORES_SCHEMA)


@dataclass(frozen=True)
class AuditTables:
    """The six tables of one audit (or shard), as Arrow tables with the module's schemas."""

    label_scores: pa.Table
    image_scores: pa.Table
    reweighting: pa.Table
    augmentation_candidates: pa.Table
    ambiguity: pa.Table
    thresholds: pa.Table

    def items(self) -> list[tuple[str, pa.Table]]:
        return [(name, getattr(self, name)) for name in TABLES]


def audit_scored(
    scored: Mapping[str, ScoredSplit],
    rules: AuditRules = AuditRules(),
    *,
    val: ScoredSplit | None = None,
    label_map: LabelMap = DEFAULT_LABEL_MAP,
    conflicts: Mapping[tuple[str, str], DuplicateConflict] | None = None,
    consistency_rules: Sequence[Rule] = (),
    flagged_inconsistent: Mapping[tuple[str, str], tuple[str, ...]] | None = None,
    scorer: VariantScorer | None = None,
    augment_batch_size: int = 32,
    progress: Callable | None = None,
) -> AuditTables:
    """All six tables from scored splits — the pure heart of the audit.

    Args:
        scored: ``{split: ScoredSplit}`` of the rows to write (a shard's rows when sharded).
        rules: thresholds, weights and grid.
        val: the full validation split to fit thresholds on (default ``scored["val"]``).
        label_map: label names and groups.
        conflicts: duplicate conflicts from :func:`duplicate_conflicts`.
        consistency_rules: learned rules (:func:`parse_rules` / :func:`learn_rules`).
        flagged_inconsistent: manifest ``inconsistent_labels`` records (used without rules).
        scorer: runs the model on augmented variants; None skips the augmentation search.
        augment_batch_size: images per scorer call.
        progress: optional progress wrapper for the augmentation search.
    """
    rules.validate()
    val = val if val is not None else scored.get("val")
    val_img = image_scores(val, rules.scope) if val is not None else None
    u_t, h_t = choose_thresholds(val_img, rules)
    lt, it, rw, aug, amb = [], [], [], [], []
    for split in sorted(scored, key=lambda x: (SPLITS.index(x) if x in SPLITS else 99, x)):
        s = scored[split]
        img = image_scores(s, rules.scope)
        img["uncertain"] = img["u_score"] >= u_t.value
        img["high_entropy"] = img["h_score"] >= h_t.value
        rows, cd, amb_scene = find_ambiguity(
            s, img, u_t.value, h_t.value, scope=rules.scope, label_map=label_map,
            conflicts=conflicts, rules=consistency_rules, flagged_inconsistent=flagged_inconsistent)
        amb.extend(rows)
        img["confident_disagreement"] = cd
        img["ambiguous_scene"] = amb_scene
        sel = np.zeros(s.n, dtype=bool)
        if split == "train":
            w, rule = reweight(img["wrong"], img["uncertain"], img["high_entropy"], rules)
            rw.append(reweighting_table(split, s.file_name, w, rule))
            cand = augmentation_rows(img, img["uncertain"], rules.augment_max)
            sel[cand] = True
            if scorer is not None and cand:
                aug.append(search_augmentations(split, s.file_name, img["u_score"], cand, scorer,
                                                rules.grid, augment_batch_size, progress))
        img["augment"] = sel
        lt.append(label_scores_table(s, label_map))
        it.append(image_scores_table(s, img))

    def cat(parts: list[pa.Table], schema: pa.Schema) -> pa.Table:
        return pa.concat_tables(parts) if parts else schema.empty_table()

    return AuditTables(
        label_scores=cat(lt, LABEL_SCORES_SCHEMA),
        image_scores=cat(it, IMAGE_SCORES_SCHEMA),
        reweighting=cat(rw, REWEIGHTING_SCHEMA),
        augmentation_candidates=cat(aug, AUGMENTATION_SCHEMA),
        ambiguity=ambiguity_table(amb),
        thresholds=thresholds_table([u_t, h_t]),
    )


@dataclass(frozen=True)
class Phase2Tables:
    """What phase 2 re-reads every N epochs (``--audit-every``)."""

    reweighting: pa.Table
    augmentation_candidates: pa.Table
    thresholds: pa.Table


def _pred_to_scored(split: str, pred: Any) -> ScoredSplit:
    if getattr(pred, "alpha", None) is None or getattr(pred, "beta", None) is None:
        raise CheckpointError(
            "the audit needs an evidential (EDL) checkpoint with Beta evidence per label; this "
            "one has a BCE head (no alpha/beta). Train with the EDL head (the default) and retry"
        )
    return score_split(split, pred.file_name, pred.y, pred.alpha, pred.beta)


def recompute_tables(
    train: Any,
    val: Any,
    rules: AuditRules = AuditRules(),
    *,
    scorer: VariantScorer | None = None,
    augment_batch_size: int = 32,
) -> Phase2Tables:
    """Reweighting and augmentation tables from fresh predictions (phase 2's ``--audit-every``).

    Args:
        train: predictions on train (an object with ``file_name``, ``y`` (N, 25), ``alpha``,
            ``beta`` (N, 25), e.g. ``pipelines.predict.Predictions``).
        val: predictions on val, to re-fit the thresholds (unless ``rules`` overrides them).
        rules: the same :class:`AuditRules` as the audit (``rules.grid`` for the search).
        scorer: runs the current model on augmented variants of train rows; None skips the search
            (the table is then empty).
        augment_batch_size: images per scorer call.

    Returns:
        :class:`Phase2Tables` with the schemas of ``reweighting``, ``augmentation_candidates`` and
        ``thresholds`` (same columns as the audit writes).

    Raises:
        CheckpointError: predictions without evidence (a BCE model).
    """
    t = audit_scored({"train": _pred_to_scored("train", train)}, rules,
                     val=_pred_to_scored("val", val) if val is not None else None,
                     scorer=scorer, augment_batch_size=augment_batch_size)
    return Phase2Tables(t.reweighting, t.augmentation_candidates, t.thresholds)


# ----------------------------------------------------------------------------- sharding


def part_name(shard: tuple[int, int]) -> str:
    return f"part-{shard[0]}-of-{shard[1]}.parquet"


# ----------------------------------------------------------------------------- the edge: run_audit


@dataclass(frozen=True)
class AuditConfig:
    """Everything ``bddoia audit`` needs; saved beside the output and in every table's metadata."""

    checkpoint: Path
    splits_dir: Path
    out: Path
    splits: tuple[str, ...] = SPLITS
    rules: AuditRules = AuditRules()
    augment: bool = True  # run the augmentation search (model on variants of uncertain images)
    shard: tuple[int, int] = (0, 1)
    manifest: Path | None = None  # default: SPLITS_DIR/../manifest.parquet when it exists
    clean_report: Path | None = None  # default: beside the manifest
    cache_dir: Path | None = None  # feature cache for pipelines.predict
    batch_size: int = 64
    augment_batch_size: int = 16
    device: str = "cpu"
    force: bool = False
    build_db: bool = True

    def to_dict(self) -> dict[str, Any]:
        # force/build_db change how a run writes, not what it writes: left out, so a re-run
        # with --force gives byte-identical tables
        skip = {"rules", "force", "build_db"}
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k not in skip}
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
        d["splits"] = list(self.splits)
        d["shard"] = list(self.shard)
        d["rules"] = self.rules.to_dict()
        return d


@dataclass(frozen=True)
class AuditResult:
    """What :func:`run_audit` wrote and a few counts for the summary line."""

    out: Path
    files: dict[str, Path]
    rows: dict[str, int]
    thresholds: dict[str, float]
    database: Path | None
    notices: tuple[str, ...]
    seconds: float


#: ``predictor(split, split_table DataFrame) -> Predictions`` (rows in the table's order).
Predictor = Callable[[str, Any], Any]


def _split_tables(splits_dir: Path, names: Sequence[str]) -> dict[str, Any]:
    if not splits_dir.is_dir():
        raise ManifestError(f"{splits_dir}: splits folder not found; run `bddoia splits OUT` first")
    out = {}
    for s in names:
        out[s] = read_table(splits_dir / f"{s}.parquet", f"{s} split table",
                            columns=("split", "file_name", "actions", "reasons"))
    return out


def _labels_matrix(df: Any) -> np.ndarray:
    if len(df) == 0:
        return np.zeros((0, N_LABELS), np.int8)
    return np.array([list(a) + list(r) for a, r in zip(df["actions"], df["reasons"], strict=True)],
                    dtype=np.int8)


def _default_manifest(splits_dir: Path) -> Path:
    return splits_dir.parent / "manifest.parquet"


def _load_rules(report_path: Path | None, codes: Sequence[str], notices: list[str]) -> list[Rule]:
    if report_path is None or not report_path.is_file():
        return []
    try:
        report = json.loads(report_path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{report_path}: cannot read the clean report ({exc}); re-run "
                            "`bddoia clean` or pass another --clean-report") from exc
    rules = parse_rules(report, codes) if isinstance(report, dict) else []
    if not rules:
        notices.append(f"{report_path}: no learned rules found in the clean report")
    return rules


def _check_outputs(out: Path, shard: tuple[int, int], force: bool) -> None:
    """Refuse to clobber this shard's parts; refuse (or with --force remove) other layouts."""
    name = part_name(shard)
    for t in TABLES:
        d = out / t
        if not d.is_dir():
            continue
        if (d / name).exists() and not force:
            raise OutputExistsError(f"{d / name} exists; pass --force to overwrite it or "
                                    "choose another --out")
        for other in sorted(d.glob("part-*-of-*.parquet")):
            m = re.fullmatch(r"part-(\d+)-of-(\d+)\.parquet", other.name)
            if m and int(m.group(2)) != shard[1]:
                if not force:
                    raise OutputExistsError(
                        f"{other} belongs to a {m.group(2)}-way sharded audit, this run writes "
                        f"{shard[1]} shard(s); pass --force to replace it or choose another --out")
                other.unlink()


def write_subset_split(src: Path, df: Any, dst_dir: Path, split: str) -> Path:
    """Write the rows ``df`` of split table ``src`` (same schema and metadata) to ``dst_dir``."""
    import pyarrow.parquet as pq

    schema = pq.read_schema(src)
    tbl = pa.Table.from_pandas(df, schema=schema, preserve_index=False)
    tbl = tbl.replace_schema_metadata(schema.metadata)
    dst_dir.mkdir(parents=True, exist_ok=True)
    pq.write_table(tbl, dst_dir / f"{split}.parquet")
    return dst_dir


def _default_predictor(config: AuditConfig, tmp: Path) -> Predictor:
    from pipelines import predict as P  # lazy: torch

    cache = config.cache_dir or P.default_cache_dir(config.splits_dir)

    def run(split: str, df: Any) -> Any:
        src = config.splits_dir / f"{split}.parquet"
        full = read_table(src, f"{split} split table")
        d = config.splits_dir
        if len(df) != len(full):  # a shard: predict only its rows, from a table of just those
            d = write_subset_split(src, df, tmp / f"{split}_subset", split)
        return P.predict(config.checkpoint, d, split, cache_dir=cache,
                         batch_size=config.batch_size, device=config.device)

    return run


def run_audit(
    config: AuditConfig,
    *,
    predictor: Predictor | None = None,
    scorer_factory: Callable[[str, Any, Any], VariantScorer] | None = None,
    progress: Callable | None = None,
) -> AuditResult:
    """Audit a checkpoint on the splits and write the six tables and ``audit.duckdb``.

    The output folder is locked while the audit runs (one lock per shard, so the shards of one
    audit may write into one folder at once, but a second run of the same shard is refused).

    Args:
        config: the resolved configuration.
        predictor: returns predictions for a split table (default: ``pipelines.predict.predict``
            on the checkpoint; tests pass synthetic ones).
        scorer_factory: ``(split, split_table, predictions) -> VariantScorer`` for the search
            (default: the checkpoint's model through ``pipelines.predict.predict_images`` and
            ``pipelines.data.apply_transform``).
        progress: optional progress wrapper.

    Raises:
        BddoiaError subclasses for unusable inputs (missing splits, a BCE checkpoint, existing
        outputs without ``force``).
    """
    from bddoia_tools.locking import output_lock

    i, n = config.shard
    with output_lock(config.out, "audit", name=f".bddoia-audit-{i}-of-{n}.lock"):
        return _run_audit(config, predictor=predictor, scorer_factory=scorer_factory,
                          progress=progress)


def _run_audit(
    config: AuditConfig,
    *,
    predictor: Predictor | None,
    scorer_factory: Callable[[str, Any, Any], VariantScorer] | None,
    progress: Callable | None,
) -> AuditResult:
    t0 = time.perf_counter()
    config.rules.validate()
    if not config.checkpoint.is_file() and predictor is None:
        raise CheckpointError(f"{config.checkpoint}: checkpoint not found")
    bad = [s for s in config.splits if s not in SPLITS]
    if bad or not config.splits:
        raise ConfigError(f"--splits {','.join(config.splits)}: choose from {', '.join(SPLITS)}")
    out = config.out
    _check_outputs(out, config.shard, config.force)
    need_val = config.rules.u_threshold is None or config.rules.h_threshold is None
    load = list(dict.fromkeys([*config.splits, *(["val"] if need_val else [])]))
    tables = _split_tables(config.splits_dir, load)
    notices: list[str] = []

    manifest_path = config.manifest or _default_manifest(config.splits_dir)
    manifest = None
    if manifest_path.is_file():
        manifest = read_table(manifest_path, "manifest",
                              columns=("split", "file_name", "dup_group", "keep", "actions",
                                       "reasons"))
    elif config.manifest is not None:
        raise ManifestError(f"{manifest_path}: manifest not found; pass the `bddoia clean` "
                            "output's manifest.parquet to --manifest")
    else:
        notices.append(f"{manifest_path}: no manifest; duplicate conflicts and clean flags skipped")
    report_path = config.clean_report or manifest_path.parent / "clean_report.json"
    label_map = DEFAULT_LABEL_MAP
    codes = label_map.codes
    rules = _load_rules(report_path, codes, notices)

    with tempfile.TemporaryDirectory(prefix="bddoia-audit-") as tmpd:
        predictor = predictor or _default_predictor(config, Path(tmpd))
        scored: dict[str, ScoredSplit] = {}
        val_full: ScoredSplit | None = None
        row_tables: dict[str, Any] = {}
        preds: dict[str, Any] = {}
        for split in load:
            df = tables[split]
            mask = shard_mask(split, df["file_name"].tolist(), config.shard)
            sub = df[mask].reset_index(drop=True)
            want_full = split == "val" and need_val and config.shard[1] > 1
            pred = predictor(split, df if want_full else sub)
            s = _pred_to_scored(split, pred)
            expect = (df if want_full else sub)["file_name"].astype(str).tolist()
            if [str(f) for f in s.file_name] != expect:
                raise CheckpointError(f"{split}: predictions are not in the order of the split "
                                      "table; the predictor must keep the table's row order")
            y_table = _labels_matrix(df if want_full else sub)
            if not np.array_equal(y_table, s.y):
                raise CheckpointError(f"{split}: predicted rows carry other labels than the "
                                      "split table")
            if want_full:
                val_full = s
                s = ScoredSplit(split, s.file_name[mask], s.y[mask], s.alpha[mask], s.beta[mask],
                                EvidentialScores(*(getattr(s.scores, f)[mask] for f in
                                                   ("S", "p", "u", "entropy", "expected_entropy",
                                                    "mutual_info"))))
            elif split == "val":
                val_full = s
            if split in config.splits:
                scored[split] = s
                row_tables[split] = sub
                preds[split] = pred
        if not rules and "train" in tables:
            rules = learn_rules(_labels_matrix(tables["train"]), codes)
            if rules:
                notices.append(f"rules learned from the train split: {len(rules)}")
        scorer = None
        if config.augment and "train" in scored:
            factory = scorer_factory or _default_scorer_factory(config)
            scorer = factory("train", row_tables["train"], preds["train"])
        result = audit_scored(
            scored, config.rules, val=val_full, label_map=label_map,
            conflicts=duplicate_conflicts(manifest, codes),
            consistency_rules=rules, flagged_inconsistent=inconsistent_label_flags(manifest),
            scorer=scorer, augment_batch_size=config.augment_batch_size, progress=progress)

    inputs = [config.checkpoint] + [config.splits_dir / f"{s}.parquet" for s in load]
    if manifest is not None:
        inputs.append(manifest_path)
    meta = provenance("audit", config.to_dict(), hash_files(inputs))
    files: dict[str, Path] = {}
    rows: dict[str, int] = {}
    for name, tbl in result.items():
        path = out / name / part_name(config.shard)
        write_parquet(path, tbl, meta=meta, schema=SCHEMAS[name])
        files[name] = path
        rows[name] = tbl.num_rows
    info = {"config": config.to_dict(), "manifest": str(manifest_path.resolve())
            if manifest is not None else None, "splits_dir": str(config.splits_dir.resolve()),
            "rows": rows, "notices": notices}
    write_json_atomic(out / "config" / part_name(config.shard).replace(".parquet", ".json"), info)
    db = None
    if config.build_db:
        from reports.db import build_database

        db = build_database(out)
    thr = {r["name"]: r["value"] for r in result.thresholds.to_pylist()}
    return AuditResult(out, files, rows, thr, db, tuple(notices), time.perf_counter() - t0)


def _default_scorer_factory(config: AuditConfig) -> Callable[[str, Any, Any], VariantScorer]:
    def factory(split: str, df: Any, pred: Any) -> VariantScorer:
        return ModelVariantScorer.from_checkpoint(config, df, pred)

    return factory


class ModelVariantScorer:
    """Runs the checkpoint's model on augmented variants of split-table rows (torch, lazily).

    Each row's object boxes are the proposals the model used for the original image (the
    predictions' ``boxes``, scaled back to the image's own pixels), mirrored for the flip.
    """

    def __init__(self, model: Any, model_config: Any, image_paths: Sequence[Path],
                 boxes: Sequence[np.ndarray], scope: str, device: str = "cpu"):
        self.model, self.model_config = model, model_config
        self.image_paths, self.boxes = list(image_paths), list(boxes)
        self.scope_idx = list(SCOPES[scope])
        self.device = device

    @classmethod
    def from_checkpoint(cls, config: AuditConfig, df: Any, pred: Any) -> ModelVariantScorer:
        from pipelines import predict as P  # lazy: torch

        model, model_config = P.load_model(config.checkpoint, config.device)
        paths = resolve_image_paths(config.splits_dir, df)
        return cls(model, model_config, paths, prediction_boxes(pred, df), config.rules.scope,
                   config.device)

    def __call__(self, rows: Sequence[int], variants: Sequence[Variant]) -> np.ndarray:
        from pipelines import data as D  # lazy: torch
        from pipelines import predict as P

        out = np.zeros((len(rows), len(variants)))
        imgs = [D.read_image(self.image_paths[r]) for r in rows]
        bxs = [self.boxes[r] for r in rows]
        for k, v in enumerate(variants):
            vi = [D.apply_transform(img, v.transform, dict(v.params)) for img in imgs]
            vb = [D.flip_boxes(b, img.shape[1]) if v.transform == "hflip" else b
                  for img, b in zip(imgs, bxs, strict=True)]
            alpha, beta, _ = P.predict_images(self.model, self.model_config, vi, vb,
                                              device=self.device)
            if alpha is None:
                raise CheckpointError("the augmentation search needs an EDL checkpoint")
            u = 2.0 / (np.asarray(alpha, np.float64) + np.asarray(beta, np.float64))
            # u_score over the scope. The flip's remap permutes labels within the actions and
            # within the reasons, so the scope mean is the same before and after remapping.
            out[:, k] = u[:, self.scope_idx].mean(axis=1)
        return out


def prediction_boxes(pred: Any, df: Any) -> list[np.ndarray]:
    """Per row, the proposals the model used ``(k, 4)`` in the image's own pixels."""
    boxes = getattr(pred, "boxes", None)
    mask = getattr(pred, "mask", None)
    if boxes is None or mask is None:
        return [np.zeros((0, 4), np.float32) for _ in range(len(df))]
    w_in, h_in = pred.image_size
    out = []
    for i in range(len(df)):
        w0 = float(df["width"].iloc[i]) if "width" in df.columns else float(w_in)
        h0 = float(df["height"].iloc[i]) if "height" in df.columns else float(h_in)
        b = np.asarray(boxes[i][np.asarray(mask[i], bool)], np.float32)
        out.append(b * np.array([w0 / w_in, h0 / h_in, w0 / w_in, h0 / h_in], np.float32))
    return out


def resolve_image_paths(splits_dir: Path, df: Any) -> list[Path]:
    """Absolute image paths of split-table rows (``image_path`` is relative to ``config.root``)."""
    from bddoia_tools.tables import read_parquet_meta

    split = str(df["split"].iloc[0]) if len(df) else "train"
    meta = read_parquet_meta(splits_dir / f"{split}.parquet")
    root = Path((meta.get("config") or {}).get("root") or splits_dir.parent)
    if "image_path" not in df.columns:
        raise ManifestError(f"{splits_dir / (split + '.parquet')}: no image_path column; "
                            "re-run `bddoia splits`")
    return [Path(p) if Path(p).is_absolute() else root / p for p in df["image_path"]]
