"""Evidential scores at the edges (pipelines/uncertainty.py): the entropy of a near-certain
label keeps its precision (q is passed, not recomputed as 1 - p), the evidence check's bound and
its messages."""

from __future__ import annotations

import numpy as np
import pytest

from bddoia_tools.pipelines.uncertainty import (
    binary_entropy_bits,
    check_evidence,
    evidential_scores,
)


def test_entropy_of_a_near_certain_label_is_not_rounded_to_zero():
    # p = 1 - 1e-17 rounds to 1.0, so 1 - p is 0; q = 1e-17 given separately keeps H > 0
    h = binary_entropy_bits(np.array([1.0]), np.array([1e-17]))
    assert h[0] == pytest.approx(-1e-17 * np.log2(1e-17), rel=1e-9, abs=0)
    s = evidential_scores(np.array([[1e17]]), np.array([[1.0]]))
    assert s.entropy[0, 0] == pytest.approx(-1e-17 * np.log2(1e-17), rel=1e-6, abs=0)
    assert binary_entropy_bits(np.array([1.0]))[0] == 0.0  # without q: 1 - p
    # and the mirror: p = 1e-17 is the small one, q = 1 - 1e-17 rounds to 1.0
    s = evidential_scores(np.array([[1.0]]), np.array([[1e17]]))
    assert s.entropy[0, 0] == pytest.approx(-1e-17 * np.log2(1e-17), rel=1e-6, abs=0)


def test_evidence_check_bound_and_messages():
    one = np.ones((1, 2))
    check_evidence(one * (1.0 - 1e-9), one)  # rounding below 1 is allowed
    with pytest.raises(ValueError) as e:
        check_evidence(one, one * 0.5)
    assert str(e.value) == ("evidence: beta has values below 1 (min 0.5); alpha/beta must be "
                            "evidence + 1")
    with pytest.raises(ValueError) as e:
        check_evidence(one * 0.25, one, "val scores")
    assert str(e.value) == ("val scores: alpha has values below 1 (min 0.25); alpha/beta must "
                            "be evidence + 1")
    with pytest.raises(ValueError) as e:
        check_evidence(one, np.array([[1.0, np.inf]]))
    assert str(e.value) == "evidence: beta has NaN or infinite values"
    with pytest.raises(ValueError) as e:
        check_evidence(one, np.ones((2, 1)))
    assert str(e.value) == "evidence: alpha (1, 2) and beta (2, 1) differ in shape"
    check_evidence(np.ones((0, 25)), np.ones((0, 25)))  # no rows: nothing to check
