"""``bddoia audit --predictions``: Beta parameters give the checkpoint path's tables
exactly; probabilities only give p and H, null columns for what needs Beta, and a notice."""

from __future__ import annotations

import click
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from test_audit import _evidence, config, fake_predictor, make_audit_fixture

from bddoia_tools.errors import PredictionsError
from bddoia_tools.labels import LABEL_CODES, N_LABELS
from bddoia_tools.pipelines import audit as A
from bddoia_tools.pipelines.audit.config import U_METHODS
from bddoia_tools.pipelines.audit.external import MISSING_NOTICE, NO_SEARCH_NOTICE, read_predictions

SPLITS = ("train", "val", "test")


def _wide(root, kind: str, drop: int = 0, extra: bool = False) -> pd.DataFrame:
    rows = []
    for split in SPLITS:
        df = pd.read_parquet(root / "splits" / f"{split}.parquet")
        for fn, a, r in zip(df["file_name"], df["actions"], df["reasons"], strict=True):
            y = np.r_[a, r].astype(np.int8)
            alpha, beta = _evidence(split, fn, y)
            row = {"split": split, "file_name": fn}
            if kind == "beta":
                row |= {f"alpha_{c}": alpha[j] for j, c in enumerate(LABEL_CODES)}
                row |= {f"beta_{c}": beta[j] for j, c in enumerate(LABEL_CODES)}
            else:
                row |= {f"p_{c}": alpha[j] / (alpha[j] + beta[j]) for j, c in enumerate(LABEL_CODES)}
            rows.append(row)
    out = pd.DataFrame(rows).iloc[drop:]
    if extra:
        out = pd.concat([out, out.iloc[:1].assign(file_name="dropped_by_clean.png")])
    return out.sample(frac=1.0, random_state=0)  # any row order


def _read(out, name):
    return pq.read_table(out / name / "part-0-of-1.parquet").to_pandas()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ext")
    make_audit_fixture(root)
    ref = A.run_audit(config(root, out=root / "ref", augment=False), predictor=fake_predictor)
    _wide(root, "beta", extra=True).to_parquet(root / "beta.parquet", index=False)
    _wide(root, "p").to_parquet(root / "p.parquet", index=False)
    beta = A.run_audit(config(root, checkpoint=None, predictions=root / "beta.parquet",
                              out=root / "beta"))
    prob = A.run_audit(config(root, checkpoint=None, predictions=root / "p.parquet",
                              out=root / "prob", augment=False))
    return root, ref, beta, prob


def test_beta_parameters_give_the_checkpoint_tables_exactly(runs):
    root, ref, beta, _ = runs
    for name in ("label_scores", "image_scores", "reweighting", "ambiguity", "thresholds"):
        a, b = _read(root / "ref", name), _read(root / "beta", name)
        if name == "image_scores":  # the search did not run, but the candidates are marked
            assert a["augment"].equals(b["augment"])
        pd.testing.assert_frame_equal(a, b, check_exact=True, obj=name)
    assert _read(root / "beta", "augmentation_candidates").empty
    assert NO_SEARCH_NOTICE in beta.notices
    assert any("1 row(s) match no row of the split tables" in n for n in beta.notices)
    assert beta.thresholds == ref.thresholds


