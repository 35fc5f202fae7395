"""The audit: thresholds, reweighting, augmentation search, ambiguity kinds, tables and shards.

Most tests run the pure core on constructed evidence. ``make_audit_fixture`` writes a small
splits folder, a manifest with a conflicting duplicate group and a clean report with one learned
rule; ``fake_predictor`` returns deterministic Beta evidence with planted cases:

- train ``train0001.png``: A1 annotated 1, model confidently 0  -> likely_mislabeled;
- test ``test0002.png``: strong but balanced evidence on every action -> inherently_ambiguous;
- train ``train0003.png``: kept member of a duplicate group whose copy has R3 = 0 (here 1)
  -> duplicate_label_conflict;
- train ``train0004.png``: R3 = 1 and A1 = 0 against the rule R3 => A1 -> rule_violation;
- val: every 4th image is wrong on A0 with weak evidence, so Youden's J is defined.
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy import stats

from bddoia_tools.errors import CheckpointError, ConfigError, OutputExistsError
from bddoia_tools.labels import LABEL_CODES, N_ACTIONS, N_LABELS
from bddoia_tools.pipelines import audit as A
from bddoia_tools.tables import write_parquet

IDX = {c: i for i, c in enumerate(LABEL_CODES)}
SIZES = {"train": 16, "val": 12, "test": 8}


# ----------------------------------------------------------------------------- fixture builders


def _labels(split: str, i: int) -> np.ndarray:
    y = np.zeros(N_LABELS, np.int8)
    y[IDX["A0"] if i % 2 == 0 else IDX["A1"]] = 1
    y[IDX["R2"] if i % 2 == 0 else IDX["R5"]] = 1
    if split == "train" and i == 3:
        y[IDX["R3"]] = 1  # the kept copy says "traffic light"; its duplicate does not
    if split == "train" and i == 4:
        y[IDX["A1"]], y[IDX["R3"]], y[IDX["A0"]], y[IDX["R2"]] = 0, 1, 1, 0  # breaks R3 => A1
    return y


def make_audit_fixture(root: Path) -> Path:
    """Write ``root/splits/*.parquet``, ``root/manifest.parquet``, ``root/clean_report.json``."""
    rows_m = []
    for split, n in SIZES.items():
        rows = []
        for i in range(n):
            fn = f"{split}{i:04d}.png"
            y = _labels(split, i)
            rows.append({"split": split, "file_name": fn, "image_path": f"data/{fn}",
                         "source_video_id": fn[:-4], "dup_group": 7 if fn == "train0003.png"
                         else None, "actions": y[:4].tolist(), "reasons": y[4:].tolist(),
                         "sha256": f"{split}{i}", "width": 96, "height": 64})
            issues = ["inconsistent_labels"] if fn == "train0004.png" else []
            rows_m.append({**rows[-1], "keep": True, "issues": issues,
                           "details": ["inconsistent_labels: R3=1 but A1=0"] if issues else []})
        df = pd.DataFrame(rows)
        df["dup_group"] = df["dup_group"].astype("Int64")
        write_parquet(root / "splits" / f"{split}.parquet", df,
                      {"command": "splits", "config": {"root": str(root)}})
    dup = dict(rows_m[3])
    y = _labels("train", 3)
    y[IDX["R3"]] = 0
    dup.update(file_name="train0003_1.png", keep=False, reasons=y[4:].tolist(),
               issues=["exact_duplicate", "label_conflict"], details=[])
    rows_m.append(dup)
    m = pd.DataFrame(rows_m)
    m["dup_group"] = m["dup_group"].astype("Int64")
    write_parquet(root / "manifest.parquet", m, {"command": "clean"})
    (root / "clean_report.json").write_text(json.dumps(
        {"rules": [{"if": "R3", "then": "A1", "confidence": 0.99, "support": 120}]}))
    return root / "splits"


def _evidence(split: str, fn: str, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i = int(fn[len(split):len(split) + 4])
    k = 10.0 + zlib.crc32(fn.encode()) % 20  # evidence strength 10..29
    alpha = 1.0 + np.where(y == 1, k, 0.5)
    beta = 1.0 + np.where(y == 1, 0.5, k)
    if split == "train" and i == 1:
        alpha[IDX["A1"]], beta[IDX["A1"]] = 1.0, 60.0  # annotated stop, confidently not
    if split == "test" and i == 2:
        alpha[:4], beta[:4] = 40.0, 40.0  # much evidence, balanced: ambiguous scene
    if split == "val" and i % 4 == 0:
        j = IDX["A0"]
        alpha[j], beta[j] = (1.2, 1.6) if y[j] == 1 else (1.6, 1.2)  # wrong, weak evidence
    return alpha, beta


def fake_predictor(split: str, df: pd.DataFrame):
    y = np.array([list(a) + list(r) for a, r in zip(df["actions"], df["reasons"], strict=True)],
                 np.int8).reshape(-1, N_LABELS)
    ev = [_evidence(split, fn, yy) for fn, yy in zip(df["file_name"], y, strict=True)]
    alpha = np.array([a for a, _ in ev]).reshape(-1, N_LABELS)
    beta = np.array([b for _, b in ev]).reshape(-1, N_LABELS)
    return SimpleNamespace(file_name=list(df["file_name"]), y=y, alpha=alpha, beta=beta,
                           p=alpha / (alpha + beta))


def fake_scorer_factory(split, df, pred):
    def scorer(rows, variants):
        # deterministic: the flip is the most uncertain variant of even rows
        out = np.array([[0.1 * k for k in range(len(variants))] for _ in rows], float)
        for n, r in enumerate(rows):
            if r % 2 == 0:
                out[n, -1] = 5.0
        return out
    return scorer


def config(root: Path, **kw) -> A.AuditConfig:
    base = {"checkpoint": root / "none.pt", "splits_dir": root / "splits", "out": root / "audit"}
    base.update(kw)
    return A.AuditConfig(**base)


@pytest.fixture(scope="module")
def audited(tmp_path_factory):
    root = tmp_path_factory.mktemp("audit")
    make_audit_fixture(root)
    res = A.run_audit(config(root), predictor=fake_predictor, scorer_factory=fake_scorer_factory)
    return root, res


# ----------------------------------------------------------------------------- thresholds


def test_youden_threshold_constructed_case():
    score = np.array([0.1, 0.2, 0.3, 0.4, 0.35, 0.05])
    wrong = np.array([0, 0, 1, 1, 0, 0], bool)
    # cut 0.3: TPR 1, FPR 1/4 -> J = 0.75 (0.35 gives TPR 1/2... no: {0.4, 0.35} -> 1/2 - 1/4)
    assert A.youden_threshold(score, wrong) == (0.3, 0.75)
    # ties in J keep the highest cut
    assert A.youden_threshold(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0, 1, 0, 1], bool)) \
        == (4.0, 0.5)
    with pytest.raises(ValueError):
        A.youden_threshold(np.ones(3), np.zeros(3, bool))


def test_choose_thresholds_methods():
    val = {"u_score": np.array([0.1, 0.2, 0.3, 0.4, 0.35, 0.05]),
           "h_score": np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5]),
           "wrong": np.array([0, 0, 1, 1, 0, 0], bool)}
    u, h = A.choose_thresholds(val, A.AuditRules(h_quantile=0.9))
    # the paper's criterion: the highest validation AUC of "u >= t flags wrong", (1 + J) / 2
    assert (u.value, u.method, u.n_images, u.n_positive, u.criterion_value) == \
        (0.3, "auc", 6, 2, 0.875)
    uj, _ = A.choose_thresholds(val, A.AuditRules(h_quantile=0.9, u_method="youden_j"))
    assert (uj.value, uj.method, uj.criterion_value) == (0.3, "youden_j", 0.75)
    assert h.method == "quantile" and h.value == pytest.approx(0.45, abs=1e-12)
    assert h.n_positive == 1
    u2, h2 = A.choose_thresholds(val, A.AuditRules(u_threshold=0.25, h_threshold=0.7))
    assert (u2.value, u2.method, h2.value, h2.method) == (0.25, "override", 0.7, "override")
    right = dict(val, wrong=np.zeros(6, bool))
    u3, _ = A.choose_thresholds(right, A.AuditRules())
    assert u3.method == "fallback_quantile"
    assert u3.value == pytest.approx(np.quantile(val["u_score"], 0.8))
    with pytest.raises(ConfigError, match="pass both --u-threshold and --h-threshold"):
        A.choose_thresholds(None, A.AuditRules(u_threshold=0.2))


# ----------------------------------------------------------------------------- reweighting


def test_reweight_rules_mean_one_and_precedence():
    wrong = np.array([1, 1, 0, 0, 1, 0, 0, 0, 0, 0], bool)
    unc = np.array([1, 0, 1, 1, 1, 0, 0, 0, 0, 0], bool)
    high = np.array([0, 0, 0, 0, 1, 0, 0, 0, 0, 0], bool)
    w, rule = A.reweight(wrong, unc, high, A.AuditRules())
    # only uncertain images are reweighted (image 1 is wrong but certain: default)
    # raw 2, 1, 1.5, 1.5, 0.5, 1 x5 -> mean 1.15
    raw = np.array([2, 1, 1.5, 1.5, 0.5] + [1] * 5)
    np.testing.assert_allclose(w, (raw / 1.15).astype(np.float32), rtol=1e-6)
    assert list(rule[:5]) == ["wrong_up", "default", "uncertain_right_up", "uncertain_right_up",
                              "high_entropy_down"]
    assert set(rule[5:]) == {"default"}
    assert w.dtype == np.float32 and abs(float(w.astype(np.float64).mean()) - 1.0) < 1e-6


def test_normalise_weights_clips_and_keeps_mean_one():
    w = A.normalise_weights(np.array([100.0, 1, 1, 1, 1, 1, 1, 1, 1, 1]), 0.1, 3.0)
    assert w.max() == 3.0 and w.min() >= 0.1
    assert w.mean() == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(w[1:], 7.0 / 9.0)


# ----------------------------------------------------------------------------- augmentation


def test_search_keeps_most_uncertain_variant():
    grid = (A.Variant("brightness", {"delta": 0.1}), A.Variant("hflip", {}, label_remap=True),
            A.Variant("contrast", {"factor": 1.2}))

    def scorer(rows, variants):
        table = {0: [0.3, 0.9, 0.2], 1: [0.5, 0.1, 0.5], 2: [0.2, 0.2, 0.7]}
        return np.array([table[r] for r in rows])

    t = A.search_augmentations("train", np.array(["a", "b", "c"], object),
                               np.array([0.1, 0.2, 0.3]), [2, 0, 1], scorer, grid, batch_size=2)
    assert t.schema == A.AUGMENTATION_SCHEMA
    assert t.to_pylist() == [
        {"split": "train", "file_name": "c", "transform": "contrast", "params": '{"factor": 1.2}',
         "u_before": 0.3, "u_after": 0.7, "label_remap": False},
        {"split": "train", "file_name": "a", "transform": "hflip", "params": "{}",
         "u_before": 0.1, "u_after": 0.9, "label_remap": True},
        {"split": "train", "file_name": "b", "transform": "brightness",  # tie: first wins
         "params": '{"delta": 0.1}', "u_before": 0.2, "u_after": 0.5, "label_remap": False},
    ]


# ----------------------------------------------------------------------------- ambiguity


def _scored(alpha, beta, y, split="train"):
    n = len(y)
    return A.score_split(split, [f"img{i}" for i in range(n)], np.asarray(y, np.int8),
                         np.asarray(alpha, float), np.asarray(beta, float))


def test_each_ambiguity_kind_fires_on_a_planted_case():
    y = np.zeros((4, N_LABELS), np.int8)
    y[:, IDX["A0"]] = 1
    y[2, IDX["R3"]] = 1  # img2: R3 without A1 (rule R3 => A1)
    alpha = np.where(y == 1, 21.0, 1.5)
    beta = np.where(y == 1, 1.5, 21.0)
    alpha[0, IDX["A0"]], beta[0, IDX["A0"]] = 1.0, 50.0  # img0: confidently not forward
    alpha[1, :4], beta[1, :4] = 30.0, 30.0  # img1: balanced strong evidence on the actions
    s = _scored(alpha, beta, y)
    img = A.image_scores(s, "actions")
    conflicts = {("train", "img3"): A.DuplicateConflict("train", "img3", ("R5",),
                                                        ("train/img3_1",))}
    rules = [A.Rule("R3", "A1", 0.99)]
    rows, cd, amb = A.find_ambiguity(s, img, 0.2, 0.8, scope="actions", conflicts=conflicts,
                                     rules=rules)
    kinds = {(r["file_name"], r["kind"]): r for r in rows}
    assert set(kinds) == {("img0", "likely_mislabeled"), ("img1", "inherently_ambiguous"),
                          ("img3", "duplicate_label_conflict"), ("img2", "rule_violation")}
    assert kinds["img0", "likely_mislabeled"]["labels"] == ["A0"]
    # per-label Beta mass on the other side of 1/2, softmax-pooled over the 25 labels (T = 0.1)
    m = np.where(y[0] == 1, stats.beta.cdf(0.5, alpha[0], beta[0]),
                 stats.beta.sf(0.5, alpha[0], beta[0]))
    w = np.exp(m / 0.1) / np.exp(m / 0.1).sum()
    assert kinds["img0", "likely_mislabeled"]["score"] == pytest.approx(float((w * m).sum()))
    assert kinds["img0", "likely_mislabeled"]["score"] == pytest.approx(0.99891, abs=1e-5)
    assert kinds["img1", "inherently_ambiguous"]["labels"] == ["A0", "A1", "A2", "A3"]
    eh = A.score_split("x", ["a"], y[1:2], alpha[1:2], beta[1:2]).scores.expected_entropy[0, 0]
    assert kinds["img1", "inherently_ambiguous"]["score"] == pytest.approx(eh)
    assert kinds["img2", "rule_violation"]["labels"] == ["R3", "A1"]
    p_a1 = 1.5 / 22.5  # A1 annotated 0, model agrees: support = max(p[A1], 1 - p[R3])
    assert kinds["img2", "rule_violation"]["score"] == pytest.approx(0.99 * max(p_a1, 1.5 / 22.5))
    assert kinds["img3", "duplicate_label_conflict"]["score"] == pytest.approx(0.5 + 0.5 * 1.5 / 22.5)
    assert all(r["fold"] is None for r in rows)  # not cross-fitted
    assert list(cd) == [True, False, False, False] and list(amb) == [False, True, False, False]
    t = A.ambiguity_table(rows)
    assert t.column("rank").to_pylist() == [1, 2, 3, 4]
    assert t.column("kind_rank").to_pylist() == [1, 1, 1, 1]
    # scores 0.9989, E[H] of Beta(30, 30) = 0.988, 0.5333, 0.066
    assert t.column("kind").to_pylist() == ["likely_mislabeled", "inherently_ambiguous",
                                            "duplicate_label_conflict", "rule_violation"]


def test_model_does_not_know_and_dynamics_and_folds():
    from bddoia_tools.pipelines.dynamics import Dynamics

    y = np.zeros((3, N_LABELS), np.int8)
    y[:, IDX["A0"]] = 1
    alpha = np.where(y == 1, 21.0, 1.5)
    beta = np.where(y == 1, 1.5, 21.0)
    alpha[2, :4], beta[2, :4] = 1.1, 1.1  # img2: almost no evidence on the actions
    s = _scored(alpha, beta, y)
    nan = np.full((3, N_LABELS), np.nan)
    conf = nan.copy()
    conf[1, IDX["A0"]] = 0.0  # img1: the fold runs never believed A0 = 1 while training on it
    dyn = Dynamics(conf, nan, nan, nan, nan, np.array([0, 4, 0]))
    s = dataclasses.replace(s, fold=np.array([0, 1, -1], np.int16), dynamics=dyn)
    img = A.image_scores(s, "actions")
    rows, cd, _ = A.find_ambiguity(s, img, 0.2, 0.8, scope="actions", dynamics_weight=0.75)
    kinds = {(r["file_name"], r["kind"]): r for r in rows}
    assert set(kinds) == {("img1", "likely_mislabeled"), ("img2", "model_does_not_know")}
    m_a0 = 0.25 * stats.beta.cdf(0.5, 21.0, 1.5) + 0.75 * 1.0
    assert f"P(other)={m_a0:.3f}" in kinds["img1", "likely_mislabeled"]["detail"]
    assert kinds["img1", "likely_mislabeled"]["fold"] == 1
    assert kinds["img2", "model_does_not_know"]["fold"] is None
    assert kinds["img2", "model_does_not_know"]["score"] == pytest.approx(2 / 2.2)
    assert kinds["img2", "model_does_not_know"]["labels"] == ["A0", "A1", "A2", "A3"]
    assert list(cd) == [False, True, False]
    lt = A.label_scores_table(s)
    assert lt.column("fold").to_pylist() == [0] * 25 + [1] * 25 + [None] * 25
    dt = A.training_dynamics_table(s)
    assert dt.num_rows == 25 and set(dt.column("file_name").to_pylist()) == {"img1"}
    assert dt.column("fold").to_pylist() == [1] * 25


def test_rules_from_clean_report_forms():
    codes = list(LABEL_CODES)
    rep = {"rules": [{"if": "R3", "then": "A1", "confidence": 0.99},
                     {"antecedent": "R0", "consequent": "A0", "p": 1.0, "holds": False},
                     "R5 => A1", {"rule": "R12 ⇒ A2", "confidence": "0.985"}, {"if": "X", "then": "A1"}],
           "learned_rules": {"R18 -> A3": 0.99}}
    got = [(r.if_code, r.then_code, r.confidence) for r in A.parse_rules(rep, codes)]
    assert got == [("R3", "A1", 0.99), ("R5", "A1", 1.0), ("R12", "A2", 0.985),
                   ("R18", "A3", 0.99)]
    y = np.zeros((30, N_LABELS), np.int8)
    y[:, IDX["R5"]] = y[:, IDX["A1"]] = 1
    learned = A.as_rules(A.learn_rules(y[:, :N_ACTIONS], y[:, N_ACTIONS:]), codes)
    assert [(r.if_code, r.then_code, r.support) for r in learned] == [("R5", "A1", 30)]


# ----------------------------------------------------------------------------- run_audit


def test_run_audit_reads_the_checkpoints_run_dynamics(tmp_path):
    """The in-sample audit reads RUN/dynamics.npz beside the checkpoint: the training_dynamics
    table is filled and the train rows' fused score uses the dynamics."""
    from bddoia_tools.pipelines.run_dynamics import RunDynamics, save_run_dynamics

    make_audit_fixture(tmp_path)
    (tmp_path / "none.pt").write_bytes(b"the fake predictor never reads it")
    train = pd.read_parquet(tmp_path / "splits" / "train.parquet")
    pred = fake_predictor("train", train)
    epochs = 3
    alpha = np.repeat(pred.alpha[None], epochs, axis=0).astype(np.float32)
    beta = np.repeat(pred.beta[None], epochs, axis=0).astype(np.float32)
    alpha[:, 0] = np.nan  # the run never trained on the first row
    beta[:, 0] = np.nan
    save_run_dynamics(tmp_path / "dynamics.npz",
                      RunDynamics([("train", str(f)) for f in train["file_name"]], alpha, beta))
    res = A.run_audit(config(tmp_path), predictor=fake_predictor,
                      scorer_factory=fake_scorer_factory)
    assert res.rows["training_dynamics"] == (len(train) - 1) * N_LABELS
    assert any("training dynamics of the checkpoint's run: 3 epochs" in n for n in res.notices)
    dyn = pd.read_parquet(tmp_path / "audit" / "training_dynamics" / "part-0-of-1.parquet")
    assert set(dyn["n_records"]) == {epochs} and train["file_name"][0] not in set(dyn["file_name"])
    assert res.estimated_label_errors.keys() == {"train", "val", "test"}



def test_run_audit_tables_and_schemas(audited):
    root, res = audited
    out = root / "audit"
    n = sum(SIZES.values())
    assert res.rows == {"label_scores": n * 25, "image_scores": n, "reweighting": SIZES["train"],
                        "augmentation_candidates": res.rows["augmentation_candidates"],
                        "ambiguity": res.rows["ambiguity"], "thresholds": 3,
                        "training_dynamics": 0}
    for name in A.TABLES:
        path = out / name / "part-0-of-1.parquet"
        assert pq.read_schema(path).remove_metadata() == A.SCHEMAS[name]
    ls = pq.read_table(out / "label_scores" / "part-0-of-1.parquet").to_pandas()
    np.testing.assert_allclose(ls["u"], 2.0 / (ls["alpha"] + ls["beta"]), atol=1e-12)
    assert list(ls["label"][:25]) == list(LABEL_CODES)
    thr = pq.read_table(out / "thresholds" / "part-0-of-1.parquet").to_pylist()
    assert [t["method"] for t in thr] == ["auc", "quantile", "val_estimate"]
    rw = pq.read_table(out / "reweighting" / "part-0-of-1.parquet").to_pandas()
    assert abs(rw["weight"].astype(float).mean() - 1.0) < 1e-6
    assert set(rw["rule"]) <= set(A.REWEIGHT_RULES)
    amb = pq.read_table(out / "ambiguity" / "part-0-of-1.parquet").to_pandas()
    got = {(r.file_name, r.kind) for r in amb.itertuples()}
    assert {("train0001.png", "likely_mislabeled"), ("test0002.png", "inherently_ambiguous"),
            ("train0003.png", "duplicate_label_conflict"), ("train0004.png", "rule_violation")} <= got
    dup = amb[amb["kind"] == "duplicate_label_conflict"].iloc[0]
    assert list(dup["labels"]) == ["R3"] and "train/train0003_1.png" in dup["detail"]
    aug = pq.read_table(out / "augmentation_candidates" / "part-0-of-1.parquet").to_pandas()
    img = pq.read_table(out / "image_scores" / "part-0-of-1.parquet").to_pandas()
    assert len(aug) == int((img["split"].eq("train") & img["uncertain"]).sum())
    assert not (out / "audit.duckdb").exists()  # the composers build it (pipelines < reports)


def test_rerun_is_byte_identical_and_refuses_clobber(audited, tmp_path):
    root, _ = audited
    with pytest.raises(OutputExistsError, match="pass --force"):
        A.run_audit(config(root), predictor=fake_predictor)
    before = {t: (root / "audit" / t / "part-0-of-1.parquet").read_bytes() for t in A.TABLES}
    A.run_audit(config(root, force=True), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)
    after = {t: (root / "audit" / t / "part-0-of-1.parquet").read_bytes() for t in A.TABLES}
    assert before == after


def test_shards_union_equals_unsharded(audited, tmp_path):
    import duckdb

    root, _ = audited
    out = tmp_path / "sharded"
    for i in range(3):
        A.run_audit(config(root, out=out, shard=(i, 3)), predictor=fake_predictor,
                    scorer_factory=fake_scorer_factory)
    with pytest.raises(OutputExistsError, match="3-way sharded"):
        A.run_audit(config(root, out=out), predictor=fake_predictor)
    from bddoia_tools.reports.db import build_database

    con = duckdb.connect(str(build_database(out)), read_only=True)
    one = pq.read_table(root / "audit" / "label_scores" / "part-0-of-1.parquet").to_pandas()
    many = con.execute("SELECT * FROM label_scores").df()
    key = ["split", "file_name", "label"]
    pd.testing.assert_frame_equal(
        many.sort_values(key).reset_index(drop=True)[["u", "p", "entropy"]],
        one.sort_values(key).reset_index(drop=True)[["u", "p", "entropy"]])
    assert con.execute("SELECT count(*) FROM thresholds").fetchone()[0] == 3
    unsharded_thr = pq.read_table(root / "audit" / "thresholds" / "part-0-of-1.parquet")
    assert sorted(con.execute("SELECT value FROM thresholds").fetchall()) == \
        sorted((v,) for v in unsharded_thr.column("value").to_pylist())
    ranks = [r[0] for r in con.execute("SELECT rank FROM ambiguity ORDER BY rank").fetchall()]
    assert ranks == list(range(1, len(ranks) + 1))
    con.close()


def test_bce_checkpoint_is_refused(tmp_path):
    root = tmp_path
    make_audit_fixture(root)

    def bce(split, df):
        pred = fake_predictor(split, df)
        return SimpleNamespace(file_name=pred.file_name, y=pred.y, p=pred.p, alpha=None,
                               beta=None)

    with pytest.raises(CheckpointError, match="needs an evidential \\(EDL\\) checkpoint"):
        A.run_audit(config(root), predictor=bce)


def test_recompute_tables_for_phase_two(tmp_path):
    make_audit_fixture(tmp_path)
    tr = pd.read_parquet(tmp_path / "splits" / "train.parquet")
    va = pd.read_parquet(tmp_path / "splits" / "val.parquet")
    t = A.recompute_tables(fake_predictor("train", tr), fake_predictor("val", va),
                           scorer=fake_scorer_factory("train", tr, None))
    assert t.reweighting.schema == A.REWEIGHTING_SCHEMA and t.reweighting.num_rows == len(tr)
    assert t.augmentation_candidates.schema == A.AUGMENTATION_SCHEMA
    assert t.thresholds.column("method").to_pylist() == ["auc", "quantile", "val_estimate"]


def test_bad_config_values():
    with pytest.raises(ConfigError, match="scope"):
        A.AuditRules(scope="everything").validate()
    with pytest.raises(ConfigError, match="min <= 1 <= max"):
        A.AuditRules(weight_min=2.0).validate()
    assert A.parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(ConfigError):
            A.parse_shard(bad)


def test_pyarrow_table_types_are_exact(audited):
    root, _ = audited
    t = pq.read_table(root / "audit" / "ambiguity" / "part-0-of-1.parquet")
    assert t.schema.field("labels").type == pa.list_(pa.string())
    assert t.schema.field("rank").type == pa.int32()


# ----------------------------------------------------------------------------- a real checkpoint


def test_tiny_checkpoint_audit_exact_schemas(tmp_path):
    """Train a tiny EDL model (tests/test_train.py's visible-rule toy), audit it from the CLI."""
    try:
        from test_train import make_toy

        from bddoia_tools.pipelines.train import TrainConfig, train
    except ImportError as exc:  # pragma: no cover - the model part is missing
        pytest.skip(f"model training API not available: {exc}")
    from click.testing import CliRunner

    from bddoia_tools.cli import cli

    splits = make_toy(tmp_path / "toy", n={"train": 24, "val": 12, "test": 8})
    run = train(TrainConfig(splits_dir=str(splits), out=str(tmp_path / "run"), image_size=(96, 64),
                            epochs=1, batch_size=8, hidden=16, width=8, seed=0,
                            cache_dir=str(tmp_path / "cache")))
    out = tmp_path / "audit"
    r = CliRunner().invoke(cli, ["audit", "--checkpoint", run.best_checkpoint, str(splits),
                                 "--out", str(out), "--augment-max", "3",
                                 "--cache-dir", str(tmp_path / "cache")])
    assert r.exit_code == 0, r.output
    assert "Audited 44 images (1100 label rows)" in r.output
    assert "\nEstimated images with a wrong label: train " in r.output
    for name in A.TABLES:
        assert pq.read_schema(out / name / "part-0-of-1.parquet").remove_metadata() == \
            A.SCHEMAS[name]
    ls = pq.read_table(out / "label_scores" / "part-0-of-1.parquet").to_pandas()
    np.testing.assert_allclose(ls["u"], 2.0 / (ls["alpha"] + ls["beta"]), atol=1e-12)
    aug = pq.read_table(out / "augmentation_candidates" / "part-0-of-1.parquet")
    assert aug.num_rows == 3
    assert set(aug.column("transform").to_pylist()) <= {v.transform for v in A.DEFAULT_GRID}
    # the run's own dynamics (one record per epoch) and a review score for every image
    dyn = pq.read_table(out / "training_dynamics" / "part-0-of-1.parquet").to_pandas()
    assert len(dyn) == 24 * N_LABELS and set(dyn["n_records"]) == {1}
    img = pq.read_table(out / "image_scores" / "part-0-of-1.parquet").to_pandas()
    assert img["review_score"].between(0, 1).all() and len(img) == 44
    # the predictor hands the audit the model's penultimate features, row by row
    cfg = A.AuditConfig(checkpoint=Path(run.best_checkpoint), splits_dir=splits,
                        out=tmp_path / "unused", cache_dir=tmp_path / "cache")
    val = pd.read_parquet(splits / "val.parquet")
    pred = A.model_predictor(cfg, A.CheckpointModel(cfg))("val", val)
    assert pred.features.shape[0] == len(val) == 12 and np.isfinite(pred.features).all()
    r = CliRunner().invoke(cli, ["audit", "--checkpoint", run.best_checkpoint, str(splits),
                                 "--out", str(out)])
    assert r.exit_code == 1 and "pass --force" in r.output


def test_inconsistent_label_flags_reads_parquet_arrays(tmp_path):
    # Parquet gives list columns back as numpy arrays; `array or []` used to raise.
    import numpy as np
    import pandas as pd

    from bddoia_tools.pipelines.audit import inconsistent_label_flags

    m = pd.DataFrame({
        "split": ["train", "train"], "file_name": ["a.jpg", "b.jpg"],
        "issues": [np.array(["inconsistent_labels"], dtype=object), np.array([], dtype=object)],
        "details": [np.array(["inconsistent_labels: breaks rule R3 => A1"], dtype=object), None],
    })
    assert inconsistent_label_flags(m) == {("train", "a.jpg"): ("R3", "A1")}


def test_folds_with_predictions_is_refused(tmp_path):
    root = tmp_path / "r"
    make_audit_fixture(root)
    cfg = A.AuditConfig(checkpoint=None, splits_dir=root / "splits", out=root / "audit",
                        folds=3, predictions=root / "p.parquet")
    with pytest.raises(ConfigError, match="with --predictions"):
        A.run_audit(cfg)


def test_audit_beside_foreign_files_needs_force(audited, tmp_path):
    root, _ = audited
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError, match=r"did not write \(notes.txt\).*--force"):
        A.run_audit(config(root, out=out), predictor=fake_predictor)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    A.run_audit(config(root, out=out, force=True), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)
    assert (out / "notes.txt").read_text() == "mine"
    # a second shard into the same folder: the first shard's files are not foreign to it
    for t in A.TABLES:
        (out / t / "part-0-of-1.parquet").unlink()
    A.run_audit(config(root, out=out, shard=(0, 2), force=True), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)
    (out / "notes.txt").unlink()
    A.run_audit(config(root, out=out, shard=(1, 2)), predictor=fake_predictor,
                scorer_factory=fake_scorer_factory)


def test_the_audit_says_each_step_as_it_starts(tmp_path):
    # a person watching a long audit sees which step it is in before that step's own progress
    root = tmp_path / "steps"
    make_audit_fixture(root)
    lines: list[str] = []
    A.run_audit(config(root), predictor=fake_predictor, scorer_factory=fake_scorer_factory,
                say=lines.append)
    n = {s: len(pd.read_parquet(root / "splits" / f"{s}.parquet")) for s in ("train", "val", "test")}
    steps = [x for x in lines if x.startswith(("scoring ", "fusing ", "writing "))]
    assert steps == [f"scoring {s}: {n[s]} images" for s in A.AuditConfig(
        checkpoint=None, splits_dir=root, out=root).splits] + [
        "fusing the evidence and searching augmentations of the uncertain train images",
        f"writing the tables to {root / 'audit'}"]
