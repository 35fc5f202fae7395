"""benchmarks/checkout.py: a baseline run imports the baseline checkout, not this one."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from benchmark_module import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def _helper():
    return load_benchmark("checkout")


def test_a_child_in_the_baseline_checkout_imports_the_baseline(tmp_path, monkeypatch):
    ck = _helper()
    old = tmp_path / "old"
    (old / "bddoia_tools").mkdir(parents=True)
    (old / "bddoia_tools" / "__init__.py").write_text("MARK = 'old'\n")
    (old / "bddoia_tools" / "__main__.py").write_text("print('old checkout')\n")
    monkeypatch.chdir(ROOT)  # where a user starts the benchmark, with this checkout installed
    assert ck.check_imports_from(old) == (old / "bddoia_tools").resolve()
    env = ck.checkout_env(old)
    # PYTHONPATH alone loses to the working directory: the bug the helper exists for
    here = subprocess.run([sys.executable, "-m", "bddoia_tools"], env=env, cwd=ROOT,
                          capture_output=True, text=True)
    assert "old checkout" not in here.stdout
    there = subprocess.run([sys.executable, "-m", "bddoia_tools"], env=env, cwd=old,
                           capture_output=True, text=True)
    assert there.stdout.strip() == "old checkout"


def test_a_folder_without_the_package_is_refused(tmp_path):
    ck = _helper()
    with pytest.raises(SystemExit, match="not from that checkout"):
        ck.check_imports_from(tmp_path)


def test_bench_demo_rounds_interleave_abba(monkeypatch):
    """``--rounds K`` alternates the checkouts' order every round, so that a host that drifts
    steadily faster or slower favours neither; every (checkout, mode) gets K runs."""
    bd = load_benchmark("bench_demo")
    calls = []

    def fake(a, work, name, src, mode, k):
        calls.append((mode, k, name))
        return {"wall": float(len(calls)), "cpu": 1.0, "load": 0.0}

    monkeypatch.setattr(bd, "run_once", fake)
    a = type("A", (), {"modes": ["quiet", "busy"], "rounds": 3})()
    runs = bd.measure_all(a, Path("."), [("this", ROOT), ("baseline", ROOT)])
    names = [n for _, _, n in calls]
    assert names == ["this", "baseline", "baseline", "this", "this", "baseline"] * 2
    assert [m for m, _, _ in calls] == ["quiet"] * 6 + ["busy"] * 6
    assert {key: len(v) for key, v in runs.items()} == {
        ("this", "quiet"): 3, ("baseline", "quiet"): 3, ("this", "busy"): 3,
        ("baseline", "busy"): 3}
    assert bd._median(runs[("this", "quiet")], "wall") == 4.0  # runs 1, 4, 5
    # busy / quiet ratios need quiet first, whatever order --modes names them in
    assert bd.parse_modes("busy,quiet") == ["quiet", "busy"] == bd.parse_modes(" quiet, busy")
    assert bd.parse_modes("busy") == ["busy"]
    assert bd.parse_modes("fast") == [] == bd.parse_modes("")