def test_probabilities_only_null_what_needs_beta(runs):
    root, _, _, prob = runs
    assert MISSING_NOTICE in prob.notices
    ref_ls, ls = _read(root / "ref", "label_scores"), _read(root / "prob", "label_scores")
    np.testing.assert_array_equal(ls["p"], ref_ls["p"])
    np.testing.assert_allclose(ls["entropy"], ref_ls["entropy"], rtol=0, atol=1e-12)
    assert ls["y_hat"].equals(ref_ls["y_hat"]) and ls["correct"].equals(ref_ls["correct"])
    for c in ("alpha", "beta", "S", "u", "expected_entropy", "mutual_info"):
        assert ls[c].isna().all(), c
    img = _read(root / "prob", "image_scores")
    assert img["u_score"].isna().all() and img["uncertain"].isna().all()
    from bddoia_tools import load_audit

    assert load_audit(root / "prob").summary()["uncertain"] is None  # unknown, not 0
    assert isinstance(load_audit(root / "ref").summary()["uncertain"], int)
    assert img["mutual_info_mean"].isna().all() and img["u_max_actions"].isna().all()
    ref_img = _read(root / "ref", "image_scores")
    np.testing.assert_allclose(img["h_score"], ref_img["h_score"], rtol=0, atol=1e-12)
    assert img["wrong"].equals(ref_img["wrong"]) and not img["augment"].any()
    assert not img["ambiguous_scene"].any()
    # the fused score needs only p: the same likely_mislabeled images as with Beta parameters
    # where the Beta-free evidence decides (label quality, rules, duplicates)
    assert img["review_score"].notna().all()
    thr = {r["name"]: r for r in pq.read_table(root / "prob" / "thresholds" /
                                               "part-0-of-1.parquet").to_pylist()}
    assert thr["u_threshold"]["value"] is None and thr["u_threshold"]["method"] == "unavailable"
    assert thr["h_threshold"]["value"] == pytest.approx(
        _read(root / "ref", "thresholds").set_index("name").loc["h_threshold", "value"], abs=1e-12)
    amb = _read(root / "prob", "ambiguity")
    assert set(amb["kind"]) <= {"likely_mislabeled", "duplicate_label_conflict",
                                "rule_violation"}
    assert {"duplicate_label_conflict", "rule_violation"} <= set(amb["kind"])
    ref_amb = _read(root / "ref", "ambiguity")
    structural = ["duplicate_label_conflict", "rule_violation"]
    keep = ref_amb[ref_amb["kind"].isin(structural)]
    amb = amb[amb["kind"].isin(structural)]
    assert sorted(zip(amb["file_name"], amb["kind"], amb["score"], strict=True)) == sorted(
        zip(keep["file_name"], keep["kind"], keep["score"], strict=True))
    rw = _read(root / "prob", "reweighting")
    assert set(rw["rule"]) <= {"mislabeled_down", "high_entropy_down", "wrong_up", "default"}
    assert abs(rw["weight"].astype(float).mean() - 1.0) < 1e-6


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.drop(columns=["p_R20"]), "missing 1 label column\\(s\\): p_R20"),
    (lambda d: d.assign(alpha_A0=2.0), "not both"),
    (lambda d: d.drop(columns=["split"]), "missing column\\(s\\) split"),
    (lambda d: d.assign(p_A0=1.5), "value\\(s\\) not finite and in \\[0, 1\\]"),
    (lambda d: pd.concat([d, d.iloc[:1]]), "two rows for"),
    (lambda d: d.iloc[3:], "no prediction for 3 of"),
    (lambda d: d[["split", "file_name"]], "no p_<CODE> or alpha_<CODE>/beta_<CODE> columns"),
])
def test_bad_predictions_files_are_errors(tmp_path, edit, match):
    make_audit_fixture(tmp_path)
    base = _wide(tmp_path, "p").sort_values(["split", "file_name"], kind="stable")
    base = base.set_index(pd.RangeIndex(len(base)))
    train_first = pd.concat([base[base["split"] == "train"], base[base["split"] != "train"]])
    edit(train_first).to_parquet(tmp_path / "bad.parquet", index=False)
    with pytest.raises(PredictionsError, match=match):
        A.run_audit(config(tmp_path, checkpoint=None, predictions=tmp_path / "bad.parquet"))


def test_beta_below_one_and_non_parquet(tmp_path):
    make_audit_fixture(tmp_path)
    _wide(tmp_path, "beta").assign(beta_A3=0.5).to_parquet(tmp_path / "b.parquet")
    with pytest.raises(PredictionsError, match=">= 1 \\(alpha = evidence \\+ 1\\)"):
        read_predictions(tmp_path / "b.parquet")
    (tmp_path / "x.parquet").write_text("split,file_name\n")
    with pytest.raises(PredictionsError, match="not a Parquet file"):
        read_predictions(tmp_path / "x.parquet")


