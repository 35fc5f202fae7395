"""Exact values for the ablation's pure parts (pipelines/ablate.py): per-image F1 at the
threshold, the bootstrap on no images, and the printed tables character for character."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from bddoia_tools.pipelines.ablate import (
    CI_METRICS,
    TABLE_COLUMNS,
    format_tables,
    paired_bootstrap,
    per_image_f1,
)

HEAD = ("Test, mean ± sd over {n} seed(s) (actions F, S, L, R, mF1, F1all; explanations mF1, "
        "F1all):")
COLUMNS = (" " * 24 + "             F             S             L             R           mF1"
           "         F1all      expl mF1    expl F1all")
CI_HEAD = "Paired bootstrap over test images (same seeds), variant − control, 95 % CI:"


def summary_row(variant, row, n_seeds, base, sd, deltas=(math.nan, math.nan)):
    """Means base, base + 0.01, ... over the table columns, one sd; CI [d - 0.01, d + 0.02]."""
    r = {"variant": variant, "row": row, "n_seeds": n_seeds}
    for k, (col, _) in enumerate(TABLE_COLUMNS):
        r[f"{col}_mean"], r[f"{col}_sd"] = base + k / 100, sd
    for metric, d in zip(CI_METRICS, deltas, strict=True):
        r[f"delta_{metric}"], r[f"ci_lo_{metric}"], r[f"ci_hi_{metric}"] = d, d - 0.01, d + 0.02
    return r


def test_per_image_f1_at_the_threshold():
    # p = 0.5 is not above 1/2: image 0 predicts nothing (F1 0), image 1 predicts label 0 only
    y = np.array([[1, 0], [0, 1]])
    assert per_image_f1(y, np.array([[0.5, 0.2], [0.7, 0.5]])).tolist() == [0.0, 0.0]
    assert per_image_f1(y, np.array([[0.5, 0.2], [0.7, 0.51]])).tolist() == [0.0, 2 / 3]


def test_paired_bootstrap_of_no_images_is_nan():
    assert all(math.isnan(x) for x in paired_bootstrap(np.zeros((2, 0)), np.zeros((2, 0))))


def test_format_tables_exact():
    """Phase 1 (one seed: no sd) with both CIs; the control (no CI line); a variant whose action
    CI is missing (only its explanation CI is printed)."""
    s = pd.DataFrame([summary_row("phase1", "P1", 1, 0.5, math.nan, (-0.1, 0.05)),
                      summary_row("control", "C", 2, 0.6, 0.012),
                      summary_row("rw", "RW", 2, 0.7, 0.02, (math.nan, 0.031))])
    assert format_tables(s).split("\n") == [
        HEAD.format(n=2),
        COLUMNS,
        "P1                               0.500         0.510         0.520         0.530"
        "         0.540         0.550         0.560         0.570",
        "C                        0.600 ± 0.012 0.610 ± 0.012 0.620 ± 0.012 0.630 ± 0.012"
        " 0.640 ± 0.012 0.650 ± 0.012 0.660 ± 0.012 0.670 ± 0.012",
        "RW                       0.700 ± 0.020 0.710 ± 0.020 0.720 ± 0.020 0.730 ± 0.020"
        " 0.740 ± 0.020 0.750 ± 0.020 0.760 ± 0.020 0.770 ± 0.020",
        "",
        CI_HEAD,
        "P1                      action_F1all -0.100 [-0.110, -0.080]   "
        "reason_F1all +0.050 [+0.040, +0.070]",
        "RW                      reason_F1all +0.031 [+0.021, +0.051]",
    ]


def test_format_tables_of_an_empty_summary():
    assert format_tables(pd.DataFrame([summary_row("rw", "RW", 3, 0.7, 0.02)]).iloc[0:0]) == \
        "\n".join([HEAD.format(n=0), COLUMNS, "", CI_HEAD])


def test_summarise_bootstraps_2000_times_by_default():
    from bddoia_tools.pipelines.ablate import summarise

    names = [f"img{k}" for k in range(10)]
    gain = np.random.default_rng(1).normal(0.0, 0.2, 10)
    table = pd.DataFrame([{"variant": v, "seed": 0, **{c: 0.5 for c, _ in TABLE_COLUMNS}}
                          for v in ("control", "all")])
    images = pd.concat([pd.DataFrame({"variant": v, "seed": 0, "file_name": names,
                                      "action_f1": 0.5 + (gain if v == "all" else 0.0),
                                      "reason_f1": 0.2}) for v in ("control", "all")])
    ci = summarise(table, images).set_index("variant").loc["all", "ci_lo_action_F1all"]
    want = paired_bootstrap(0.5 + gain[None, :], np.full((1, 10), 0.5), 2000)[1]
    assert ci == want and ci != paired_bootstrap(0.5 + gain[None, :], np.full((1, 10), 0.5),
                                                 2001)[1]
