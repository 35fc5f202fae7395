"""benchmarks/bench_noise.py: the structural noise generator and the scoring path, on tiny data."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from benchmark_module import load_benchmark

from bddoia_tools.labels import N_ACTIONS, N_LABELS


def _bench():
    return load_benchmark("bench_noise")


def test_structural_noise_is_planted_in_the_raw_files_and_recorded(tmp_path):
    bn = _bench()
    g = np.random.default_rng(0)
    for split in ("train", "val", "test"):
        n = 50
        names = [f"{split}{i:02d}.jpg" for i in range(n)]
        acts = {"images": [{"id": i, "file_name": f} for i, f in enumerate(names)],
                "annotations": [{"id": i, "category": [int(v) for v in g.random(4) < 0.4] + [0]}
                                for i in range(n)]}
        reas = [{"file_name": f, "reason": [int(v) for v in g.random(21) < 0.2]} for f in names]
        (tmp_path / f"{split}_25k_images_actions.json").write_text(json.dumps(acts))
        (tmp_path / f"{split}_25k_images_reasons.json").write_text(json.dumps(reas))
    planted = bn.plant_structural(tmp_path, 0.1, seed=0)
    assert 12 <= len(planted) <= 15  # round(0.1 * 50) per split, minus unchangeable draws
    for (split, fname), r in planted.items():
        acts = json.loads((tmp_path / f"{split}_25k_images_actions.json").read_text())
        reas = json.loads((tmp_path / f"{split}_25k_images_reasons.json").read_text())
        i = next(im["id"] for im in acts["images"] if im["file_name"] == fname)
        cat = next(a["category"] for a in acts["annotations"] if a["id"] == i)
        rv = next(x["reason"] for x in reas if x["file_name"] == fname)
        assert cat[:N_ACTIONS] + rv == r["noisy"] != r["clean"] and len(cat) == 5
        assert r["kind"] in bn.STRUCTURAL_KINDS and r["labels"]
        if r["kind"] == "dropped_action":
            assert sum(r["noisy"][:N_ACTIONS]) == sum(r["clean"][:N_ACTIONS]) - 1


def _fake_fit(tmp_path: Path, seed: int) -> dict:
    g = np.random.default_rng(seed)
    out: dict = {"noise": "annotator", "seed": seed, "val_metrics": {"val_auc": 0.8}}
    planted, rows = {}, []
    for split, n in (("train", 60), ("val", 30)):
        truth = (g.random((n, N_LABELS)) < 0.3).astype(np.int8)
        y = truth.copy()
        names = np.array([f"{split}{i:02d}" for i in range(n)], dtype=object)
        for i in range(6):
            y[i, 5] = 1 - y[i, 5]
            planted[(split, names[i])] = {"kind": "omitted_reason", "labels": ["R1"],
                                          "clean": truth[i].tolist(), "noisy": y[i].tolist()}
        p = np.clip(np.where(truth == 1, 0.8, 0.2) + g.normal(0, 0.05, truth.shape), 0.02, 0.98)
        out[split] = {"names": names, "y": y, "alpha": 1 + p * 20, "beta": 1 + (1 - p) * 20,
                      "features": np.concatenate([truth, g.random((n, 3))], 1).astype(np.float32)}
        rows += [{"split": split, "file_name": f, "dup_group": None, "keep": True,
                  "actions": y[i, :N_ACTIONS].tolist(), "reasons": y[i, N_ACTIONS:].tolist()}
                 for i, f in enumerate(names)]
    a = np.repeat(out["train"]["alpha"][None], 3, axis=0).astype(np.float32)
    out["dynamics"] = {"alpha": a, "beta": np.repeat(out["train"]["beta"][None], 3, axis=0)
                       .astype(np.float32)}
    manifest = tmp_path / f"manifest-{seed}.parquet"
    pd.DataFrame(rows).to_parquet(manifest)
    out.update(planted=planted, ambiguous={("train", "train10"), ("train", "train11")},
               manifest=str(manifest))
    return out


def test_score_path_on_fake_fits(tmp_path, capsys):
    pytest.importorskip("cleanlab")
    bn = _bench()
    (tmp_path / "fits").mkdir()
    for seed in (0, 1):
        (tmp_path / "fits" / f"annotator-{seed}.pkl").write_bytes(
            pickle.dumps(_fake_fit(tmp_path, seed)))
    res = bn.score_main(bn.argparse.Namespace(noise="annotator", seeds="0,1", work=str(tmp_path),
                                              boot=20, out=str(tmp_path / "t.md")))
    r = res["noises"]["annotator"]
    assert r["best_cleanlab"].startswith("cleanlab")
    assert set(r["boot"]) >= {"ours: fused review_score", "ours: neighbours alone"}
    e = r["extra"][0]
    assert e["planted"] == 6 and e["n_train"] == 60 and e["dynamics"]
    assert 0 <= e["auroc_mislabeled"] <= 1 and e["estimate_train"] >= 0
    text = (tmp_path / "t.md").read_text()
    assert "ours: fused review_score" in text and "per seed" in text


def _label_scores(names, alpha, beta, fold, codes, order):
    rows = [{"split": "train", "file_name": names[i], "label": c, "alpha": alpha[i, j],
             "beta": beta[i, j], "fold": None if fold[i] < 0 else int(fold[i])}
            for i in order for j, c in enumerate(codes)]
    rows.append({"split": "val", "file_name": "v0", "label": codes[0], "alpha": 9.0,
                 "beta": 9.0, "fold": None})
    return pd.DataFrame(rows)


def test_out_of_fold_evidence_is_aligned_to_the_fit_and_refuses_in_sample_rows():
    bn = _bench()
    codes = bn.DEFAULT_LABEL_MAP.codes
    g = np.random.default_rng(0)
    names = np.array([f"im{i}" for i in range(6)], dtype=object)
    alpha, beta = 1 + g.random((6, N_LABELS)), 1 + g.random((6, N_LABELS))
    fold = np.array([0, 1, 2, 0, 1, 2])
    ls = _label_scores(names, alpha, beta, fold, codes, order=[5, 3, 1, 0, 2, 4])
    ev = bn.oof_evidence(names, ls, codes)
    assert np.array_equal(ev["alpha"], alpha) and np.array_equal(ev["beta"], beta)
    assert ev["fold"].tolist() == fold.tolist()
    with pytest.raises(ValueError, match="lack 1 of 6"):
        bn.oof_evidence(names, ls[ls["file_name"] != "im2"], codes)
    with pytest.raises(ValueError, match="in-sample"):
        bn.oof_evidence(names, _label_scores(names, alpha, beta, np.array([0, 1, 2, 0, 1, -1]),
                                             codes, order=range(6)), codes)
    two = ls.copy()
    two.loc[(two["file_name"] == "im0") & (two["label"] == codes[3]), "fold"] = 2
    with pytest.raises(ValueError, match="two folds"):
        bn.oof_evidence(names, two, codes)


def test_no_row_is_scored_by_a_fold_model_that_trained_on_it():
    bn = _bench()
    names = np.array([f"im{i}" for i in range(6)], dtype=object)
    fold = np.array([0, 1, 2, 0, 1, 2])
    trained = {f: {str(n) for n, g in zip(names, fold, strict=True) if g != f} for f in range(3)}
    bn.check_scored_out_of_fold(names, fold, trained)
    with pytest.raises(ValueError, match="fold 1 model trained on 1 of the rows it scored"):
        bn.check_scored_out_of_fold(names, fold, {**trained, 1: trained[1] | {"im4"}})
    with pytest.raises(ValueError, match="fold 2 model did not train on 1 rows"):
        bn.check_scored_out_of_fold(names, fold, {**trained, 2: trained[2] - {"im0"}})
    with pytest.raises(ValueError, match="no training of it"):
        bn.check_scored_out_of_fold(names, fold, {0: trained[0], 1: trained[1]})


def _fake_oof(fit: dict, k: int = 3) -> dict:
    """Out-of-fold evidence of a fake fit: noisier than in-sample, as a held-out model is."""
    g = np.random.default_rng(100 + fit["seed"])
    tr = fit["train"]
    p = tr["alpha"] / (tr["alpha"] + tr["beta"])
    p = np.clip(p + g.normal(0, 0.15, p.shape), 0.02, 0.98)
    n = len(tr["names"])
    return {"names": tr["names"], "alpha": 1 + p * 10, "beta": 1 + (1 - p) * 10,
            "fold": (np.arange(n) % k).astype(np.int16), "k": k, "noise": fit["noise"],
            "seed": fit["seed"], "seconds_folds": [20.0, 21.0, 19.0], "seconds_main": 30.0,
            "seconds_audit": 70.0, "audit_review_score": g.random(n),
            "audit_estimate": {"train": 5, "val": 2}}


def test_oof_fit_keeps_only_what_the_audits_fold_path_holds(tmp_path):
    bn = _bench()
    fit = _fake_fit(tmp_path, 0)
    oof = _fake_oof(fit)
    o = bn.oof_fit(fit, oof)
    assert o["train"]["alpha"] is oof["alpha"] and o["train"]["beta"] is oof["beta"]
    assert o["train"]["features"] is None and o["dynamics"] is None
    assert o["val"] is fit["val"] and fit["train"]["features"] is not None  # fit untouched
    assert fit["dynamics"] is not None
    h = bn.oof_fit(fit, oof, main_run_views=True)
    assert h["train"]["features"] is fit["train"]["features"] and h["dynamics"] is fit["dynamics"]
    with pytest.raises(ValueError, match="differ"):
        bn.oof_fit(fit, {**oof, "names": oof["names"][::-1]})


def test_score_folds_sets_out_of_fold_beside_in_sample(tmp_path, capsys):
    pytest.importorskip("cleanlab")
    bn = _bench()
    (tmp_path / "fits").mkdir()
    for seed in (0, 1, 2):
        fit = _fake_fit(tmp_path, seed)
        (tmp_path / "fits" / f"annotator-{seed}.pkl").write_bytes(pickle.dumps(fit))
        if seed < 2:  # seed 2 has no out-of-fold evidence: scored in neither setting
            bn.folds_path(tmp_path, "annotator", seed, 3).write_bytes(
                pickle.dumps(_fake_oof(fit)))
    res = bn.score_main(bn.argparse.Namespace(noise="annotator", seeds="0,1,2",
                                              work=str(tmp_path), boot=20, folds=3,
                                              out=str(tmp_path / "t.md")))
    r = res["noises"]["annotator"]
    ins, oof = r["in_sample"], r["out_of_fold"]
    assert [e["seed"] for e in ins["extra"]] == [e["seed"] for e in oof["extra"]] == [0, 1]
    assert not oof["extra"][0]["dynamics"] and ins["extra"][0]["dynamics"]
    # the fake in-sample p separates the true labels perfectly; the held-out p does not
    assert ins["extra"][0]["train_auc_clean"] == 1.0 > oof["extra"][0]["train_auc_clean"]
    assert "ours: neighbours alone" in ins["per"] and "ours: neighbours alone" not in oof["per"]
    assert {bn.HYBRID, bn.WRITTEN} <= set(oof["boot"])
    # the out-of-fold cleanlab scores are cleanlab's on the out-of-fold p, not the in-sample p
    f0 = pickle.loads((tmp_path / "fits" / "annotator-0.pkl").read_bytes())
    o0 = _fake_oof(f0)
    cl = bn.cleanlab_scores(f0["train"]["y"], o0["alpha"] / (o0["alpha"] + o0["beta"]), None)
    assert np.allclose(oof["scores_by"]["cleanlab default (EMA)"][0][0], cl)
    fused = "ours: fused review_score"
    d = oof["compare"]["fused: out of fold − in-sample"][0]
    want = np.mean([bn.average_precision(a[0], a[1]) - bn.average_precision(b[0], b[1])
                    for a, b in zip(oof["scores_by"][fused], ins["scores_by"][fused],
                                    strict=True)])
    assert d == pytest.approx(want)
    text = (tmp_path / "t.md").read_text()
    assert "in-sample against out of fold" in text and "2.00x" in text
