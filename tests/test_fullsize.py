"""At full size: the report's curves stay bounded, and benchmarks/bench_fullsize.py measures and
scores what it says it does (its stage runner, the clean step's recall of planted defects)."""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from benchmark_module import load_benchmark
from matplotlib.axes import Axes

from bddoia_tools.reports import figures


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_fullsize")


def test_curve_points_keeps_short_curves_and_thins_long_ones_to_the_limit():
    x = np.arange(10.0)
    a, b = figures.curve_points(x, x * 2, limit=10)
    assert a is not None and np.array_equal(a, x) and np.array_equal(b, x * 2)
    x = np.linspace(0, 1, 1_000_001)
    a, b = figures.curve_points(x, 1 - x, limit=500)
    assert len(a) == len(b) == 500
    assert (a[0], a[-1], b[0], b[-1]) == (0.0, 1.0, 1.0, 0.0)
    assert np.all(np.diff(a) > 0)


def test_full_size_risk_and_roc_figures_draw_a_bounded_number_of_vertices(tmp_path,
                                                                         monkeypatch):
    drawn: list[int] = []
    plot = Axes.plot

    def spy(self, *args, **kw):
        if len(args) >= 2 and np.ndim(args[0]) == 1:
            drawn.append(len(args[0]))
        return plot(self, *args, **kw)

    monkeypatch.setattr(Axes, "plot", spy)
    rng = np.random.default_rng(0)
    n = 400_000  # 16,082 train images x 25 labels
    errors, u = rng.random(n) < 0.2, rng.random(n)
    _, aurc = figures.risk_coverage_curves({"train": (errors, u)}, tmp_path / "rc.png")
    figures.error_roc_curves({"train": (errors, u)}, tmp_path / "roc.png")
    assert (tmp_path / "rc.png").stat().st_size > 0 and (tmp_path / "roc.png").is_file()
    assert drawn and max(drawn) <= figures.MAX_CURVE_POINTS, drawn
    order = np.argsort(u, kind="stable")  # AURC still from every entry
    assert aurc["train"] == pytest.approx(float(np.mean(np.cumsum(errors[order])
                                                        / np.arange(1, n + 1))))


def test_stage_runner_measures_a_real_command(bench, tmp_path):
    lines: list[str] = []
    row = bench.run_stage("help", ["--help"], tmp_path, lines.append)
    assert row["rc"] == 0 and row["wall_s"] > 0 and row["cpu_s"] >= 0
    assert row["peak_rss_mb"] > 10  # a Python process with click loaded
    assert 0 < row["silent_s"] <= row["wall_s"] + 0.1
    assert any("Usage:" in x for x in lines)
    with pytest.raises(SystemExit, match="stage bad failed"):
        bench.run_stage("bad", ["no-such-command"], tmp_path, lines.append)


def test_tree_rss_counts_children(bench):
    import subprocess
    import sys
    import time

    mine = bench.tree_rss(os.getpid())
    p = subprocess.Popen([sys.executable, "-c", "import time; x = bytearray(200 << 20); "
                          "x[::4096] = b'1' * len(x[::4096]); time.sleep(30)"])
    try:
        deadline = time.time() + 20
        while time.time() < deadline and bench.tree_rss(os.getpid()) < mine + (150 << 20):
            time.sleep(0.1)
        assert bench.tree_rss(os.getpid()) >= mine + (150 << 20)
    finally:
        p.kill()
        p.wait()


def test_clean_recall_counts_a_pair_found_on_either_record(bench, tmp_path):
    truth = {"defects": [
        {"code": "exact_duplicate", "split": "train", "file_name": "b.jpg",
         "of": {"split": "train", "file_name": "a.jpg"}},
        {"code": "near_duplicate", "split": "test", "file_name": "d.jpg",
         "of": {"split": "train", "file_name": "c.jpg"}},
        {"code": "confuse", "split": "val", "file_name": "e.jpg", "of": None},
        {"code": "confuse", "split": "val", "file_name": "f.jpg", "of": None},
    ]}
    (tmp_path / "truth.json").write_text(json.dumps(truth))
    rows = [("train", "a.jpg", ["exact_duplicate"]), ("train", "b.jpg", []),
            ("train", "c.jpg", []), ("test", "d.jpg", ["exact_duplicate"]),
            ("val", "e.jpg", ["confuse"]), ("val", "f.jpg", None)]
    pq.write_table(pa.table({"split": [r[0] for r in rows], "file_name": [r[1] for r in rows],
                             "issues": pa.array([r[2] for r in rows], pa.list_(pa.string()))}),
                   tmp_path / "manifest.parquet")
    got = bench.clean_recall(tmp_path, tmp_path / "manifest.parquet")
    assert got == {"confuse": (1, 2), "exact_duplicate": (1, 1), "near_duplicate": (0, 1)}
