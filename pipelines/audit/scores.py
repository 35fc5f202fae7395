"""Per-label and per-image scores of one split from Beta evidence: pure arrays in, arrays out."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from bddoia_tools.errors import CheckpointError, ManifestError
from bddoia_tools.labels import N_ACTIONS, N_LABELS
from bddoia_tools.pipelines.audit.schema import SCOPES
from bddoia_tools.pipelines.dynamics import Dynamics
from bddoia_tools.pipelines.uncertainty import EvidentialScores, evidential_scores


@dataclass(frozen=True)
class ScoredSplit:
    """Evidence and scores of one split (or shard of it), rows in the split table's order."""

    split: str
    file_name: np.ndarray  # (N,) object array of str
    y: np.ndarray  # (N, 25) int8 annotation
    alpha: np.ndarray  # (N, 25) float64
    beta: np.ndarray  # (N, 25) float64
    scores: EvidentialScores
    fold: np.ndarray | None = None  # (N,) int16 cross-fitting fold that scored the row, -1: none
    dynamics: Dynamics | None = None  # training dynamics of the rows (fold runs or main run)
    features: np.ndarray | None = None  # (N, F) float32 penultimate features of the model

    @property
    def n(self) -> int:
        return len(self.file_name)

    @property
    def dyn_confidence(self) -> np.ndarray | None:
        return None if self.dynamics is None else self.dynamics.confidence

    @property
    def dyn_expected_entropy(self) -> np.ndarray | None:
        return None if self.dynamics is None else self.dynamics.expected_entropy

    def take(self, mask: np.ndarray) -> ScoredSplit:
        """The rows ``mask`` (bool or indices) of this split, every array alike."""
        dyn = None
        if self.dynamics is not None:
            dyn = Dynamics(*(getattr(self.dynamics, f)[mask] for f in
                             ("confidence", "variability", "correctness", "aum",
                              "expected_entropy", "n_records")))
        return replace(self, file_name=self.file_name[mask], y=self.y[mask],
                       alpha=self.alpha[mask], beta=self.beta[mask],
                       scores=EvidentialScores(*(getattr(self.scores, f)[mask] for f in
                                                 ("S", "p", "u", "entropy", "expected_entropy",
                                                  "mutual_info"))),
                       fold=None if self.fold is None else self.fold[mask], dynamics=dyn,
                       features=None if self.features is None else self.features[mask])

    @property
    def y_hat(self) -> np.ndarray:
        return (self.scores.p > 0.5).astype(np.int8)  # ŷ = 1 where p > 0.5 (docs/CONTRACTS.md)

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
    # (N, 25) arrays: an empty split gives empty columns of the same dtypes
    for metric, arr in (("u", sc.u), ("entropy", sc.entropy)):
        for suffix, sl in parts.items():
            sub = arr[:, sl]
            out[f"{metric}_mean{suffix}"] = sub.mean(axis=1)
            out[f"{metric}_max{suffix}"] = sub.max(axis=1)
    idx = list(SCOPES[scope])
    out["expected_entropy_mean"] = sc.expected_entropy.mean(axis=1)
    out["mutual_info_mean"] = sc.mutual_info.mean(axis=1)
    out["u_score"] = sc.u[:, idx].mean(axis=1)
    out["h_score"] = sc.entropy[:, idx].mean(axis=1)
    out["wrong"] = wrong[:, idx].any(axis=1)
    return out
