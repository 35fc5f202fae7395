"""Exact values for the fused review score's edges that tests/test_fusion.py does not reach:
scores at 0 and 1 (clipped logits), the pooling temperature reaching every piece of evidence,
when the neighbours' view exists, zero and negative weights in the evidence line and its order,
and the types of what is returned."""

from __future__ import annotations

import numpy as np
import pytest

from bddoia_tools.labels import N_LABELS
from bddoia_tools.pipelines.audit import fusion as F
from bddoia_tools.pipelines.noise_scores import (
    label_quality_error,
    nearest_neighbours,
    neighbour_disagreement,
    softmax_pool,
)
from bddoia_tools.rules import Rule

CLIPPED = np.log(1e-4) - np.log1p(-1e-4)  # logit of the clip bound 1e-4


def _ev(n=2, **kw):
    base = {"label_quality": np.full(n, 0.5), "rule_violation": np.zeros(n, bool),
            "duplicate_conflict": np.zeros(n, bool)}
    return F.Evidence(**{**base, **kw})


def test_design_clips_scores_and_keeps_flags_as_floats():
    ev = _ev(3, label_quality=np.array([0.0, 1.0, 0.5]), rule_violation=np.array([1, 0, 1]),
             duplicate_conflict=np.array([False, True, False]))
    x = F.design(ev, ["label_quality", "rule_violation"])
    assert x.dtype == np.float64
    np.testing.assert_allclose(x[:, 0], [CLIPPED, -CLIPPED, 0.0], rtol=1e-12, atol=1e-12)
    assert x[:, 1].tolist() == [1.0, 0.0, 1.0]
    flags = F.design(ev, ["rule_violation", "duplicate_conflict"])
    assert flags.dtype == np.float64 and flags.tolist() == [[1, 0], [0, 1], [1, 0]]
    # single-precision scores are read in double precision
    q = float(np.float32(0.3))
    np.testing.assert_allclose(
        F.design(_ev(1, label_quality=np.array([0.3], np.float32)), ["label_quality"]),
        [[np.log(q) - np.log1p(-q)]], rtol=1e-12)
    # an empty split, some evidence absent: an empty design of the right width
    empty = F.design(_ev(0), ["label_quality", "neighbours"])
    assert empty.shape == (0, 2)


def _split(n=14, seed=0):
    rng = np.random.default_rng(seed)
    y = (rng.random((n, N_LABELS)) < 0.3).astype(np.int8)
    p = np.clip(rng.random((n, N_LABELS)), 0.01, 0.99)
    feats = rng.normal(size=(n, 6)).astype(np.float32)
    return y, p, feats


def test_gather_evidence_temperature_reaches_every_view():
    y, p, feats = _split()
    conf = np.random.default_rng(1).random((len(y), N_LABELS))
    conf[3] = np.nan  # a row the run never trained on
    flags = {"rule_violation": np.zeros(len(y), int), "duplicate_conflict": np.ones(len(y), int)}
    ev = F.gather_evidence(y, p, **flags, features=feats, ref_features=feats, ref_y=y,
                           same_rows=True, dyn_confidence=conf, temperature=0.3, k=5)
    np.testing.assert_allclose(ev.label_quality, label_quality_error(y, p, 0.3), rtol=1e-12)
    nb = neighbour_disagreement(y, nearest_neighbours(feats, feats, 5, same=True), y, 0.3)[0]
    np.testing.assert_allclose(ev.neighbours, nb, rtol=1e-12)
    seen = np.arange(len(y)) != 3
    np.testing.assert_allclose(ev.dynamics[seen], softmax_pool(1.0 - conf[seen], 0.3),
                               rtol=1e-12)
    assert np.isnan(ev.dynamics[3])
    assert ev.rule_violation.dtype == ev.duplicate_conflict.dtype == bool
    assert ev.rule_violation.tolist() == [False] * len(y)
    assert ev.duplicate_conflict.tolist() == [True] * len(y)
    # other rows than the reference: a row may be its own neighbour
    other = F.gather_evidence(y, p, **flags, features=feats, ref_features=feats, ref_y=y, k=5)
    nb_other = neighbour_disagreement(y, nearest_neighbours(feats, feats, 5, same=False), y,
                                      0.1)[0]
    np.testing.assert_allclose(other.neighbours, nb_other, rtol=1e-12)
    assert not np.allclose(other.neighbours, F.gather_evidence(
        y, p, **flags, features=feats, ref_features=feats, ref_y=y, k=5,
        same_rows=True).neighbours)


