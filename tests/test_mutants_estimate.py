"""Exact edges of the expected label-error count: probabilities of exactly 0 and 1 are
accepted, the sum is taken in double precision, and the refusal says what is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from bddoia_tools.pipelines.audit.estimate import ErrorEstimate, estimate_label_errors


def test_zero_and_one_are_probabilities():
    assert estimate_label_errors(np.array([0.0, 1.0, 1.0])) == ErrorEstimate(2, 2.0)


def test_half_precision_scores_are_summed_in_double():
    """3,000 scores of float16(0.1) = 0.0999755859375 sum to 299.9267578125 exactly in double
    precision; a float16 sum lands on a multiple of 0.25 or worse."""
    est = estimate_label_errors(np.full(3000, 0.1, np.float16))
    assert est.expected == 3000 * 0.0999755859375 and est.images == 300


@pytest.mark.parametrize("bad", [[0.5, 1.5], [-0.1], [np.nan], [np.inf]])
def test_refusal_message(bad):
    with pytest.raises(ValueError) as info:
        estimate_label_errors(np.array(bad))
    assert str(info.value) == "review scores must be probabilities in [0, 1]"
