"""Exact, hand-computed values for the metric table (pipelines/metrics.py) on three images:
every group metric, both AUROCs and their wiring to the right label columns, risk-coverage with
ties, and the input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, N_LABELS
from bddoia_tools.pipelines.metrics import (
    _divide,
    auroc,
    classification_table,
    decide,
    ece,
    f1_per_label,
    format_table,
    reliability_bins,
    risk_coverage,
    roc_auc,
    roc_counts,
    roc_points,
    samples_prf,
)

R0, R5 = N_ACTIONS + 0, N_ACTIONS + 5


def _three_images():
    """Actions (y -> ŷ): img0 F -> F, L (L wrong); img1 S -> S; img2 none -> R (R wrong).
    Explanations: img0 R0 -> R0; img1 none; img2 R5 missed."""
    y = np.zeros((3, N_LABELS), np.int8)
    p = np.full((3, N_LABELS), 0.1)
    y[0, 0], p[0, :4] = 1, [0.9, 0.2, 0.6, 0.1]
    y[1, 1], p[1, :4] = 1, [0.3, 0.8, 0.2, 0.1]
    p[2, :4] = [0.1, 0.1, 0.1, 0.7]
    y[0, R0], p[0, R0] = 1, 0.8
    y[2, R5], p[2, R5] = 1, 0.3
    u = np.full((3, N_LABELS), 0.1)
    u[0, 2], u[2, 3] = 0.9, 0.2  # the two action errors
    u[1, 0] = 0.5  # a right action entry that is unsure
    u[2, R5] = 0.05  # the explanation error is the most certain entry
    return y, p, u


def test_group_metrics_hand_computed():
    y, p, u = _three_images()
    t = classification_table(y, p, u, entropy=1.0 - u)
    assert t["n_images"] == 3.0
    # actions: per image (P, R, F1) = (1/2, 1, 2/3), (1, 1, 1), (0, 0, 0)
    assert t["action_precision"] == pytest.approx(1 / 2)
    assert t["action_recall"] == pytest.approx(2 / 3)
    assert t["action_F1all"] == pytest.approx(5 / 9)
    assert t["action_F1all_nonempty"] == pytest.approx(5 / 6)
    assert t["action_accuracy"] == pytest.approx(10 / 12)
    assert t["action_subset_accuracy"] == pytest.approx(1 / 3)
    assert [t[f"action_F1_{k}"] for k in "FSLR"] == [1.0, 1.0, 0.0, 0.0]
    assert t["action_mF1"] == 0.5
    # explanations: per image (1, 1, 1), (0, 0, 0), (0, 0, 0); non-empty: img0 and img2
    assert t["reason_precision"] == pytest.approx(1 / 3)
    assert t["reason_recall"] == pytest.approx(1 / 3)
    assert t["reason_F1all"] == pytest.approx(1 / 3)
    assert t["reason_F1all_nonempty"] == pytest.approx(1 / 2)
    assert t["reason_accuracy"] == pytest.approx(62 / 63)
    assert t["reason_subset_accuracy"] == pytest.approx(2 / 3)
    assert t["reason_mF1"] == pytest.approx(1 / 21)
    codes = DEFAULT_LABEL_MAP.codes
    assert [c for c in codes if t[f"F1_{c}"] == 1.0] == [codes[0], codes[1], codes[R0]]
    assert all(t[f"F1_{c}"] == 0.0 for c in codes if c not in (codes[0], codes[1], codes[R0]))
    assert t["ece_action"] == ece(y[:, :N_ACTIONS], p[:, :N_ACTIONS])
    assert t["ece_reason"] == ece(y[:, N_ACTIONS:], p[:, N_ACTIONS:])
    assert t["ece_action"] != t["ece_reason"]


def test_auroc_of_u_for_errors_per_group_hand_computed():
    y, p, u = _three_images()
    t = classification_table(y, p, u, entropy=1.0 - u)
    # actions: errors at u 0.9 and 0.2 against right entries at 0.5 and nine at 0.1: 19 of 20
    assert t["auroc_u_errors_action"] == pytest.approx(19 / 20)
    # explanations: the one error (0.05) is below all 62 right entries
    assert t["auroc_u_errors_reason"] == 0.0
    # all 75 entries: 72 + 71 + 0 of 3 x 72 pairs; 1 - u reverses the ranking (no ties)
    assert t["auroc_u_errors"] == pytest.approx(143 / 216)
    assert t["auroc_H_errors"] == pytest.approx(73 / 216)
    errors = (p > 0.5) != y
    assert t["aurc_u"] == risk_coverage(errors, u)["aurc"]
    bce = classification_table(y, p)
    assert math.isnan(bce["auroc_u_errors"])
    assert not {"aurc_u", "auroc_u_errors_action", "auroc_H_errors"} & set(bce)
    assert math.isnan(classification_table(np.zeros((2, N_LABELS)), np.full((2, N_LABELS), 0.2),
                                           np.ones((2, N_LABELS)))["action_F1all_nonempty"])


def test_table_refuses_bad_shapes():
    with pytest.raises(ValueError) as e:
        classification_table(np.zeros((2, N_LABELS)), np.zeros((3, N_LABELS)))
    assert str(e.value) == ("y and p must be (N, L) arrays of one shape, got (2, 25), (3, 25)")
    with pytest.raises(ValueError, match=r"one shape, got \(2, 25, 1\), \(2, 25, 1\)"):
        classification_table(np.zeros((2, N_LABELS, 1)), np.zeros((2, N_LABELS, 1)))
    with pytest.raises(ValueError) as e:
        classification_table(np.zeros((2, 24)), np.zeros((2, 24)))
    assert str(e.value) == "expected 25 label columns, got 24"


def test_risk_coverage_hand_computed():
    # sorted by u: right (0.1), right (0.2), wrong (0.3), wrong (0.4)
    rc = risk_coverage(np.array([1, 0, 1, 0]), np.array([0.4, 0.1, 0.3, 0.2]))
    np.testing.assert_allclose(rc["coverage"], [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(rc["risk"], [0, 0, 1 / 3, 1 / 2])
    assert rc["aurc"] == pytest.approx(5 / 24)
    # equal u keep the input order (stable): the wrong entry first
    ties = risk_coverage(np.array([True, False, False]), np.array([0.5, 0.5, 0.5]))
    np.testing.assert_allclose(ties["risk"], [1, 1 / 2, 1 / 3])
    # and in a long input, where an unstable sort would reorder a tied run
    u = np.r_[np.full(100, 0.5), np.linspace(0.0, 1.0, 100)]
    e = np.r_[np.arange(100) % 3 == 0, np.zeros(100, bool)]
    order = np.lexsort((np.arange(200), u))  # by u, ties by position
    np.testing.assert_allclose(risk_coverage(e, u)["risk"],
                               np.cumsum(e[order]) / np.arange(1, 201))
    empty = risk_coverage(np.array([]), np.array([]))
    assert set(empty) == {"coverage", "risk", "aurc"}
    assert empty["coverage"].shape == empty["risk"].shape == (0,) and math.isnan(empty["aurc"])


def test_roc_points_with_one_positive_and_one_negative():
    fpr, tpr = roc_points(np.array([True, False]), np.array([0.9, 0.1]))
    assert fpr.tolist() == [0.0, 0.0, 1.0] and tpr.tolist() == [0.0, 1.0, 1.0]


def test_ece_over_several_bins_hand_computed():
    """Confidences 0.5 (bin 0, wrong: 0.5 is not above 1/2), 0.57 (bin 1, right), 0.61 and 0.64 (bin 2, one wrong:
    accuracy 1/2 at confidence 0.625), 0.83 (bin 6, right), 0.97 and 1.0 (bin 9, the top edge
    included, both right): ECE = (0.5 + 0.43 + 2 x 0.125 + 0.17 + 2 x 0.015) / 7."""
    y = np.array([1, 1, 0, 1, 0, 1, 1])
    p = np.array([0.5, 0.57, 0.61, 0.64, 0.17, 0.97, 1.0])
    assert ece(y, p) == pytest.approx(1.38 / 7)
    assert ece(y.reshape(7, 1), p.reshape(7, 1)) == pytest.approx(1.38 / 7)  # any shape
    assert ece(np.array([1]), np.array([0.9])) == pytest.approx(0.1)  # one entry
    assert math.isnan(ece(np.zeros(0), np.zeros(0)))


def test_decide_is_strictly_above_one_half():
    assert decide(np.array([0.5, 0.5000001, 0.2, 1.0])).tolist() == [0, 1, 0, 1]
    assert decide(np.array([0.5])).dtype == np.int8


def test_auroc_and_roc_counts_edges():
    assert math.isnan(auroc(np.zeros(0, bool), np.zeros(0)))
    assert math.isnan(auroc(np.array([True]), np.array([0.3])))  # one entry: one class
    assert auroc(np.array([1, 0]), np.array([0.9, 0.1])) == 1.0  # 0/1 integers as bool
    tps, fps = roc_counts(np.array([], bool), np.array([]))
    assert tps.shape == fps.shape == (0,) and tps.dtype == fps.dtype == np.int64
    assert math.isnan(roc_auc(np.array([], bool), np.array([])))
    with pytest.raises(ValueError) as e:
        roc_counts(np.array([True, False]), np.array([0.1]))
    assert str(e.value) == "labels and scores differ in size: 2 vs 1"
    with pytest.raises(ValueError) as e:
        roc_auc(np.array([True, False]), np.array([0.1, np.nan]))
    assert str(e.value) == "scores contain NaN"


def test_format_table_exact():
    """Columns two spaces apart: the run names left-aligned to the longest (10), each metric
    right-aligned to its head or digits + 3, a missing or NaN value as a dash."""
    rows = {"a": {"action_F1_F": 0.5, "action_mF1": None},
            "longer-run": {"action_F1_F": 1 / 3, "action_mF1": float("nan")}}
    cols = ("action_F1_F", "action_mF1", "reason_F1all")
    assert format_table(rows, cols).splitlines() == [
        "run       " + "  " + "     F" + "  " + " A.mF1" + "  " + "R.F1all",
        "a         " + "  " + " 0.500" + "  " + "     —" + "  " + "      —",
        "longer-run" + "  " + " 0.333" + "  " + "     —" + "  " + "      —",
    ]
    assert format_table(rows, cols, digits=1).splitlines()[2] == \
        "longer-run" + "  " + " 0.3" + "  " + "    —" + "  " + "      —"  # widths 4, 5, 7


def test_reliability_bins_hand_computed():
    """Four bins over [0.5, 1] with edges 0.625, 0.75, 0.875 (exact in binary). Entries (y, p) ->
    confidence, right?, bin: (1, 0.9) 0.9 yes 3; (0, 0.1) 0.9 yes 3; (0, 1.0) 1.0 no 3 (the top
    edge is in the last bin); (1, 0.625) 0.625 yes 1 (an edge starts its bin); (0, 0.3) 0.7 yes 1;
    (1, 0.5) 0.5 no 0 (0.5 is not above 1/2); (0, 0.25) 0.75 yes 2."""
    y = np.array([[1, 0, 0, 1, 0, 1, 0]])  # any shape
    p = [[0.9, 0.1, 1.0, 0.625, 0.3, 0.5, 0.25]]
    bins = reliability_bins(y, p, n_bins=4)
    assert set(bins) == {"edges", "confidence", "accuracy", "count"}
    assert bins["edges"].tolist() == [0.5, 0.625, 0.75, 0.875, 1.0]
    assert bins["count"].tolist() == [1, 2, 1, 3]
    np.testing.assert_allclose(bins["accuracy"], [0.0, 1.0, 1.0, 2 / 3])
    np.testing.assert_allclose(bins["confidence"], [0.5, (0.625 + 0.7) / 2, 0.75, 2.8 / 3])


def test_reliability_bins_default_ten_bins_leave_empty_bins_nan():
    """Confidences 0.52 (bin 0, right), 0.97 twice (bin 9, right), 0.66 (bin 3, wrong)."""
    bins = reliability_bins(np.array([1, 1, 0, 0]), np.array([0.52, 0.97, 0.03, 0.66]))
    np.testing.assert_allclose(bins["edges"], np.linspace(0.5, 1.0, 11))
    assert bins["count"].tolist() == [1, 0, 0, 1, 0, 0, 0, 0, 0, 2]
    nan = float("nan")
    np.testing.assert_allclose(bins["accuracy"], [1, nan, nan, 0, nan, nan, nan, nan, nan, 1])
    np.testing.assert_allclose(bins["confidence"],
                               [0.52, nan, nan, 0.66, nan, nan, nan, nan, nan, 0.97])
    # empty top bins are still there: one entry per array and bin
    low = reliability_bins(np.array([1]), np.array([0.61]))
    assert low["count"].tolist() == [0, 0, 1, 0, 0, 0, 0, 0, 0, 0]
    assert low["accuracy"].shape == low["confidence"].shape == (10,)
    assert low["accuracy"][2] == 1.0 and low["confidence"][2] == pytest.approx(0.61)


def test_ece_bin_edges_and_the_last_bin():
    """Confidences 0.72 (bin 4, wrong), 0.75 (an edge: bin 5, right), 0.87 (bin 7), 0.92 (bin 8)
    and 1.0 (wrong, the top edge: bin 9), each alone in its bin: ECE = (0.72 + 0.25 + 0.13 + 0.08
    + 1) / 5. Binning 0.75 below its edge, shifting a bin, merging the last two or dropping the top
    edge each changes it."""
    y = np.array([1, 1, 0, 1, 1])
    p = np.array([0.75, 0.28, 1.0, 0.87, 0.92])
    assert ece(y, p) == pytest.approx(2.18 / 5)


def test_edges_of_small_inputs():
    fpr, tpr = roc_points(np.array([], bool), np.array([]))
    assert fpr.tolist() == [0.0] and tpr.tolist() == [0.0]
    one = risk_coverage(np.array([1]), np.array([0.3]))
    assert one["coverage"].tolist() == [1.0] and one["risk"].tolist() == [1.0]
    assert one["aurc"] == 1.0
    # _divide broadcasts a scalar operand either way
    assert _divide(np.array([1.0, 2.0]), np.array(2.0)).tolist() == [0.5, 1.0]
    assert _divide(np.array(2.0), np.array([0.0, 4.0])).tolist() == [0.0, 0.5]


def test_f1_and_samples_prf_read_float_labels_as_bool():
    """Column F1: (2 x 1) / (2 + 1) twice; per image (P, R, F1): (1/2, 1, 2/3), (1, 1/2, 2/3)."""
    y = np.array([[1.0, 0.0], [1.0, 1.0]])
    yhat = np.array([[1.0, 1.0], [0.0, 1.0]])
    np.testing.assert_allclose(f1_per_label(y, yhat), [2 / 3, 2 / 3])
    assert samples_prf(y, yhat) == pytest.approx((0.75, 0.75, 2 / 3))