def test_dynamics_error_temperature_and_types():
    conf = np.array([[0.2] * N_LABELS, [np.nan] * N_LABELS], np.float32)
    conf[0, 0] = 0.9
    got = F.dynamics_error(conf, temperature=0.5)
    want = softmax_pool(1.0 - conf[:1].astype(np.float64), 0.5)
    np.testing.assert_allclose(got[:1], want, rtol=1e-12)
    assert got.dtype == np.float64 and np.isnan(got[1])
    assert F.dynamics_error(np.zeros((0, N_LABELS))).shape == (0,)


@pytest.mark.parametrize(("kw", "has"), [
    ({}, True),
    ({"features": None}, False),  # no features of the rows
    ({"ref_features": None}, False),
    ({"ref_y": None}, False),
])
def test_neighbours_need_features_reference_rows_and_labels(kw, has):
    y, p, feats = _split()
    args = {"features": feats, "ref_features": feats, "ref_y": y, **kw}
    ev = F.gather_evidence(y, p, rule_violation=np.zeros(len(y), bool),
                           duplicate_conflict=np.zeros(len(y), bool), k=5, **args)
    assert (ev.neighbours is not None) == has


@pytest.mark.parametrize(("n_ref", "same", "has"), [(6, True, False), (7, True, True),
                                                    (5, False, False), (6, False, True)])
def test_neighbours_need_more_reference_rows_than_k(n_ref, same, has):
    """k = 5: more than 5 reference rows, more than 6 when a row cannot be its own."""
    y, p, feats = _split(n=n_ref)
    ev = F.gather_evidence(y, p, rule_violation=np.zeros(n_ref, bool),
                           duplicate_conflict=np.zeros(n_ref, bool), features=feats,
                           ref_features=feats, ref_y=y, same_rows=same, k=5)
    assert (ev.neighbours is not None) == has


def test_evidence_line_skips_zero_and_negative_weights_and_orders_by_term():
    """label_quality 0.9 enters as logit 2.197 (weight 1), the flag as 1 (weight 1.5): the
    label quality's term is the larger. A zero or negative weight never names its evidence,
    and does not stop the ones after it being named."""
    ev = _ev(1, label_quality=np.array([0.9]), rule_violation=np.array([True]),
             duplicate_conflict=np.array([True]))
    both = F.fuse(ev, (F.FusionModel(0.0, {"label_quality": 1.0, "rule_violation": 1.5}),))
    assert both.evidence == ["label_quality 0.900; rule_violation"]
    assert both.model.dtype == np.int64 and both.model.tolist() == [0]
    for w in (0.0, -1.0):
        m = F.FusionModel(0.0, {"label_quality": w, "rule_violation": 1.5,
                                "duplicate_conflict": 0.5})
        got = F.fuse(ev, (m,))
        assert got.evidence == ["rule_violation; duplicate_conflict"]
        z = w * np.log(9.0) + 1.5 + 0.5
        assert got.score[0] == pytest.approx(1 / (1 + np.exp(-z)), abs=1e-12)


def test_rule_violation_matrix_without_rules_is_an_empty_bool_matrix():
    y = np.zeros((3, N_LABELS), np.int8)
    codes = [f"A{i}" for i in range(4)] + [f"R{i}" for i in range(21)]
    none = F.rule_violation_matrix(y, [], codes)
    assert none.shape == (3, 0) and none.dtype == bool
    y[1, codes.index("R3")] = 1
    got = F.rule_violation_matrix(y, [Rule("R3", "A1", 0.9)], codes)
    assert got.dtype == bool and got[:, 0].tolist() == [False, True, False]
