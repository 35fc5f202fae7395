"""Phase-2 weights (HRI '24 RW as the paper reads): only uncertain images are reweighted,
likely mislabeled ones never up; each weight's rule and evidence; normalised to mean 1."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from bddoia_tools.pipelines.audit.config import AuditRules
from bddoia_tools.pipelines.audit.schema import (
    REWEIGHTING_SCHEMA,
    RULE_DEFAULT,
    RULE_HIGH_ENTROPY,
    RULE_MISLABELED,
    RULE_UNCERTAIN_RIGHT,
    RULE_WRONG,
    STR,
)
from bddoia_tools.pipelines.noise_scores import mislabel_label_scores


def normalise_weights(raw: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Scale ``raw`` (> 0) to mean 1, clipped to ``[lo, hi]``: ``clip(c·raw, lo, hi)`` with the
    one scale c that gives mean 1 (to float precision for ``lo <= 1 <= hi``; otherwise all
    weights end at the bound on the side of 1). Returns float64."""
    w = np.asarray(raw, dtype=np.float64)
    if w.size == 0:
        return w
    w = w / w.mean()
    if w.min() >= lo and w.max() <= hi:
        return w
    # the mean of clip(c·w) rises with c from lo (c_lo: all at lo) to hi (c_hi: all at hi):
    # bisect for where it crosses 1 (100 halvings reach the float resolution of c)
    c_lo, c_hi = lo / w.max(), hi / w.min()
    for _ in range(100):
        c = 0.5 * (c_lo + c_hi)
        if np.clip(c * w, lo, hi).mean() < 1.0:
            c_lo = c
        else:
            c_hi = c
    return np.clip(c_hi * w, lo, hi)


def confident_contradiction(y: np.ndarray, alpha: np.ndarray, beta: np.ndarray,
                            scope_idx: list[int], level: float,
                            dyn_confidence: np.ndarray | None = None,
                            dynamics_weight: float = 0.0) -> np.ndarray:
    """``(N, L)`` bool: where the model confidently contradicts an annotation that RW's rule
    reads (an image is flagged when any of its labels is) — a label of ``scope_idx`` (the audit's scope, the labels of ``wrong`` and
    ``u_score``) whose mislabel score m (the ``likely_mislabeled`` kind's per-label m: the Beta
    mass on the other side of 1/2 from the annotation, blended with training dynamics where
    recorded; :func:`bddoia_tools.pipelines.noise_scores.mislabel_label_scores`) is at least ``level``.

    The ``likely_mislabeled`` ranking itself fires at m > 0.5 on any of the 25 labels: with a
    model that is wrong somewhere on most images, that is most images (93-99 % of train in
    docs/BENCHMARKS.md, "Reweighting of the planted label errors"), so RW would down-weight
    nearly everything. RW needs the confident, in-scope part of it.
    """
    m = mislabel_label_scores(np.asarray(y), np.asarray(alpha), np.asarray(beta),
                              dyn_confidence, dynamics_weight)
    in_scope = np.zeros(m.shape[-1], dtype=bool)
    in_scope[scope_idx] = True
    return (m >= level) & in_scope


def reweight(
    wrong: np.ndarray, uncertain: np.ndarray, high_entropy: np.ndarray, rules: AuditRules,
    mislabeled: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Phase-2 weights (HRI '24 RW, as the paper reads) and the rule that set each.

    Only images whose ``u_score`` passes the u threshold (``uncertain``) are reweighted. The
    first rule that applies sets the raw weight:

    1. ``mislabeled_down``: the model confidently contradicts the annotation (``mislabeled``:
       :func:`confident_contradiction` at ``rules.mislabeled_mass``, any label)
       -> ``weight_mislabeled`` (``rules.mislabeled = "down"``) or 0
       (``"exclude"``), whatever its uncertainty: RW never pushes on an annotation the model
       confidently contradicts;
    2. ``default`` (1): not uncertain (a wrong but confident prediction is not up-weighted);
    3. ``high_entropy_down``: uncertain with very high data entropy -> ``weight_high_entropy``;
    4. ``wrong_up``: uncertain and wrongly predicted -> ``weight_wrong``;
    5. ``uncertain_right_up``: uncertain and right -> ``weight_uncertain_right``.

    The non-zero raw weights are then normalised to mean 1 over those rows and clipped
    (:func:`normalise_weights`); excluded images keep weight 0.

    Returns:
        ``(weight float32 (N,), rule object (N,))``.
    """
    wrong, uncertain, high = (np.asarray(a, dtype=bool) for a in (wrong, uncertain, high_entropy))
    mis = (np.zeros(len(wrong), dtype=bool) if mislabeled is None
           else np.asarray(mislabeled, dtype=bool))
    rule = np.full(len(wrong), RULE_DEFAULT, dtype=object)
    raw = np.ones(len(wrong))
    w_mis = 0.0 if rules.mislabeled == "exclude" else rules.weight_mislabeled
    for sel, name, value in (  # later entries take precedence
        (uncertain & ~wrong, RULE_UNCERTAIN_RIGHT, rules.weight_uncertain_right),
        (uncertain & wrong, RULE_WRONG, rules.weight_wrong),
        (uncertain & high, RULE_HIGH_ENTROPY, rules.weight_high_entropy),
        (mis, RULE_MISLABELED, w_mis),
    ):
        rule[sel], raw[sel] = name, value
    keep = raw > 0
    w = np.zeros(len(raw))
    w[keep] = normalise_weights(raw[keep], rules.weight_min, rules.weight_max)
    return w.astype(np.float32), rule


def reweight_evidence(img: dict[str, np.ndarray], u_thr: float, h_thr: float,
                      contradicted: list[str] | None = None) -> list[str]:
    """One line per image: the numbers its rule was decided on (u_score and h_score against
    their thresholds, wrong or right, and the confidently contradicted labels if any)."""
    out = []
    for i in range(len(img["u_score"])):
        u, h = float(img["u_score"][i]), float(img["h_score"][i])
        e = (f"u_score {u:.4f} {'>=' if u >= u_thr else '<'} {u_thr:.4f}; "
             f"h_score {h:.4f} {'>=' if h >= h_thr else '<'} {h_thr:.4f}; "
             f"{'wrong' if img['wrong'][i] else 'right'}")
        if contradicted is not None and contradicted[i]:
            e += f"; confident disagreement on {contradicted[i]}"
        out.append(e)
    return out


def reweighting_table(split: str, file_names: np.ndarray, weight: np.ndarray,
                      rule: np.ndarray, evidence: list[str] | None = None) -> pa.Table:
    return pa.table(
        {
            "split": pa.array([split] * len(file_names), STR),
            "file_name": pa.array(list(file_names), STR),
            "weight": pa.array(weight, pa.float32()),
            "rule": pa.array(list(rule), STR),
            "evidence": pa.array(list(evidence) if evidence is not None
                                 else [""] * len(file_names), STR),
        },
        schema=REWEIGHTING_SCHEMA,
    )


