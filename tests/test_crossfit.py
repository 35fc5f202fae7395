"""Cross-fitting: group-aware folds, fold training on cached features, no leakage."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bddoia_tools.errors import ConfigError
from bddoia_tools.pipelines import crossfit as CF


def test_group_keys_joins_videos_and_duplicate_groups():
    names = ["a", "b", "c", "d", "e"]
    video = ["v1", "v1", "v2", None, "v3"]
    dup = [None, None, 7, 7, float("nan")]
    # a-b share v1; c-d share dup group 7; e alone
    assert CF.group_keys(names, video, dup) == ["a", "a", "c", "c", "e"]


def test_assign_folds_covers_every_image_once_and_keeps_groups():
    g = np.random.default_rng(0)
    groups = [f"g{int(v)}" for v in g.integers(0, 40, size=200)]
    folds = CF.assign_folds(groups, 5, seed=3)
    assert folds.shape == (200,) and folds.dtype == np.int16
    assert set(folds.tolist()) == {0, 1, 2, 3, 4}
    # a partition: each row has exactly one fold, and the folds' rows add up to all rows
    assert sum(int((folds == f).sum()) for f in range(5)) == 200
    for key in set(groups):
        assert len({int(folds[i]) for i, k in enumerate(groups) if k == key}) == 1
    sizes = np.bincount(folds)
    assert sizes.max() - sizes.min() <= max(groups.count(k) for k in set(groups))


def test_assign_folds_deterministic_and_order_free():
    groups = [f"g{i % 13}" for i in range(60)]
    a = CF.assign_folds(groups, 4, seed=1)
    assert np.array_equal(a, CF.assign_folds(groups, 4, seed=1))
    perm = np.random.default_rng(5).permutation(60)
    b = CF.assign_folds([groups[i] for i in perm], 4, seed=1)
    assert np.array_equal(a[perm], b)
    assert not np.array_equal(a, CF.assign_folds(groups, 4, seed=2))
    # exact placement for a tiny case: sizes 3, 2, 1, 1 into 2 folds, largest first
    f = CF.assign_folds(["x", "x", "x", "y", "y", "z", "w"], 2, seed=0)
    assert np.bincount(f).tolist() == [4, 3]
    assert f[0] == f[1] == f[2] and f[3] == f[4] and f[3] != f[0]


@pytest.mark.parametrize("k,msg", [(1, "at least 2 folds"), (5, "only 3 image group")])
def test_assign_folds_refuses(k, msg):
    with pytest.raises(ConfigError, match=msg):
        CF.assign_folds(["a", "b", "c"], k)


def test_check_out_of_fold_catches_a_leak():
    folds = np.array([0, 0, 1, 1])
    CF.check_out_of_fold(folds, {0: np.array([2, 3]), 1: np.array([0, 1])})
    with pytest.raises(RuntimeError, match="trained on 1 of the rows it scores"):
        CF.check_out_of_fold(folds, {0: np.array([1, 2, 3]), 1: np.array([0, 1])})
    with pytest.raises(RuntimeError, match="exactly the other folds"):
        CF.check_out_of_fold(folds, {0: np.array([2]), 1: np.array([0, 1])})


def test_estimate_seconds():
    assert CF.estimate_seconds(2.0, 10, 5) == pytest.approx(80.0)
    assert CF.estimate_seconds(2.0, 10, 5, share=1.0) == pytest.approx(100.0)


class _Source:
    """Synthetic cached features for a tiny frozen model (global map + 3 boxes per image)."""

    def __init__(self, n: int, seed: int = 0):
        import torch

        g = np.random.default_rng(seed)
        self.g = g.normal(size=(n, 8, 1, 2)).astype(np.float32)
        self.loc = g.normal(size=(n, 3, 32)).astype(np.float32)
        self.boxes = np.tile(np.array([[0, 0, 8, 8], [8, 0, 16, 8], [0, 8, 16, 16]],
                                      np.float32), (n, 1, 1))
        self.mask = np.ones((n, 3), bool)
        self.y = (g.random((n, 25)) < 0.3).astype(np.float32)
        self.torch = torch

    def __len__(self):
        return len(self.y)

    def batch(self, idx):
        t = self.torch.from_numpy
        idx = np.asarray(idx)
        return {"global_map": t(self.g[idx]), "box_feats": t(self.loc[idx]),
                "boxes": t(self.boxes[idx]), "mask": t(self.mask[idx]), "y": t(self.y[idx]),
                "weight": t(np.ones(len(idx), np.float32))}


def _make_model(fold: int):
    import torch

    from bddoia_tools.model.network import OIANet

    class Ext(torch.nn.Module):
        channels, grid, box_dim, frozen = 8, (1, 2), 32, True

    torch.manual_seed(100 + fold)
    from bddoia_tools.model.network import ModelConfig

    cfg = ModelConfig(image_size=(16, 16), max_proposals=3, top_k=2, hidden=16)
    return OIANet(cfg, Ext())


def test_crossfit_features_is_out_of_fold_and_deterministic():
    src = _Source(24)
    names = [f"img{i:02d}.png" for i in range(24)]
    folds = CF.assign_folds(names, 3, seed=0)
    cfg = CF.FitConfig(epochs=2, batch_size=5, seed=0)
    lines = []
    cf = CF.crossfit_features(_make_model, src, folds, cfg, file_names=names,
                              record_dynamics=True, report=lines.append, workers=1)
    assert cf.alpha.shape == (24, 25) and np.isfinite(cf.alpha).all() and (cf.alpha >= 1).all()
    # the fold model never trained on its own fold's images (recorded file names)
    for f in range(3):
        held = {names[i] for i in np.nonzero(folds == f)[0]}
        assert held.isdisjoint(cf.train_files[f])
        assert set(cf.train_files[f]) | held == set(names)
    # dynamics: fold f's records are NaN exactly on its held-out rows
    assert cf.dyn_alpha.shape == (6, 24, 25)
    for f in range(3):
        rec = cf.dyn_alpha[2 * f]
        assert np.isnan(rec[folds == f]).all() and np.isfinite(rec[folds != f]).all()
    assert lines[0].startswith("cross-fitting 3 folds x 2 epochs on cached features: about")
    assert lines[-1].startswith("fold 3/3: trained on")
    again = CF.crossfit_features(_make_model, src, folds, cfg, file_names=names, workers=1)
    assert np.array_equal(cf.alpha, again.alpha) and np.array_equal(cf.beta, again.beta)


def test_crossfit_in_worker_processes_equals_one_process(tmp_path):
    """The folds train side by side in processes that read memory-mapped copies of the
    features: the same digits as one process (one torch thread per fold model either way),
    whatever the thread count of the calling process; the copies are removed."""
    import torch

    src = _Source(30, seed=2)
    names = [f"img{i:02d}.png" for i in range(30)]
    folds = CF.assign_folds(names, 3, seed=1)
    cfg = CF.FitConfig(epochs=2, batch_size=4, seed=3)
    one = CF.crossfit_features(_make_model, src, folds, cfg, file_names=names,
                               record_dynamics=True, workers=1)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        lines = []
        two = CF.crossfit_features(_make_model, src, folds, cfg, file_names=names,
                                   record_dynamics=True, workers=2, work_dir=tmp_path,
                                   report=lines.append)
    finally:
        torch.set_num_threads(threads)
    assert np.array_equal(one.alpha, two.alpha) and np.array_equal(one.beta, two.beta)
    assert np.array_equal(one.dyn_alpha, two.dyn_alpha, equal_nan=True)
    assert one.train_files == two.train_files
    assert lines[0] == ("cross-fitting 3 folds x 2 epochs on cached features in 2 processes "
                        "(one torch thread each)")
    assert sorted(ln.split(":")[0] for ln in lines[1:]) == ["fold 1/3", "fold 2/3", "fold 3/3"]
    assert list(tmp_path.iterdir()) == []  # the workers' feature files are gone
    # the fold models start from make_model's weights: a changed start gives other scores
    other = CF.crossfit_features(lambda f: _make_model(f + 7), src, folds, cfg,
                                 file_names=names, workers=1)
    assert not np.array_equal(other.alpha, two.alpha)


def test_fit_config_from_train_config():
    tc = {"batch_size": 16, "lr": 0.003, "weight_decay": 0.0, "lr_step": 7, "lr_gamma": 0.5,
          "loss": "log", "kl_anneal_epochs": 4, "seed": 9}
    c = CF.FitConfig.from_train_config(tc, epochs=12)
    assert (c.epochs, c.batch_size, c.lr, c.lr_step, c.loss, c.seed) == (12, 16, 0.003, 7, "log", 9)
    from bddoia_tools.pipelines.train_config import TrainConfig

    d = TrainConfig("s", "o")  # the keys tc leaves out take the training defaults
    assert (c.kl_scale, c.action_pos_weight, c.logit_bce, c.loss_reduction) == (
        d.kl_scale, d.action_pos_weight, d.logit_bce, d.loss_reduction)
    c2 = CF.FitConfig.from_train_config({**tc, "kl_scale": 0.5,
                                         "action_pos_weight": [1, 1, 4, 4]}, epochs=1)
    assert (c2.kl_scale, c2.action_pos_weight) == (0.5, (1.0, 1.0, 4.0, 4.0))
    assert CF.FitConfig(epochs=1).logit_bce == d.logit_bce  # same default
    assert CF.FitConfig.from_train_config({**tc, "logit_bce": 2.0}, epochs=1).logit_bce == 2.0


def test_fold_models_train_the_runs_logit_bce():
    """The fold models optimise the audited run's objective, its evidence-logit BCE included."""
    src = _Source(20, seed=4)
    rows = np.arange(20)
    out = {}
    for c in (0.0, 2.0):
        cfg = CF.FitConfig(epochs=1, batch_size=5, seed=0, logit_bce=c)
        res = CF.fit_on_features(_make_model(0), src, rows, cfg)
        out[c] = CF.evidence_of(res.model, src, rows)[0]
    assert not np.array_equal(out[0.0], out[2.0])


