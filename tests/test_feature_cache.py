"""The feature cache with several writers at once (sharded extraction)."""

import multiprocessing as mp

import numpy as np
import pandas as pd

from bddoia_tools.pipelines.features import FeatureCache


def arrays(n: int, fill: float) -> dict[str, np.ndarray]:
    return {"global": np.full((n, 2, 3, 4), fill, np.float16),
            "local": np.full((n, 5, 6), fill, np.float16),
            "boxes": np.full((n, 5, 4), fill, np.float32),
            "mask": np.ones((n, 5), bool)}


def test_two_writers_with_stale_indexes_lose_nothing(tmp_path):
    a, b = FeatureCache(tmp_path, "k"), FeatureCache(tmp_path, "k")
    a.index(), b.index()  # both read the (empty) index before either writes
    a.add(["x1", "x2"], arrays(2, 1.0))
    b.add(["y1"], arrays(1, 2.0))
    a.add(["x3"], arrays(1, 3.0))
    fresh = FeatureCache(tmp_path, "k")
    got = fresh.gather(["y1", "x3", "x1"])
    assert got.global_map[:, 0, 0, 0].tolist() == [2.0, 3.0, 1.0]
    assert len(fresh.index()) == 4


def _writer(args):
    root, i = args
    FeatureCache(root, "k").add([f"w{i}-{j}" for j in range(3)], arrays(3, float(i)))


def test_concurrent_processes_fill_one_cache(tmp_path):
    with mp.get_context("spawn").Pool(2) as pool:
        pool.map(_writer, [(str(tmp_path), i) for i in range(6)])
    c = FeatureCache(tmp_path, "k")
    assert len(c.index()) == 18
    got = c.gather([f"w{i}-1" for i in range(6)])
    assert got.local[:, 0, 0].tolist() == [float(i) for i in range(6)]


def test_killed_writer_leaves_nothing_visible(tmp_path):
    d = tmp_path / "k"
    d.mkdir()
    np.save(d / "shard-deadbeef.global.npy", np.zeros((1, 2, 3, 4), np.float16))  # no index
    c = FeatureCache(tmp_path, "k")
    assert len(c.index()) == 0
    assert c.lookup(["missing"])[0].tolist() == [-1]
    c.add(["new"], arrays(1, 7.0))
    assert FeatureCache(tmp_path, "k").gather(["new"]).boxes[0, 0, 0] == 7.0


def test_sharded_extraction_fills_one_cache(tmp_path):
    from click.testing import CliRunner
    from test_train import _cfg, make_toy

    from bddoia_tools.cli import cli
    from bddoia_tools.pipelines.train import train

    toy = make_toy(tmp_path / "toy")  # the splits folder
    frozen = tmp_path / "frozen"
    train(_cfg(toy, frozen, freeze_backbone=True, epochs=1, use_cache=False))
    cache = tmp_path / "fc"
    outs = []
    for shard in ("0/2", "1/2"):
        r = CliRunner().invoke(cli, ["features", "--checkpoint", str(frozen / "best.pt"),
                                     str(toy), "--shard", shard,
                                     "--cache-dir", str(cache)])
        assert r.exit_code == 0, r.output
        outs.append(r.output)
    total = sum(len(pd.read_parquet(p)) for p in cache.glob("*/index-*.parquet"))
    assert total == 64 + 32 + 32  # the two shards cover every image once
    # a full pass now finds everything cached
    r = CliRunner().invoke(cli, ["features", "--checkpoint", str(frozen / "best.pt"),
                                 str(toy), "--cache-dir", str(cache)])
    assert r.exit_code == 0 and "train shard 0/1: 64 images, 0 computed, 64 already cached" in r.output
    # a trainable extractor has nothing to cache
    live = tmp_path / "live"
    train(_cfg(toy, live, epochs=1))
    r = CliRunner().invoke(cli, ["features", "--checkpoint", str(live / "best.pt"),
                                 str(toy), "--cache-dir", str(cache)])
    assert r.exit_code == 1 and "not cached" in r.output
