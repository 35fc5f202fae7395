"""The rule-violation score of the ambiguity list, against its documented contract: for an
annotation with ``if_code = 1`` and ``then_code = 0``, score = confidence · max(p[then],
1 − p[if]). Two planted images each make a different term the larger, so dropping either term
(or taking the smaller) changes a score."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_LABELS
from bddoia_tools.pipelines import audit as A
from bddoia_tools.pipelines.audit.schema import (
    KIND_DUPLICATE_LABEL_CONFLICT,
    KIND_INHERENTLY_AMBIGUOUS,
    KIND_LIKELY_MISLABELED,
    KIND_MODEL_DOES_NOT_KNOW,
    KIND_RULE_VIOLATION,
)

IDX = {c: i for i, c in enumerate(DEFAULT_LABEL_MAP.codes)}
CONFIDENCE = 0.8


def _violations():
    """Three images annotated R3 = 1, A1 = 0 (against the rule R3 ⇒ A1) and one that keeps it.

    - img0: the model backs the missing A1 (p[A1] 0.9) and the annotated R3 (p[R3] 0.9):
      p[then] is the larger term;
    - img1: the model says A1 is right to be 0 (p[A1] 0.1) but doubts R3 (p[R3] 0.2):
      1 − p[if] is the larger term;
    - img2: R3 = 1 and A1 = 1 (no violation);
    - img3: the model is split on both (p 0.5), the two terms tie.
    """
    y = np.zeros((4, N_LABELS), np.int8)
    y[:, IDX["A0"]] = 1
    y[:, IDX["R3"]] = 1
    y[2, IDX["A1"]] = 1
    alpha = np.where(y == 1, 19.0, 1.0)
    beta = np.where(y == 1, 1.0, 19.0)
    a1, r3 = IDX["A1"], IDX["R3"]
    alpha[0, a1], beta[0, a1] = 18.0, 2.0
    alpha[0, r3], beta[0, r3] = 18.0, 2.0
    alpha[1, a1], beta[1, a1] = 2.0, 18.0
    alpha[1, r3], beta[1, r3] = 4.0, 16.0
    alpha[3, a1], beta[3, a1] = 10.0, 10.0
    alpha[3, r3], beta[3, r3] = 10.0, 10.0
    s = A.score_split("train", [f"img{i}" for i in range(4)], y, alpha, beta)
    img = A.image_scores(s, "actions")
    rows, _, _ = A.find_ambiguity(s, img, 0.99, 10.0, scope="actions",
                                  rules=[A.Rule("R3", "A1", CONFIDENCE)])
    return s, {r["file_name"]: r for r in rows if r["kind"] == KIND_RULE_VIOLATION}


def test_rule_violation_score_is_confidence_times_the_larger_term():
    s, viol = _violations()
    p = s.scores.p
    a1, r3 = IDX["A1"], IDX["R3"]
    # the fixture: the terms differ, one way and the other
    np.testing.assert_allclose(p[:2, [a1, r3]], [[0.9, 0.9], [0.1, 0.2]])
    assert sorted(viol) == ["img0", "img1", "img3"]
    assert viol["img0"]["score"] == pytest.approx(CONFIDENCE * 0.9)  # p[then]
    assert viol["img1"]["score"] == pytest.approx(CONFIDENCE * 0.8)  # 1 - p[if]
    assert viol["img3"]["score"] == pytest.approx(CONFIDENCE * 0.5)
    assert viol["img0"]["labels"] == ["R3", "A1"]



# --- every kind's rows, exactly -------------------------------------------------------------

CODES = DEFAULT_LABEL_MAP.codes
U_THR, H_THR = 0.5, 0.6  # the u and h thresholds of the planted split below


def _confident(y):
    """Beta(19, 1) where y = 1 and Beta(1, 19) where y = 0: the model agrees, u = 0.1."""
    return np.where(y == 1, 19.0, 1.0), np.where(y == 1, 1.0, 19.0)


def _planted():
    """Six images of one split, each raising one kind (scope: the four actions).

    - img0 likely mislabeled: m = P(θ on the other side of 1/2) is 1 − 0.5^19 on A1, 0.875 on R7,
      0.820 on R2 (Beta(12, 8): p 0.6 is nearer its annotation than R5's 2/3), 0.75 on R5, exactly
      0.5 on R9 (Beta(2, 2): not past 1/2) and, from the
      training dynamics (confidence 0 on A3, blended half and half), 0.5 + 0.5^20 on A3;
    - img1 inherently ambiguous: u 0.125 on every action, H 1, 1, 0.989, 0.954 bits on A0, A2,
      A3, A1; its recorded E[H] (0.3, 0.35, 0.1 on A0, A2, A3) replaces the model's, A1 has
      none recorded (the model's E[H], 0.9, is the largest);
    - img2 model does not know: u 1, 1, 0.5, 2/3 on A0-A3 (u_score 0.79);
    - img3 model does not know at the threshold: u exactly 0.5 on every action;
    - img4 a duplicate conflict on A0, A1, R2 and R4 (p[R2] 0.3, the rest confident);
    - img5 annotated R3, R5, R6, R8 = 1 and every action 0 (four learned rules broken).
    """
    from bddoia_tools.pipelines.dynamics import Dynamics

    n = 6
    y = np.zeros((n, N_LABELS), np.int8)
    y[0, [IDX["A1"], IDX["R7"]]] = 1
    y[4, IDX["A0"]] = 1
    y[5, [IDX[c] for c in ("R3", "R5", "R6", "R8")]] = 1
    alpha, beta = _confident(y)
    for i, code, a, b in [(0, "A1", 1, 19), (0, "R2", 12, 8), (0, "R5", 2, 1), (0, "R7", 1, 3),
                          (0, "R9", 2, 2),
                          (1, "A0", 8, 8), (1, "A2", 8, 8), (1, "A3", 7, 9), (1, "A1", 6, 10),
                          (2, "A0", 1, 1), (2, "A1", 1, 1), (2, "A2", 2, 2), (2, "A3", 1.5, 1.5),
                          (3, "A0", 2, 2), (3, "A1", 2, 2), (3, "A2", 2, 2), (3, "A3", 2, 2),
                          (4, "R2", 3, 7)]:
        alpha[i, IDX[code]], beta[i, IDX[code]] = a, b
    s = A.score_split("train", [f"img{i}" for i in range(n)], y, alpha, beta)
    conf = np.full((n, N_LABELS), np.nan)
    conf[0, IDX["A3"]] = 0.0
    eh = np.full((n, N_LABELS), np.nan)
    eh[1, :4] = [0.3, np.nan, 0.35, 0.1]
    nan = np.full((n, N_LABELS), np.nan)
    dyn = Dynamics(conf, nan, nan, nan, eh, np.zeros(n, np.int64))
    return replace(s, fold=np.array([-1, 0, 1, 2, 3, 4], np.int16), dynamics=dyn)


CONFLICTS = {
    ("test", "img1"): A.DuplicateConflict("test", "img1", ("A0",), ("train/img1",)),
    ("train", "img4"): A.DuplicateConflict(
        "train", "img4", ("A0", "A1", "R2", "R4"),
        ("test/c.jpg", "val/a.jpg", "val/b.jpg", "val/d.jpg")),
    ("train", "nope.jpg"): A.DuplicateConflict("train", "nope.jpg", ("A0",), ("val/x.jpg",)),
}
RULES = [A.Rule("R3", "A1", 0.8), A.Rule("R5", "A2", 0.9), A.Rule("R6", "A3", 0.7),
         A.Rule("R8", "A0", 0.6), A.Rule("R10", "A0", 0.99)]  # the last one is kept
FLAGGED = {("test", "img0"): ("A0",), ("train", "img3"): ("R3", "A1", "Q9"),
           ("train", "nope.jpg"): ("A0",)}


def _lab(s, i, code):
    j = IDX[code]
    return f"{code}: y={int(s.y[i, j])} p={s.scores.p[i, j]:.3f} u={s.scores.u[i, j]:.3f}"


def _row(i, kind, score, labels, detail, fold):
    return {"split": "train", "file_name": f"img{i}", "kind": kind, "score": score,
            "labels": labels, "fold": fold, "detail": detail, "review_score": score,
            "evidence": kind}


def _same_rows(rows, expected):
    assert [sorted(r) for r in rows] == [sorted(e) for e in expected]
    for r, e in zip(rows, expected, strict=True):
        assert {k: v for k, v in r.items() if k not in ("score", "review_score")} == \
            {k: v for k, v in e.items() if k not in ("score", "review_score")}
        assert (r["score"], r["review_score"]) == pytest.approx((e["score"],
                                                                 e["review_score"]), abs=1e-12)


def test_every_kind_exact_rows_folds_and_flags():
    from bddoia_tools.pipelines.noise_scores import mislabel_label_scores, softmax_pool

    s = _planted()
    img = A.image_scores(s, "actions")
    rows, lm, amb = A.find_ambiguity(s, img, U_THR, H_THR, scope="actions", conflicts=CONFLICTS,
                                     rules=RULES, flagged_inconsistent=FLAGGED, temperature=0.2,
                                     dynamics_weight=0.5)
    sc, m = s.scores, mislabel_label_scores(s.y, s.alpha, s.beta, s.dynamics.confidence, 0.5)
    assert m[0, IDX["A3"]] == pytest.approx(0.5 + 0.5 ** 20, abs=1e-15)
    assert lm.dtype == amb.dtype == bool
    assert lm.tolist() == [True] + [False] * 5 and amb.tolist() == [False, True] + [False] * 4

    def ctx(i, codes):
        return "; ".join(f"{_lab(s, i, c)} P(other)={m[i, IDX[c]]:.3f}" for c in codes)

    def eh(c):
        return f"{c}: E[H]={s.dynamics.expected_entropy[1, IDX[c]]:.3f} p={sc.p[1, IDX[c]]:.3f}"

    def ui(i, c):
        return f"{c}: u={sc.u[i, IDX[c]]:.3f} MI={sc.mutual_info[i, IDX[c]]:.4f}"

    p4 = sc.p[4, [IDX[c] for c in ("A0", "A1", "R2", "R4")]]
    dup_score = 0.5 + 0.5 * float(np.mean(np.abs(np.array([1, 0, 0, 0]) - p4)))
    assert dup_score == pytest.approx(0.5 + 0.5 * (0.05 + 0.05 + 0.3 + 0.05) / 4)
    sup = {k: r.confidence * max(sc.p[5, IDX[r.then_code]], 1 - sc.p[5, IDX[r.if_code]])
           for k, r in enumerate(RULES)}

    def rv(k):
        r = RULES[k]
        return (f"{r.if_code}=1 but {r.then_code}=0 (rule confidence {r.confidence:.3f}; model "
                f"p[{r.then_code}]={sc.p[5, IDX[r.then_code]]:.3f}, "
                f"p[{r.if_code}]={sc.p[5, IDX[r.if_code]]:.3f})")

    _same_rows(rows, [
        _row(0, KIND_LIKELY_MISLABELED, float(softmax_pool(m[:1], 0.2)[0]),
             ["A1", "R7", "R2", "R5", "A3"], ctx(0, ["A1", "R7", "R2"]), None),
        _row(1, KIND_INHERENTLY_AMBIGUOUS, sc.expected_entropy[1, IDX["A1"]],
             ["A0", "A2", "A3", "A1"],
             f"h_score={img['h_score'][1]:.3f} bits >= 0.600 with u_score="
             f"{img['u_score'][1]:.3f} < 0.500; " + "; ".join(eh(c) for c in ("A0", "A2", "A3")),
             0),
        _row(2, KIND_MODEL_DOES_NOT_KNOW, img["u_score"][2], ["A0", "A1", "A3", "A2"],
             f"u_score={img['u_score'][2]:.3f} >= 0.500; "
             + "; ".join(ui(2, c) for c in ("A0", "A1", "A3")), 1),
        _row(3, KIND_MODEL_DOES_NOT_KNOW, 0.5, ["A0", "A1", "A2", "A3"],
             "u_score=0.500 >= 0.500; " + "; ".join(ui(3, c) for c in ("A0", "A1", "A2")), 2),
        _row(4, KIND_DUPLICATE_LABEL_CONFLICT, dup_score, ["A0", "A1", "R2", "R4"],
             "differs from test/c.jpg, val/a.jpg, val/b.jpg and 1 more; "
             + "; ".join(_lab(s, 4, c) for c in ("A0", "A1", "R2")), 3),
        # the broken rules by the model's support for a fix: R5 => A2 first
        _row(5, KIND_RULE_VIOLATION, sup[1], ["R5", "A2", "R3", "A1", "R6", "A3", "R8", "A0"],
             "; ".join(rv(k) for k in (1, 0, 2)), 4),
    ])
    assert img["u_score"][3] == 0.5 and sup[1] > sup[0] > sup[2] > sup[3]
    assert 0.35 < sc.expected_entropy[1, IDX["A1"]] < 1.0

    # without a rule table, the clean step's inconsistent_labels flags stand in (score 0.5)
    rows, _, _ = A.find_ambiguity(s, img, U_THR, H_THR, scope="actions",
                                  flagged_inconsistent=FLAGGED)
    viol = [r for r in rows if r["kind"] == KIND_RULE_VIOLATION]
    _same_rows(viol, [_row(3, KIND_RULE_VIOLATION, 0.5, ["R3", "A1"],
                           "flagged inconsistent_labels by bddoia clean (no rule table found)",
                           2)])


def test_fused_rows_carry_the_fused_score_and_evidence():
    from bddoia_tools.pipelines.noise_scores import mislabel_label_scores

    s = _planted()
    img = A.image_scores(s, "actions")
    score = np.array([0.6, 0.5, 0.2, 0.1, 0.7, 0.3])
    fused = A.Fused(score, [f"evidence {i}" for i in range(6)], np.zeros(6, np.int64))
    # the blended dynamics put img0's A3 past 1/2 (m), but p there agrees with the annotation
    rows, lm, _ = A.find_ambiguity(s, img, U_THR, H_THR, scope="actions", fused=fused,
                                   dynamics_weight=0.5)
    # at the default threshold 1/2, a score of exactly 1/2 is in
    assert lm.tolist() == [True, True, False, False, True, False]
    got = [(r["file_name"], r["kind"], r["labels"], r["score"], r["review_score"], r["evidence"])
           for r in rows]
    assert got == [
        # the labels where p is on the other side of 1/2, the worst first
        ("img0", KIND_LIKELY_MISLABELED, ["A1", "R7", "R5", "R2"], 0.6, 0.6, "evidence 0"),
        # none past 1/2 (p[A0] = p[A2] = 1/2 exactly): the worst, the first of a tie
        ("img1", KIND_LIKELY_MISLABELED, ["A0"], 0.5, 0.5, "evidence 1"),
        ("img4", KIND_LIKELY_MISLABELED, ["R2"], 0.7, 0.7, "evidence 4"),
        ("img1", KIND_INHERENTLY_AMBIGUOUS, ["A0", "A2", "A3", "A1"],
         s.scores.expected_entropy[1, IDX["A1"]], 0.5, "evidence 1"),
        ("img2", KIND_MODEL_DOES_NOT_KNOW, ["A0", "A1", "A3", "A2"],
         pytest.approx(img["u_score"][2]), 0.2, "evidence 2"),
        ("img3", KIND_MODEL_DOES_NOT_KNOW, ["A0", "A1", "A2", "A3"], 0.5, 0.1, "evidence 3"),
    ]
    m = mislabel_label_scores(s.y, s.alpha, s.beta)  # no dynamics weight: the Beta mass alone
    assert rows[0]["detail"] == "; ".join(f"{_lab(s, 0, c)} P(other)={m[0, IDX[c]]:.3f}"
                                          for c in ("A1", "R7", "R5"))


def test_a_label_at_the_threshold_counts_and_a_flag_without_one_names_the_largest():
    """Image scores handed in that no single label reaches: the largest label is named (the
    first of a tie); a label exactly at the threshold counts."""
    y = np.zeros((3, N_LABELS), np.int8)
    alpha, beta = _confident(y)
    alpha[0, [1, 2]], beta[0, [1, 2]] = 6.0, 14.0  # H 0.881 on A1 and A2
    alpha[2, [0, 1]], beta[2, [0, 1]] = 8.0, 8.0  # H exactly 1 bit on A0 and A1
    s = A.score_split("val", ["t0", "t1", "t2"], y, alpha, beta)
    img = {"h_score": np.array([1.0, 0.0, 1.0]), "u_score": np.array([0.1, 0.5, 0.125])}
    rows, _, amb = A.find_ambiguity(s, img, 0.5, 1.0, scope="actions")
    assert amb.tolist() == [True, False, True]
    assert [(r["file_name"], r["kind"], r["labels"]) for r in rows] == [
        ("t0", KIND_INHERENTLY_AMBIGUOUS, ["A1"]),
        ("t2", KIND_INHERENTLY_AMBIGUOUS, ["A0", "A1"]),
        ("t1", KIND_MODEL_DOES_NOT_KNOW, ["A0"]),
    ]


def test_an_empty_split_has_no_rows_and_empty_flags():
    s = A.score_split("test", [], np.zeros((0, N_LABELS), np.int8), np.ones((0, N_LABELS)),
                      np.ones((0, N_LABELS)))
    rows, lm, amb = A.find_ambiguity(s, A.image_scores(s, "actions"), U_THR, H_THR,
                                     scope="actions", rules=RULES)
    assert rows == [] and lm.dtype == amb.dtype == bool and lm.shape == amb.shape == (0,)


# --- the manifest's structural evidence -----------------------------------------------------

def _vec(*ones):
    v = [0] * N_LABELS
    for c in ones:
        v[IDX[c]] = 1
    return v[:4], v[4:]


def test_duplicate_conflicts_exact():
    import pandas as pd

    recs = [  # (split, file_name, dup_group, labels)
        ("test", "n.jpg", "g0", None),  # no labels: neither compared nor a member
        ("train", "x.jpg", "g0", _vec("A0")),
        ("train", "y.jpg", "g0", _vec("A0", "A1")),  # differs from x on A1
        ("val", "z.jpg", "g0", _vec("A0", "R5")),  # differs from x on R5, from y on A1 and R5
        ("train", "d.jpg", "g1", _vec("A2")),
        ("train", "e.jpg", "g1", _vec("A2")),  # the same labels: no conflict
        ("train", "f.jpg", None, _vec("A3")),  # in no group
    ]
    m = pd.DataFrame({
        "split": [r[0] for r in recs], "file_name": [r[1] for r in recs],
        "dup_group": [r[2] for r in recs], "keep": [True] * len(recs),
        "actions": [None if r[3] is None else r[3][0] for r in recs],
        "reasons": [None if r[3] is None else r[3][1] for r in recs],
    })
    DC = A.DuplicateConflict
    assert A.duplicate_conflicts(m, CODES) == {
        ("train", "x.jpg"): DC("train", "x.jpg", ("A1", "R5"), ("train/y.jpg", "val/z.jpg")),
        ("train", "y.jpg"): DC("train", "y.jpg", ("A1", "R5"), ("train/x.jpg", "val/z.jpg")),
        ("val", "z.jpg"): DC("val", "z.jpg", ("A1", "R5"), ("train/x.jpg", "train/y.jpg")),
    }
    assert A.duplicate_conflicts(None, CODES) == {}
    assert A.duplicate_conflicts(m.iloc[:0], CODES) == {}


def test_inconsistent_label_flags_exact():
    import pandas as pd

    code = "inconsistent_labels"
    m = pd.DataFrame({
        "split": ["train", "train", "val", "train"],
        "file_name": ["c.jpg", "b.jpg", "a.jpg", "d.jpg"],
        "issues": [["duplicate"], None, ["duplicate", code], [code]],
        "details": [["duplicate: R7"], None,
                    ["duplicate: R9", f"{code}: breaks rule R3 => A1",
                     f"{code}: breaks rule R12 => A2"], None],
    })
    assert A.inconsistent_label_flags(m) == {("val", "a.jpg"): ("R3", "A1", "R12", "A2"),
                                             ("train", "d.jpg"): ()}
    assert A.inconsistent_label_flags(m.iloc[2:3]) == {("val", "a.jpg"): ("R3", "A1", "R12", "A2")}
    # no details column: flagged, with no codes; no issues column: nothing flagged
    assert A.inconsistent_label_flags(m.drop(columns="details")) == {
        ("val", "a.jpg"): (), ("train", "d.jpg"): ()}
    assert A.inconsistent_label_flags(m.drop(columns="issues")) == {}
    assert A.inconsistent_label_flags(None) == {}


def test_ambiguity_table_order_ties_and_schema():
    """rank: review_score desc, then the kind's score desc, kind order, release order of the
    split (an unknown split last), file name; kind_rank: the kind's own score."""
    def r(split, name, kind, score, review):
        return {"split": split, "file_name": name, "kind": kind, "score": score, "labels": [],
                "fold": None, "detail": "", "review_score": review, "evidence": kind}

    rows = [r("zz", "a", KIND_MODEL_DOES_NOT_KNOW, 0.5, 0.5),
            r("test", "a", KIND_MODEL_DOES_NOT_KNOW, 0.5, 0.5),
            r("val", "a", KIND_MODEL_DOES_NOT_KNOW, 0.5, 0.5),
            r("train", "b", KIND_MODEL_DOES_NOT_KNOW, 0.5, 0.5),
            r("train", "a", KIND_MODEL_DOES_NOT_KNOW, 0.5, 0.5),
            r("train", "c", KIND_INHERENTLY_AMBIGUOUS, 0.2, 0.9),
            r("train", "d", KIND_INHERENTLY_AMBIGUOUS, 0.8, 0.9),
            r("train", "e", KIND_MODEL_DOES_NOT_KNOW, 0.9, 0.1)]
    t = A.ambiguity_table(rows)
    assert t.schema.equals(A.AMBIGUITY_SCHEMA)
    got = list(zip(t["rank"].to_pylist(), t["kind_rank"].to_pylist(), t["split"].to_pylist(),
                   t["file_name"].to_pylist(), strict=True))
    assert got == [(1, 1, "train", "d"), (2, 2, "train", "c"),
                   (3, 2, "train", "a"), (4, 3, "train", "b"), (5, 4, "val", "a"),
                   (6, 5, "test", "a"), (7, 6, "zz", "a"), (8, 1, "train", "e")]


def test_likely_mislabeled_at_the_float_tie_bound_and_ties_in_index_order():
    """m past 1/2 means more than 0.5 + 1e-9; with the dynamics weighted fully, m = 1 − c
    exactly, so a mass can sit at the bound or just inside it. Labels of equal m (or p) are
    listed in label order, also where an unstable sort would reorder them (5 ties in 25)."""
    from bddoia_tools.pipelines.dynamics import Dynamics

    y = np.zeros((3, N_LABELS), np.int8)
    alpha, beta = _confident(y)
    ties = [IDX[c] for c in ("R1", "R5", "R7", "R10")]
    alpha[2, ties], beta[2, ties] = 2.0, 1.0  # m 0.75, p 2/3 on each
    alpha[2, IDX["A2"]], beta[2, IDX["A2"]] = 19.0, 1.0  # m and p 0.95 on A2
    s = A.score_split("train", ["u0", "u1", "u2"], y, alpha, beta)
    bound = 0.5 + 1e-9
    conf = np.full((3, N_LABELS), np.nan)
    conf[0, IDX["A0"]] = 0.1  # m 0.9: flags u0
    conf[0, IDX["A1"]] = 1.0 - (0.5 + 5e-10)  # inside the bound: not named
    conf[1, IDX["A0"]] = 1.0 - bound  # at the bound: u1 is not flagged
    nan = np.full((3, N_LABELS), np.nan)
    s = replace(s, dynamics=Dynamics(conf, nan, nan, nan, nan, np.zeros(3, np.int64)))
    assert 1.0 - conf[1, IDX["A0"]] == bound
    img = A.image_scores(s, "actions")
    rows, lm, _ = A.find_ambiguity(s, img, 0.99, 10.0, scope="actions", dynamics_weight=1.0)
    assert lm.tolist() == [True, False, True]
    assert [(r["file_name"], r["labels"]) for r in rows] == [
        ("u0", ["A0"]), ("u2", ["A2", "R1", "R5", "R7", "R10"])]
    fused = A.Fused(np.array([0.0, 0.0, 0.9]), ["", "", "e"], np.zeros(3, np.int64))
    rows, _, _ = A.find_ambiguity(s, img, 0.99, 10.0, scope="actions", fused=fused)
    assert [(r["file_name"], r["labels"]) for r in rows] == [
        ("u2", ["A2", "R1", "R5", "R7", "R10"])]


def test_duplicate_conflict_with_three_members_names_them_all():
    s = _planted()
    c = {("train", "img4"): A.DuplicateConflict("train", "img4", ("R2",),
                                                ("val/a.jpg", "val/b.jpg", "val/c.jpg"))}
    rows, _, _ = A.find_ambiguity(s, A.image_scores(s, "actions"), U_THR, H_THR,
                                  scope="actions", conflicts=c)
    dup = [r["detail"] for r in rows if r["kind"] == KIND_DUPLICATE_LABEL_CONFLICT]
    assert dup == [f"differs from val/a.jpg, val/b.jpg, val/c.jpg; {_lab(s, 4, 'R2')}"]


def test_broken_rules_of_equal_support_keep_the_rule_order():
    """20 rules R0..R19 => A0, all broken: R1 and R4 (confidence 0.95) first, then the 18 of
    equal support (confidence 0.9) in rule order (an unstable sort reorders this run)."""
    y = np.zeros((1, N_LABELS), np.int8)
    reasons = [f"R{k}" for k in range(20)]
    y[0, [IDX[c] for c in reasons]] = 1
    alpha, beta = _confident(y)
    s = A.score_split("train", ["r"], y, alpha, beta)
    rules = [A.Rule(c, "A0", 0.95 if c in ("R1", "R4") else 0.9) for c in reasons]
    rows, _, _ = A.find_ambiguity(s, A.image_scores(s, "actions"), 0.99, 10.0, scope="actions",
                                  rules=rules)
    (row,) = rows
    rest = [c for c in reasons if c not in ("R1", "R4")]
    assert row["labels"] == ["R1", "A0", "R4", *rest]
    assert row["detail"].startswith("R1=1 but A0=0") and "; R0=1 but A0=0" in row["detail"]