def test_cli_predictions(tmp_path):
    from bddoia_tools.cli import cli

    make_audit_fixture(tmp_path)
    _wide(tmp_path, "p").to_parquet(tmp_path / "p.parquet", index=False)
    run = CliRunner()
    both = run.invoke(cli, ["audit", "--checkpoint", "x.pt", "--predictions", "p.parquet",
                            str(tmp_path / "splits"), "--out", str(tmp_path / "a")])
    assert both.exit_code == 2 and "not both" in both.output
    res = run.invoke(cli, ["audit", "--predictions", str(tmp_path / "p.parquet"),
                           str(tmp_path / "splits"), "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    assert "note: --predictions has probabilities only" in res.stderr
    assert "u_threshold=n/a" in res.stdout and (tmp_path / "a" / "audit.duckdb").is_file()
    bad = run.invoke(cli, ["audit", "--predictions", str(tmp_path / "none.parquet"),
                           str(tmp_path / "splits"), "--out", str(tmp_path / "b")])
    assert bad.exit_code == 1 and "predictions file not found" in bad.output
    assert N_LABELS == 25


def test_cli_u_method(tmp_path):
    """--u-method picks the criterion recorded for the u cut; auc and youden_j give one cut."""
    from bddoia_tools.cli import cli

    make_audit_fixture(tmp_path)
    _wide(tmp_path, "beta").to_parquet(tmp_path / "b.parquet", index=False)
    got = {}
    for method in ("auc", "youden_j"):
        res = CliRunner().invoke(cli, ["audit", "--predictions", str(tmp_path / "b.parquet"),
                                       str(tmp_path / "splits"), "--out", str(tmp_path / method),
                                       "--no-augment", "--u-method", method])
        assert res.exit_code == 0, res.output
        thr = _read(tmp_path / method, "thresholds").set_index("name")
        got[method] = thr.loc["u_threshold"]
    assert got["auc"]["method"] == "auc" and got["youden_j"]["method"] == "youden_j"
    assert got["auc"]["value"] == got["youden_j"]["value"]
    # AUC = (1 + J) / 2 of the same cut
    j = got["youden_j"]["criterion_value"]
    assert got["auc"]["criterion_value"] == pytest.approx((1 + j) / 2)
    bad = CliRunner().invoke(cli, ["audit", "--predictions", str(tmp_path / "b.parquet"),
                                   str(tmp_path / "splits"), "--out", str(tmp_path / "x"),
                                   "--u-method", "median"])
    assert bad.exit_code == 2 and "auc" in bad.output
    # the command's choices are the pipeline's (the CLI spells them out to stay import-light)
    audit_cmd = cli.get_command(click.Context(cli), "audit")
    opt = next(o for o in audit_cmd.params if o.name == "u_method")
    assert tuple(opt.type.choices) == U_METHODS


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.assign(alpha_A0=True), "column alpha_A0 is bool, expected numbers \\(float\\); "
                                        "booleans are not numbers"),
    (lambda d: d.assign(beta_R3="2.0"), "column beta_R3 is (large_)?string, expected numbers"),
    (lambda d: d.assign(split=1), "column split is int64, expected strings"),
    (lambda d: d.assign(file_name=3.5), "column file_name is double, expected strings"),
])
def test_predictions_types_are_checked_strictly(tmp_path, edit, match):
    make_audit_fixture(tmp_path)
    edit(_wide(tmp_path, "beta")).to_parquet(tmp_path / "b.parquet", index=False)
    with pytest.raises(PredictionsError, match=match):
        read_predictions(tmp_path / "b.parquet")
    res = CliRunner().invoke(__import__("bddoia_tools.cli", fromlist=["cli"]).cli, [
        "audit", "--predictions", str(tmp_path / "b.parquet"), str(tmp_path / "splits"),
        "--out", str(tmp_path / "a")])
    assert res.exit_code == 1 and res.output.startswith("Error: ") and "Traceback" not in \
        res.output, res.output


def test_predictions_are_read_in_batches_keeping_only_the_audited_rows(tmp_path, monkeypatch):
    import bddoia_tools.pipelines.audit.external as X

    make_audit_fixture(tmp_path)
    base = _wide(tmp_path, "p")
    others = pd.concat([base.assign(file_name=[f"other{i}_{f}" for f in base["file_name"]])
                        for i in range(40)], ignore_index=True)
    others["p_A0"] = 0.5
    big = pd.concat([others.iloc[:700], base, others.iloc[700:]], ignore_index=True)
    big.to_parquet(tmp_path / "big.parquet", index=False, row_group_size=100)
    monkeypatch.setattr(X, "BATCH_ROWS", 64)
    wanted = set(zip(base["split"], base["file_name"], strict=True))
    ext = read_predictions(tmp_path / "big.parquet", wanted=wanted)
    assert set(ext.index) == wanted and ext.values.shape == (len(base), N_LABELS)
    assert ext.ignored == len(others)
    ref = read_predictions(_write(base, tmp_path / "small.parquet"))
    for k, r in ext.index.items():
        np.testing.assert_array_equal(ext.values[r], ref.values[ref.index[k]])
    # without knowing the audited images, the number of rows is bounded and named
    monkeypatch.setattr(X, "MAX_ROWS", 1000)
    with pytest.raises(PredictionsError, match=r"1,476 rows, more than 1,000 \(the most read"):
        read_predictions(tmp_path / "big.parquet")
    # a duplicate among the kept rows names both rows of the file
    dup = pd.concat([base, others.iloc[:90], base.iloc[:1]], ignore_index=True)
    with pytest.raises(PredictionsError, match=rf"two rows for .* \(rows 0 and {len(dup) - 1}\)"):
        read_predictions(_write(dup, tmp_path / "dup.parquet"), wanted=wanted)


def test_an_audit_ignores_rows_of_other_images_and_says_how_many(tmp_path):
    make_audit_fixture(tmp_path)
    base = _wide(tmp_path, "p")
    extra = base.assign(file_name=[f"x_{f}" for f in base["file_name"]], p_A0=7.0)  # unchecked
    pd.concat([base, extra]).to_parquet(tmp_path / "p.parquet", index=False)
    res = A.run_audit(config(tmp_path, checkpoint=None, predictions=tmp_path / "p.parquet"))
    notes = [n for n in res.notices if "match no row of the split tables" in n]
    assert len(notes) == 1 and notes[0].startswith(f"--predictions: {len(extra)} row(s) match "
                                                   "no row of the split tables read"), notes


def _write(df: pd.DataFrame, path):
    df.to_parquet(path, index=False)
    return path