# ----------------------------------------------------------------------------- bddoia audit --folds


def _toy_run(tmp_path, freeze: bool):
    from test_train import make_toy

    from bddoia_tools.pipelines.train import TrainConfig, train

    splits = make_toy(tmp_path / "toy", n={"train": 24, "val": 12, "test": 8})
    run = train(TrainConfig(splits_dir=str(splits), out=str(tmp_path / "run"), image_size=(96, 64),
                            epochs=2, batch_size=8, hidden=16, width=8, seed=0,
                            freeze_backbone=freeze, cache_dir=str(tmp_path / "cache")))
    return splits, run


def _audit(splits, run, tmp_path, out, *extra):
    from click.testing import CliRunner

    from bddoia_tools.cli import cli

    r = CliRunner().invoke(cli, ["audit", "--checkpoint", run.best_checkpoint, str(splits),
                                 "--out", str(out), "--no-augment", "--folds", "3",
                                 "--cache-dir", str(tmp_path / "cache"), *extra])
    assert r.exit_code == 0, r.output
    return r.output


def test_audit_folds_frozen_backbone_out_of_fold_deterministic_and_sharded(tmp_path):
    import duckdb
    import pyarrow.parquet as pq

    from bddoia_tools.pipelines import audit as A
    from bddoia_tools.reports.db import build_database

    splits, run = _toy_run(tmp_path, freeze=True)
    out = tmp_path / "audit"
    text = _audit(splits, run, tmp_path, out)
    assert "cross-fitting 3 folds x" in text and "fold 3/3: trained on" in text
    assert text.count("fold 3/3: trained on") == 1  # a status line once, not also its log
    assert "train scored out of fold (3 folds), training_dynamics: 600 rows" in text
    ls = pq.read_table(out / "label_scores" / "part-0-of-1.parquet").to_pandas()
    train = ls[ls["split"] == "train"]
    assert train["fold"].notna().all() and set(train["fold"]) == {0, 1, 2}
    assert ls[ls["split"] != "train"]["fold"].isna().all()
    dyn = pq.read_table(out / "training_dynamics" / "part-0-of-1.parquet").to_pandas()
    import torch

    # each image is a training row of 2 fold models, each trained best epoch + 1 epochs
    epochs = int(torch.load(run.best_checkpoint, weights_only=True)["epoch"]) + 1
    assert len(dyn) == 24 * 25 and (dyn["n_records"] == 2 * epochs).all()
    for name in A.TABLES:
        assert pq.read_schema(out / name / "part-0-of-1.parquet").remove_metadata() == \
            A.SCHEMAS[name]
    con = duckdb.connect(str(out / "audit.duckdb"), read_only=True)
    info = dict(con.execute("SELECT key, value FROM audit_info").fetchall())
    assert info["folds"] == "3" and "fold NOT NULL" in info["out_of_fold"]
    con.close()
    from bddoia_tools.reports.db import canned_queries, run_query

    oof = run_query(out, canned_queries()["out_of_fold"].read_text())
    assert oof[["split", "out_of_fold", "images"]].values.tolist()[:3] == [
        ["train", True, int((folds_of := train.groupby("fold")["file_name"].nunique())[0])],
        ["train", True, int(folds_of[1])], ["train", True, int(folds_of[2])]]
    assert oof["images"].sum() == 44
    hard = run_query(out, canned_queries()["training_dynamics_hard"].read_text())
    assert len(hard) == 50 and hard["confidence"].is_monotonic_increasing
    kinds = run_query(out, canned_queries()["top_per_kind"].read_text())
    assert len(kinds) > 0 and (kinds["kind_rank"] <= 10).all()
    # same seed -> byte-identical tables
    before = {t: (out / t / "part-0-of-1.parquet").read_bytes() for t in A.TABLES}
    _audit(splits, run, tmp_path, out, "--force")
    assert before == {t: (out / t / "part-0-of-1.parquet").read_bytes() for t in A.TABLES}
    # sharded = unsharded
    sh = tmp_path / "sharded"
    for i in range(2):
        _audit(splits, run, tmp_path, sh, "--shard", f"{i}/2")
    con = duckdb.connect(str(build_database(sh)), read_only=True)
    many = con.execute("SELECT split, file_name, label, alpha, beta, fold FROM label_scores "
                       "ORDER BY split, file_name, label").df()
    d2 = con.execute("SELECT * FROM training_dynamics ORDER BY file_name, label").df()
    con.close()
    one = ls[["split", "file_name", "label", "alpha", "beta", "fold"]].sort_values(
        ["split", "file_name", "label"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(many, one, check_dtype=False)
    pd.testing.assert_frame_equal(
        d2, dyn.sort_values(["file_name", "label"]).reset_index(drop=True), check_dtype=False)


def test_audit_folds_trainable_backbone_trains_whole_models(tmp_path):
    import pyarrow.parquet as pq

    splits, run = _toy_run(tmp_path, freeze=False)
    out = tmp_path / "audit"
    text = _audit(splits, run, tmp_path, out)
    assert "cross-fitting trains 3 whole models" in text and "fold 3/3: trained on" in text
    ls = pq.read_table(out / "label_scores" / "part-0-of-1.parquet").to_pandas()
    assert ls[ls["split"] == "train"]["fold"].notna().all()
    assert not list(out.glob(".folds.*"))  # the fold runs are temporary
    # their recorded training dynamics are kept: each image is a training row of 2 fold runs,
    # each trained best epoch + 1 epochs
    import torch

    assert "train scored out of fold (3 folds), training_dynamics: 600 rows" in text
    dyn = pq.read_table(out / "training_dynamics" / "part-0-of-1.parquet").to_pandas()
    epochs = int(torch.load(run.best_checkpoint, weights_only=True)["epoch"]) + 1
    assert len(dyn) == 24 * 25 and (dyn["n_records"] == 2 * epochs).all()


def test_audit_folds_refuses_bad_values(tmp_path):
    from click.testing import CliRunner

    from bddoia_tools.cli import cli

    splits, run = _toy_run(tmp_path, freeze=True)
    r = CliRunner().invoke(cli, ["audit", "--checkpoint", run.best_checkpoint, str(splits),
                                 "--out", str(tmp_path / "a"), "--folds", "1"])
    assert r.exit_code == 1 and "Error: --folds 1: cross-fitting needs at least 2 folds" in r.output


def test_fold_refit_is_out_of_fold_deterministic_and_starts_as_the_audits_folds():
    src = _Source(24)
    names = [f"img{i:02d}.png" for i in range(24)]
    folds = CF.assign_folds(names, 3, seed=0)
    p1 = CF.FitConfig(epochs=2, batch_size=5, seed=0)
    p2 = CF.FitConfig(epochs=1, batch_size=5, lr=5e-4, seed=0, kl_offset=2)
    import torch

    ref = CF.FoldRefit(_make_model, src, folds, p1, p2, workers=1)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # as after `bddoia train` planned its threads: scores do not move
    try:
        ref.fit(0)  # no phase-2 epoch yet: exactly the audit's fold models
        a0, b0 = ref.scores()
    finally:
        torch.set_num_threads(threads)
    cf = CF.crossfit_features(_make_model, src, folds, p1, file_names=names, workers=2)
    assert np.array_equal(a0, cf.alpha) and np.array_equal(b0, cf.beta)
    ref.fit(2)
    a2, b2 = ref.scores()
    assert np.isfinite(a2).all() and not np.array_equal(a2, a0)
    for f in range(3):  # never trained on the fold it scores
        assert set(ref.trained[f].tolist()) == set(np.nonzero(folds != f)[0].tolist())
    # a round depends only on the number of phase-2 epochs (so resume re-audits identically)
    fresh = CF.FoldRefit(_make_model, src, folds, p1, p2, workers=1)
    fresh.fit(2)
    assert np.array_equal(fresh.scores()[0], a2) and np.array_equal(fresh.scores()[1], b2)
    # a leak is caught
    ref.trained[0] = np.arange(24)
    with pytest.raises(RuntimeError, match="fold 0 model trained on"):
        CF.check_out_of_fold(folds, ref.trained)


def test_audit_folds_reads_the_audits_fold_column(tmp_path):
    import pandas as pd

    from bddoia_tools.errors import ConfigError

    d = tmp_path / "audit" / "label_scores"
    d.mkdir(parents=True)
    rows = [{"split": "train", "file_name": f"a{i}.png", "fold": i % 2} for i in range(4)]
    rows += [{"split": "val", "file_name": "v.png", "fold": None}]
    pd.DataFrame(rows).astype({"fold": "Int16"}).to_parquet(d / "part-0-of-1.parquet")
    assert CF.audit_root_of(tmp_path / "audit" / "reweighting" / "part-0-of-1.parquet") == \
        tmp_path / "audit"
    f = CF.audit_folds(tmp_path / "audit", ["a3.png", "a0.png", "a1.png"])
    assert f.tolist() == [1, 0, 1] and f.dtype == np.int16
    with pytest.raises(ConfigError, match="no fold for 1 train image"):
        CF.audit_folds(tmp_path / "audit", ["a0.png", "zz.png"])
    pd.DataFrame([{"split": "train", "file_name": "a0.png", "fold": None}]).astype(
        {"fold": "Int16"}).to_parquet(d / "part-0-of-1.parquet")
    assert CF.audit_folds(tmp_path / "audit", ["a0.png"]) is None  # in-sample audit
    assert CF.audit_folds(tmp_path / "nothing", ["a0.png"]) is None


def test_crossfit_workers_full_disk_is_an_error_and_leaves_nothing(tmp_path, monkeypatch):
    import errno

    from bddoia_tools.errors import OutputError

    def full(source, n, folder, chunk=1024):
        (folder / "global_map.npy").write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(CF.ArraySource, "write", staticmethod(full))
    src = _Source(12)
    names = [f"i{i}.png" for i in range(12)]
    folds = CF.assign_folds(names, 2, seed=0)
    with pytest.raises(OutputError, match=r"No space left on device.*it was removed"):
        CF.crossfit_features(_make_model, src, folds, CF.FitConfig(epochs=1, batch_size=4),
                             file_names=names, workers=2, work_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_crossfit_a_dead_worker_is_an_error_not_a_hang(tmp_path, monkeypatch):
    """A worker that dies (here: its start fails, as when it is killed) breaks the pool: an
    Error that says so, at once, never a wait for a result that will not come."""
    from bddoia_tools.errors import ResourceError

    monkeypatch.setattr(CF.ArraySource, "write", staticmethod(lambda *a, **k: None))  # no files
    src = _Source(12)
    names = [f"i{i}.png" for i in range(12)]
    folds = CF.assign_folds(names, 2, seed=0)
    with pytest.raises(ResourceError, match="worker process died"):
        CF.crossfit_features(_make_model, src, folds, CF.FitConfig(epochs=1, batch_size=4),
                             file_names=names, workers=2, work_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []
