"""Exact values for the audit's per-split scores: what ``score_split`` stores and refuses (with
its messages), every array ``ScoredSplit.take`` carries, and the per-image aggregates of
``image_scores`` on hand-made labels (actions and reasons counted apart)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bddoia_tools.errors import CheckpointError, ManifestError
from bddoia_tools.labels import N_ACTIONS, N_LABELS
from bddoia_tools.pipelines.audit.scores import ScoredSplit, image_scores, score_split
from bddoia_tools.pipelines.dynamics import Dynamics
from bddoia_tools.pipelines.uncertainty import EvidentialScores

DYN_FIELDS = ("confidence", "variability", "correctness", "aum", "expected_entropy", "n_records")
SCORE_FIELDS = ("S", "p", "u", "entropy", "expected_entropy", "mutual_info")


def test_score_split_stores_typed_arrays():
    y = np.zeros((2, N_LABELS), np.int64)
    y[1, 0] = 1
    ab = np.full((2, N_LABELS), 3, np.int64)  # integer evidence is read as float
    s = score_split("val", ["a.jpg", "b.jpg"], y, ab, ab)
    assert s.file_name.dtype == object and s.file_name.tolist() == ["a.jpg", "b.jpg"]
    assert s.y.dtype == np.int8 and s.y.tolist() == y.tolist()
    assert s.alpha.dtype == s.beta.dtype == np.float64
    np.testing.assert_array_equal(s.scores.p, np.full((2, N_LABELS), 0.5))
    np.testing.assert_array_equal(s.scores.u, np.full((2, N_LABELS), 1 / 3))


@pytest.mark.parametrize(("y", "ab", "err", "message"), [
    (np.zeros((2, N_LABELS - 1)), np.ones((2, N_LABELS)), ManifestError,
     f"val: expected labels of shape (2, {N_LABELS}), got (2, {N_LABELS - 1})"),
    (np.full((2, N_LABELS), 2), np.ones((2, N_LABELS)), ManifestError, "val: labels must be 0/1"),
    (np.zeros((2, N_LABELS)), np.ones((2, 3)), CheckpointError,
     f"val: the model gave evidence of shape (2, 3), expected (2, {N_LABELS})"),
    (np.zeros((2, N_LABELS)), np.full((2, N_LABELS), 0.5), CheckpointError,
     "val: unusable model evidence: "),
])
def test_score_split_refuses_with_what_is_wrong(y, ab, err, message):
    with pytest.raises(err) as info:
        score_split("val", ["a.jpg", "b.jpg"], y, ab, ab)
    text = str(info.value)  # the whole message, or its start before the evidence check's
    assert text == message or (message.endswith(": ") and text.startswith(message))


def _full_split() -> ScoredSplit:
    rng = np.random.default_rng(0)
    n = 4
    y = (rng.random((n, N_LABELS)) < 0.5).astype(np.int8)
    s = score_split("train", [f"f{i}" for i in range(n)], y, 1 + 5 * rng.random((n, N_LABELS)),
                    1 + 5 * rng.random((n, N_LABELS)))
    dyn = Dynamics(*(rng.random((n, N_LABELS)) for _ in DYN_FIELDS[:-1]), np.arange(n) + 1)
    return replace(s, fold=np.array([0, 1, 2, -1], np.int16), dynamics=dyn,
                   features=rng.random((n, 3)).astype(np.float32))


@pytest.mark.parametrize("mask", [np.array([True, False, True, False]), np.array([3, 1])])
def test_take_keeps_every_array_row_aligned(mask):
    s = _full_split()
    t = s.take(mask)
    assert t.split == "train"
    for name in ("file_name", "y", "alpha", "beta", "fold", "features"):
        np.testing.assert_array_equal(getattr(t, name), getattr(s, name)[mask])
    assert isinstance(t.scores, EvidentialScores) and isinstance(t.dynamics, Dynamics)
    for f in SCORE_FIELDS:
        np.testing.assert_array_equal(getattr(t.scores, f), getattr(s.scores, f)[mask])
    for f in DYN_FIELDS:
        np.testing.assert_array_equal(getattr(t.dynamics, f), getattr(s.dynamics, f)[mask])
    bare = score_split("train", s.file_name, s.y, s.alpha, s.beta).take(mask)
    assert bare.fold is None and bare.dynamics is None and bare.features is None
    np.testing.assert_array_equal(bare.y, s.y[mask])


def test_image_scores_exact():
    """Two images; the model says 1 (Beta(3, 1), p 0.75, u 0.5) on A0 and R1 and 0 (Beta(1, 3))
    elsewhere. Image 0 is annotated all 0: wrong on A0 and R1. Image 1 is annotated 1 on A1, A2
    and R0-R2: wrong on A0-A2, R0 and R2; and has u 1 (Beta(1, 1)) on A3."""
    y = np.zeros((2, N_LABELS), np.int8)
    y[1, [1, 2, N_ACTIONS, N_ACTIONS + 1, N_ACTIONS + 2]] = 1
    alpha, beta = np.ones((2, N_LABELS)), np.full((2, N_LABELS), 3.0)
    alpha[:, [0, N_ACTIONS + 1]], beta[:, [0, N_ACTIONS + 1]] = 3.0, 1.0
    alpha[1, 3], beta[1, 3] = 1.0, 1.0
    s = score_split("train", ["a", "b"], y, alpha, beta)
    out = image_scores(s, "actions")
    assert out["n_errors"].dtype == out["n_action_errors"].dtype == \
        out["n_reason_errors"].dtype == np.int16
    assert out["n_errors"].tolist() == [2, 5]
    assert out["n_action_errors"].tolist() == [1, 3]
    assert out["n_reason_errors"].tolist() == [1, 2]
    assert out["wrong"].tolist() == [True, True]
    # u = 2 / S: 0.5 everywhere but image 1's A3 (1.0)
    np.testing.assert_allclose(out["u_mean"], [0.5, 0.5 + 0.5 / N_LABELS])
    np.testing.assert_allclose(out["u_max"], [0.5, 1.0])
    np.testing.assert_allclose(out["u_mean_actions"], [0.5, 0.625])
    np.testing.assert_allclose(out["u_max_actions"], [0.5, 1.0])
    np.testing.assert_allclose(out["u_mean_reasons"], [0.5, 0.5])
    np.testing.assert_allclose(out["u_max_reasons"], [0.5, 0.5])
    np.testing.assert_allclose(out["u_score"], out["u_mean_actions"])
    h = s.scores.entropy
    np.testing.assert_allclose(out["entropy_mean_actions"], h[:, :N_ACTIONS].mean(1))
    np.testing.assert_allclose(out["entropy_max_actions"], [h[0, 0], 1.0])
    np.testing.assert_allclose(out["entropy_mean_reasons"], h[:, N_ACTIONS:].mean(1))
    np.testing.assert_allclose(out["entropy_max_reasons"], h[:, N_ACTIONS + 1])
    np.testing.assert_allclose(out["h_score"], out["entropy_mean_actions"])
    np.testing.assert_allclose(out["expected_entropy_mean"], s.scores.expected_entropy.mean(1))
    np.testing.assert_allclose(out["mutual_info_mean"], s.scores.mutual_info.mean(1))
    # the scope picks the labels of u_score, h_score and wrong
    reasons = image_scores(s, "reasons")
    np.testing.assert_allclose(reasons["u_score"], [0.5, 0.5])
    y2 = y.copy()
    y2[0, 0] = 1  # image 0 now wrong only on a reason
    assert image_scores(score_split("train", ["a", "b"], y2, alpha, beta),
                        "actions")["wrong"].tolist() == [False, True]


def test_image_scores_of_an_empty_split_are_empty_columns():
    s = score_split("test", [], np.zeros((0, N_LABELS), np.int8), np.ones((0, N_LABELS)),
                    np.ones((0, N_LABELS)))
    out = image_scores(s, "all")
    assert len(out) == 20 and all(v.shape == (0,) for v in out.values())
    assert out["wrong"].dtype == bool and out["n_errors"].dtype == np.int16
    assert out["u_score"].dtype == np.float64
