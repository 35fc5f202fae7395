"""Exact values for the edges of RW's weights that tests/test_reweight.py does not reach: the
lower clip, one or no weights, 0/1 integer flags, the mass level as a tie, the training-dynamics
blend of the contradiction flag, and the exact evidence text and table of each image."""

from __future__ import annotations

import numpy as np
import pytest

from bddoia_tools.labels import N_LABELS
from bddoia_tools.pipelines.audit.config import AuditRules
from bddoia_tools.pipelines.audit.reweight import (
    confident_contradiction,
    normalise_weights,
    reweight,
    reweight_evidence,
    reweighting_table,
)
from bddoia_tools.pipelines.audit.schema import (
    REWEIGHTING_SCHEMA,
    RULE_DEFAULT,
    RULE_HIGH_ENTROPY,
    RULE_MISLABELED,
    RULE_UNCERTAIN_RIGHT,
    RULE_WRONG,
)

# raw [0.01, 1, 1, 1] with the floor 0.5: the floor holds one weight, the other three share the
# rest of a mean of 1: (0.5 + 3x) / 4 = 1, x = 7/6
FLOORED = [0.5, 7 / 6, 7 / 6, 7 / 6]


def test_normalise_weights_floor_one_weight_and_none():
    np.testing.assert_allclose(normalise_weights(np.array([0.01, 1, 1, 1]), 0.5, 10.0), FLOORED,
                               rtol=1e-9)
    one = normalise_weights(np.array([3.0]), 0.1, 10.0)
    assert one.tolist() == [1.0]
    empty = normalise_weights(np.zeros(0, dtype=np.int64), 0.1, 10.0)
    assert empty.dtype == np.float64 and empty.shape == (0,)


@pytest.mark.parametrize(("raw", "lo", "hi", "want"), [
    # the cap holds most of the mass: a fixed-point rescaling only creeps towards mean 1 here
    ([100.0, 1.0], 0.01, 1.9, [1.9, 0.1]),
    # both bounds at once: 50 -> 3, 0.001 -> 0.2, the rest share 6 - 3.2 = 2.8 as 1:2:3:4
    ([1.0, 2.0, 3.0, 4.0, 50.0, 0.001], 0.2, 3.0, [0.28, 0.56, 0.84, 1.12, 3.0, 0.2]),
])
def test_normalise_weights_is_exact_when_the_clip_binds(raw, lo, hi, want):
    w = normalise_weights(np.array(raw), lo, hi)
    np.testing.assert_allclose(w, want, rtol=1e-12)
    assert w.mean() == pytest.approx(1.0, abs=1e-12)


def test_reweight_floors_a_small_weight_at_weight_min():
    rules = AuditRules(weight_high_entropy=0.01, weight_min=0.5)
    w, rule = reweight([True, False, False, False], [True, False, False, False],
                       [True, False, False, False], rules)
    assert rule.tolist() == [RULE_HIGH_ENTROPY, RULE_DEFAULT, RULE_DEFAULT, RULE_DEFAULT]
    assert w.dtype == np.float32
    np.testing.assert_allclose(w, FLOORED, rtol=1e-6)


def test_reweight_reads_integer_flags_as_booleans():
    """0/1 integers are flags, not row indices: the same weights as the booleans."""
    wrong, unc, high, mis = [1, 0, 1, 0], [1, 1, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]
    w, rule = reweight(wrong, unc, high, AuditRules(), mislabeled=mis)
    assert rule.tolist() == [RULE_WRONG, RULE_UNCERTAIN_RIGHT, RULE_HIGH_ENTROPY, RULE_MISLABELED]
    raw = np.array([2.0, 1.5, 0.5, 0.25])
    np.testing.assert_allclose(w, raw / raw.mean(), rtol=1e-6)
    wb, rb = reweight(*(np.array(a, bool) for a in (wrong, unc, high)), AuditRules(),
                      mislabeled=np.array(mis, bool))
    assert rb.tolist() == rule.tolist() and wb.tolist() == w.tolist()


def test_confident_contradiction_at_exactly_the_level():
    """Beta(2, 2) puts exactly half its mass below 1/2: m = 0.5 is at a level of 0.5."""
    y = np.ones((1, N_LABELS), np.int8)
    a = np.full((1, N_LABELS), 2.0)
    hit = confident_contradiction(y, a, a, [0], 0.5)
    assert np.nonzero(hit) == (np.array([0]), np.array([0]))


def test_confident_contradiction_blends_training_dynamics_only_when_weighted():
    """Beta(1, 1): m = 0.5 everywhere. Image 0 was given confidence 0 on label 0 while training
    (1 − c = 1), 0.5 elsewhere; image 1 was never recorded (NaN: m alone). Half-and-half blend:
    0.5 · 0.5 + 0.5 · 1 = 0.75 on (0, 0) only."""
    y = np.zeros((2, N_LABELS), np.int8)
    ab = np.ones((2, N_LABELS))
    conf = np.full((2, N_LABELS), 0.5)
    conf[0, 0] = 0.0
    conf[1] = np.nan
    scope = list(range(N_LABELS))
    hit = confident_contradiction(y, ab, ab, scope, 0.7, dyn_confidence=conf,
                                  dynamics_weight=0.5)
    assert np.nonzero(hit) == (np.array([0]), np.array([0]))
    # recorded dynamics without a weight change nothing
    assert not confident_contradiction(y, ab, ab, scope, 0.7, dyn_confidence=conf).any()


IMG = {"u_score": np.array([0.5, 0.2]), "h_score": np.array([0.3, 0.1]),
       "wrong": np.array([True, False])}
LINES = ["u_score 0.5000 >= 0.5000; h_score 0.3000 >= 0.3000; wrong",
         "u_score 0.2000 < 0.5000; h_score 0.1000 < 0.3000; right"]


def test_reweight_evidence_exact_text():
    assert reweight_evidence(IMG, 0.5, 0.3) == LINES
    assert reweight_evidence(IMG, 0.5, 0.3, contradicted=["A0, A2", ""]) == [
        LINES[0] + "; confident disagreement on A0, A2", LINES[1]]


@pytest.mark.parametrize("evidence", [None, LINES])
def test_reweighting_table_columns(evidence):
    t = reweighting_table("train", np.array(["a.jpg", "b.jpg"], dtype=object),
                          np.array([1.5, 0.5], np.float32),
                          np.array([RULE_WRONG, RULE_DEFAULT], dtype=object), evidence)
    assert t.schema.equals(REWEIGHTING_SCHEMA)
    assert t.to_pydict() == {"split": ["train", "train"], "file_name": ["a.jpg", "b.jpg"],
                             "weight": [1.5, 0.5], "rule": [RULE_WRONG, RULE_DEFAULT],
                             "evidence": LINES if evidence is not None else ["", ""]}
