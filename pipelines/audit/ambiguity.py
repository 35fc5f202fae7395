"""The ranked list of annotations to look at: likely mislabeled, inherently ambiguous scenes,
scenes the model does not know, duplicate groups with conflicting labels and learned-rule
violations (docs/AUDIT.md "Ambiguity kinds")."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_LABELS, LabelMap, label_vector
from bddoia_tools.pipelines.audit.fusion import Fused, rule_violation_matrix
from bddoia_tools.pipelines.audit.schema import (
    AMBIGUITY_KINDS,
    AMBIGUITY_SCHEMA,
    KIND_DUPLICATE_LABEL_CONFLICT,
    KIND_INHERENTLY_AMBIGUOUS,
    KIND_LIKELY_MISLABELED,
    KIND_MODEL_DOES_NOT_KNOW,
    KIND_RULE_VIOLATION,
    SCOPES,
)
from bddoia_tools.pipelines.audit.scores import ScoredSplit
from bddoia_tools.pipelines.noise_scores import (
    DEFAULT_DYNAMICS_WEIGHT,
    DEFAULT_TEMPERATURE,
    mislabel_label_scores,
    softmax_pool,
)
from bddoia_tools.rules import LABEL_CODE, Rule
from bddoia_tools.schema import SPLIT_ORDER, Issue


@dataclass(frozen=True)
class DuplicateConflict:
    """An audited image whose duplicate group (from the manifest) has other labels."""

    split: str
    file_name: str
    labels: tuple[str, ...]  # codes on which some member disagrees with this image
    members: tuple[str, ...]  # "split/file_name" of the disagreeing members


def duplicate_conflicts(manifest: Any, codes: Sequence[str]) -> dict[tuple[str, str], DuplicateConflict]:
    """For each record of a duplicate group, the labels its group members disagree on.

    Args:
        manifest: the clean manifest DataFrame (``split, file_name, dup_group, actions,
            reasons``).
        codes: the 25 label codes.

    Returns:
        ``{(split, file_name): DuplicateConflict}`` for records with a conflict.
    """
    if manifest is None or len(manifest) == 0:
        return {}
    m = manifest[manifest["dup_group"].notna()]
    out: dict[tuple[str, str], DuplicateConflict] = {}
    for _, g in m.groupby("dup_group", sort=True):
        vecs = []
        for row in g.itertuples(index=False):
            vec = label_vector(row.actions, row.reasons)
            vecs.append((str(row.split), str(row.file_name), vec))
        for split, fname, vec in vecs:
            if vec is None:
                continue
            diff: set[int] = set()
            members = []
            for s2, f2, v2 in vecs:
                if v2 is None or (s2, f2) == (split, fname):
                    continue
                d = {i for i in range(N_LABELS) if v2[i] != vec[i]}
                if d:
                    diff |= d
                    members.append(f"{s2}/{f2}")
            if diff:
                out[(split, fname)] = DuplicateConflict(
                    split, fname, tuple(codes[i] for i in sorted(diff)), tuple(sorted(members))
                )
    return out


def inconsistent_label_flags(manifest: Any) -> dict[tuple[str, str], tuple[str, ...]]:
    """Records the clean step flagged ``inconsistent_labels``, with the codes its detail names."""
    if manifest is None or len(manifest) == 0 or "issues" not in manifest.columns:
        return {}
    out = {}
    code = Issue.INCONSISTENT_LABELS.value
    for row in manifest.itertuples(index=False):
        issues = list(row.issues) if row.issues is not None else []
        if code not in issues:
            continue
        raw = getattr(row, "details", None)  # a numpy array when read from Parquet
        details = list(raw) if raw is not None else []
        text = " ".join(d for d in details if str(d).startswith(code))
        out[(str(row.split), str(row.file_name))] = tuple(dict.fromkeys(LABEL_CODE.findall(text)))
    return out


def _fmt_label(codes: Sequence[str], s: ScoredSplit, i: int, j: int) -> str:
    return (f"{codes[j]}: y={int(s.y[i, j])} p={s.scores.p[i, j]:.3f} "
            f"u={s.scores.u[i, j]:.3f}")


def find_ambiguity(
    s: ScoredSplit,
    img: dict[str, np.ndarray],
    u_thr: float,
    h_thr: float,
    *,
    scope: str,
    label_map: LabelMap = DEFAULT_LABEL_MAP,
    conflicts: Mapping[tuple[str, str], DuplicateConflict] | None = None,
    rules: Sequence[Rule] = (),
    flagged_inconsistent: Mapping[tuple[str, str], tuple[str, ...]] | None = None,
    temperature: float = DEFAULT_TEMPERATURE,
    dynamics_weight: float = DEFAULT_DYNAMICS_WEIGHT,
    fused: Fused | None = None,
    mislabel_threshold: float = 0.5,
) -> tuple[list[dict[str, Any]], np.ndarray, np.ndarray]:
    """The ambiguity rows of one split (unranked) and two image flags.

    Every row carries its image's fused ``review_score`` and the ``evidence`` that raised it
    (:mod:`bddoia_tools.pipelines.audit.fusion`; without ``fused``, the kind's own score).

    Kinds (score in [0, 1], higher = look first):

    - ``likely_mislabeled``: with ``fused``, the fused score is at least ``mislabel_threshold``
      (chosen on val); score = the fused score. Without it, some label has m > 0.5; score =
      softmax pooling of m over the 25 labels at ``temperature``. m = P(θ on the other side of
      1/2 from the annotation) under the label's Beta (out of fold where cross-fitted; blended
      with the training dynamics' 1 − confidence by ``dynamics_weight``) orders the labels.
    - ``inherently_ambiguous``: h_score ≥ h_thr while u_score < u_thr — the model has evidence,
      and it is split; score = the largest E[H] (bits) over the scope labels, averaged over the
      fold/epoch records where training dynamics exist.
    - ``model_does_not_know``: u_score ≥ u_thr — little evidence either way; score = u_score.
    - ``duplicate_label_conflict``: the manifest's duplicate group has other labels for the same
      picture; score = 0.5 + 0.5 · mean |y − p| over the conflicting labels (≥ 0.5: one of the
      copies is certainly wrong; higher when the model backs the other copy).
    - ``rule_violation``: the annotation has ``if_code = 1`` and ``then_code = 0`` for a learned
      rule; score = confidence · max(p[then], 1 − p[if]) (the model's support for a fix). Records
      the clean step flagged ``inconsistent_labels`` without a parseable rule score 0.5.

    Returns:
        ``(rows, likely_mislabeled fired (N,) bool, inherently_ambiguous fired (N,) bool)``;
        each row has ``fold`` (the cross-fitting fold that scored the image, or None).
    """
    codes = label_map.codes
    p = s.scores.p
    rows: list[dict[str, Any]] = []

    def add(i: int, kind: str, score: float, labels: Sequence[str], detail: str) -> None:
        fold = None if s.fold is None or s.fold[i] < 0 else int(s.fold[i])
        rows.append({"split": s.split, "file_name": str(s.file_name[i]), "kind": kind,
                     "score": float(score), "labels": list(labels), "fold": fold,
                     "detail": detail,
                     "review_score": float(fused.score[i]) if fused is not None else float(score),
                     "evidence": fused.evidence[i] if fused is not None else kind})

    scope_idx = list(SCOPES[scope])
    # likely mislabeled: per label, the Beta mass on the other side of 1/2 from the annotation
    # (out of fold where cross-fitted), blended with the training dynamics' 1 - confidence where
    # recorded; pooled over all 25 labels by softmax pooling (pipelines.noise_scores)
    m = mislabel_label_scores(s.y, s.alpha, s.beta, s.dyn_confidence, dynamics_weight)
    mask = m > 0.5 + 1e-9  # (N, 25) the evidence favours the other value (not a float tie)
    if fused is not None:
        lm_flag = fused.score >= mislabel_threshold
        lm_score = fused.score
    else:
        lm_flag = mask.any(axis=1)
        lm_score = softmax_pool(m, temperature)
    # the labels of a fused row: where p is on the other side of 1/2 from the annotation (the
    # label quality's view, which needs no Beta parameters), worst first, else the worst one
    doubt = np.abs(s.y - p) if fused is not None else m
    for i in np.nonzero(lm_flag)[0]:
        on = mask[i] if fused is None else doubt[i] > 0.5
        js = [int(j) for j in np.argsort(-doubt[i], kind="stable") if on[j]] or \
            [int(np.argmax(doubt[i]))]
        add(i, KIND_LIKELY_MISLABELED, lm_score[i], [codes[j] for j in js],
            "; ".join(f"{_fmt_label(codes, s, i, j)} P(other)={m[i, j]:.3f}" for j in js[:3]))

    amb_flag = _uncertainty_rows(s, img, u_thr, h_thr, scope_idx, codes, add)
    _structural_rows(s, codes, add, conflicts, rules, flagged_inconsistent)
    return rows, lm_flag, amb_flag


def _uncertainty_rows(s: ScoredSplit, img: dict[str, np.ndarray], u_thr: float, h_thr: float,
                      scope_idx: list[int], codes: Sequence[str], add: Any) -> np.ndarray:
    """The ``inherently_ambiguous`` and ``model_does_not_know`` rows (through ``add``); returns
    the ``inherently_ambiguous`` flag ``(N,)``."""
    p, u = s.scores.p, s.scores.u
    # inherently ambiguous: the model has evidence (u_score < u_thr) and it is split
    # (h_score >= h_thr); score = the largest E[H] over the scope labels (averaged over the fold
    # and epoch records where training dynamics exist: a scene that stays two-way)
    eh = s.scores.expected_entropy
    if s.dyn_expected_entropy is not None:
        eh = np.where(np.isfinite(s.dyn_expected_entropy), s.dyn_expected_entropy, eh)
    amb_flag = (img["h_score"] >= h_thr) & (img["u_score"] < u_thr)
    ent = s.scores.entropy
    for i in np.nonzero(amb_flag)[0]:
        js = [j for j in sorted(scope_idx, key=lambda j: (-ent[i, j], j)) if ent[i, j] >= h_thr]
        js = js or [max(scope_idx, key=lambda j: (ent[i, j], -j))]
        add(i, KIND_INHERENTLY_AMBIGUOUS, min(1.0, float(eh[i, scope_idx].max())),
            [codes[j] for j in js],
            f"h_score={img['h_score'][i]:.3f} bits >= {h_thr:.3f} with u_score="
            f"{img['u_score'][i]:.3f} < {u_thr:.3f}; "
            + "; ".join(f"{codes[j]}: E[H]={eh[i, j]:.3f} p={p[i, j]:.3f}" for j in js[:3]))

    # model does not know: little evidence either way (u_score >= u_thr); score = u_score
    u_flag = img["u_score"] >= u_thr
    for i in np.nonzero(u_flag)[0]:
        js = [j for j in sorted(scope_idx, key=lambda j: (-u[i, j], j)) if u[i, j] >= u_thr]
        js = js or [max(scope_idx, key=lambda j: (u[i, j], -j))]
        add(i, KIND_MODEL_DOES_NOT_KNOW, float(img["u_score"][i]), [codes[j] for j in js],
            f"u_score={img['u_score'][i]:.3f} >= {u_thr:.3f}; "
            + "; ".join(f"{codes[j]}: u={u[i, j]:.3f} MI={s.scores.mutual_info[i, j]:.4f}"
                        for j in js[:3]))

    return amb_flag


def _structural_rows(s: ScoredSplit, codes: Sequence[str], add: Any,
                     conflicts: Mapping[tuple[str, str], DuplicateConflict] | None,
                     rules: Sequence[Rule],
                     flagged_inconsistent: Mapping[tuple[str, str], tuple[str, ...]] | None
                     ) -> None:
    """The ``duplicate_label_conflict`` and ``rule_violation`` rows (through ``add``)."""
    p = s.scores.p
    if conflicts or rules or flagged_inconsistent:
        pos = {str(f): i for i, f in enumerate(s.file_name)}
        for (split, fname), c in sorted((conflicts or {}).items()):
            i = pos.get(fname)
            if split != s.split or i is None:
                continue
            js = [codes.index(c_) for c_ in c.labels]
            score = 0.5 + 0.5 * float(np.mean(np.abs(s.y[i, js] - p[i, js])))
            add(i, KIND_DUPLICATE_LABEL_CONFLICT, score, list(c.labels),
                f"differs from {', '.join(c.members[:3])}"
                + (f" and {len(c.members) - 3} more" if len(c.members) > 3 else "")
                + "; " + "; ".join(_fmt_label(codes, s, i, j) for j in js[:3]))
        if rules:
            ri = np.array([codes.index(r.if_code) for r in rules])
            rt = np.array([codes.index(r.then_code) for r in rules])
            conf = np.array([r.confidence for r in rules])
            viol = rule_violation_matrix(s.y, rules, codes)  # (N, n_rules)
            support = conf * np.maximum(p[:, rt], 1.0 - p[:, ri])  # (N, n_rules)
            for i in np.nonzero(viol.any(axis=1))[0]:
                ks = [int(k) for k in np.argsort(-np.where(viol[i], support[i], -1.0),
                                                 kind="stable") if viol[i, k]]
                labels = list(dict.fromkeys(c_ for k in ks for c_ in
                                            (rules[k].if_code, rules[k].then_code)))
                add(i, KIND_RULE_VIOLATION, support[i, ks[0]], labels,
                    "; ".join(f"{rules[k].if_code}=1 but {rules[k].then_code}=0 (rule "
                              f"confidence {rules[k].confidence:.3f}; model p[{rules[k].then_code}]"
                              f"={p[i, rt[k]]:.3f}, p[{rules[k].if_code}]={p[i, ri[k]]:.3f})"
                              for k in ks[:3]))
        elif flagged_inconsistent:
            for (split, fname), labs in sorted(flagged_inconsistent.items()):
                i = pos.get(fname)
                if split != s.split or i is None:
                    continue
                add(i, KIND_RULE_VIOLATION, 0.5, [c_ for c_ in labs if c_ in codes],
                    "flagged inconsistent_labels by bddoia clean (no rule table found)")


def ambiguity_table(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """Rank ambiguity rows: the fused ``review_score`` desc, then the kind's score, kind order,
    split order, file name (``rank``); within each kind by its own score (``kind_rank``)."""
    split_order = SPLIT_ORDER
    kind_order = {k: i for i, k in enumerate(AMBIGUITY_KINDS)}
    def tie(r: Mapping[str, Any]) -> tuple:
        return (kind_order[r["kind"]], split_order.get(r["split"], 99), r["split"],
                r["file_name"])

    ranked = sorted(rows, key=lambda r: (-r["review_score"], -r["score"], *tie(r)))
    kind_rank: dict[int, int] = {}
    seen: dict[str, int] = {}
    for pos in sorted(range(len(rows)), key=lambda k: (-rows[k]["score"], *tie(rows[k]))):
        seen[rows[pos]["kind"]] = seen.get(rows[pos]["kind"], 0) + 1
        kind_rank[id(rows[pos])] = seen[rows[pos]["kind"]]
    cols: dict[str, list] = {c: [] for c in AMBIGUITY_SCHEMA.names}
    for k, r in enumerate(ranked, start=1):
        cols["rank"].append(k)
        cols["kind_rank"].append(kind_rank[id(r)])
        for c in AMBIGUITY_SCHEMA.names[2:]:
            cols[c].append(r.get(c))
    return pa.table(cols, schema=AMBIGUITY_SCHEMA)


