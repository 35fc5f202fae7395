"""`bddoia demo` end to end at a reduced size (n = 200, one epoch per phase)."""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

from bddoia_tools.cli import cli
from bddoia_tools.cli.demo import SUMMARY_COLUMNS, DemoConfig, clean_findings, run_demo
from bddoia_tools.errors import ConfigError, OutputExistsError


def test_clean_findings_keeps_nonzero_codes():
    report = {"records": 10, "kept": 7,
              "per_code": {"confuse": {"train": 2, "total": 2}, "bad_size": {"total": 0}},
              "per_split": {"train": {"before": 10, "after": 7}},
              "duplicates": {"groups": 1, "cross_split_groups": 0, "label_conflict_groups": 1}}
    assert clean_findings(report) == {
        "records": 10, "kept": 7, "per_code": {"confuse": 2},
        "per_split": {"train": {"before": 10, "after": 7}}, "duplicate_groups": 1,
        "cross_split_groups": 0, "label_conflict_groups": 1}


def test_config_and_output_guards(tmp_path):
    with pytest.raises(ConfigError, match="too small"):
        DemoConfig(out=tmp_path, n=10).validate()
    other = tmp_path / "not_a_demo"
    other.mkdir()
    (other / "precious.txt").write_text("keep me")
    with pytest.raises(OutputExistsError, match="pass --force"):
        run_demo(DemoConfig(out=other, n=200), log=lambda s: None)
    with pytest.raises(OutputExistsError, match="does not look like a demo folder"):
        run_demo(DemoConfig(out=other, n=200, force=True), log=lambda s: None)
    assert (other / "precious.txt").read_text() == "keep me"


class _Srcs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs: list[str] = []

    def handle_starttag(self, tag, attrs):
        d = dict(attrs)
        if tag == "img":
            self.srcs.append(d["src"])


def test_demo_end_to_end_small(tmp_path):
    # ~6 s on 2 idle cores: part of the default suite, as CI should run the whole pipeline
    out = tmp_path / "demo"
    r = CliRunner().invoke(cli, ["demo", "--out", str(out), "--n", "200", "--epochs", "1",
                                 "--epochs-phase2", "1", "--explain", "2", "--workers", "2"])
    assert r.exit_code == 0, r.output
    # the summary: both phases, clean's findings, the report, the database, two queries
    assert "Phase 1 (EDL) vs phase 2 (SP + RW) on test:" in r.output
    assert "phase 1" in r.output and "phase 2" in r.output
    assert f"report:   {out / 'report' / 'index.html'}" in r.output
    assert f"database: {out / 'audit' / 'audit.duckdb'}" in r.output
    assert r.output.count("bddoia query ") == 2
    assert "near_duplicate" in r.output  # synth plants near duplicates; clean finds them
    for stage in ("[1/9] synth", "[5/9] audit", "[8/9] explain", "[9/9] report"):
        assert stage in r.output
    summary = json.loads((out / "demo_summary.json").read_text())
    assert set(summary["metrics"]) == {"phase 1", "phase 2"}
    assert set(summary["metrics"]["phase 1"]) == set(SUMMARY_COLUMNS)
    assert summary["clean"]["records"] > summary["clean"]["kept"] > 0
    # what the digits depend on besides the seed is recorded
    assert summary["machine"]["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert summary["machine"]["torch"] == torch.__version__ and summary["machine"]["cpu"]
    for key in ("phase 1", "phase 2"):
        assert Path(summary["checkpoints"][key]).is_file()
    assert (out / "audit" / "audit.duckdb").is_file()
    assert (out / "runs" / "phase1" / "eval_test.json").is_file()
    assert (out / "runs" / "phase2" / "eval_test.json").is_file()
    assert len(summary["explain"]) == 2 and all(Path(p).is_file() for p in summary["explain"])
    # the report references only files that exist, and every section has its inputs
    index = out / "report" / "index.html"
    p = _Srcs()
    p.feed(index.read_text(encoding="utf-8"))
    assert len(p.srcs) > 10
    assert all((index.parent / s).is_file() for s in p.srcs)
    assert 'class="absent"' not in index.read_text(encoding="utf-8")
    # a second run refuses to clobber without --force
    r2 = CliRunner().invoke(cli, ["demo", "--out", str(out), "--n", "200"])
    assert r2.exit_code == 1 and "pass --force" in r2.output


def test_demo_digits_do_not_depend_on_the_cpus_or_the_load(tmp_path, monkeypatch):
    """The demo trains with one torch thread whatever the machine, so the CPUs it
    finds and the load beside it (which size the decode workers and process pools) do not move
    its numbers: two runs on "different machines" agree to the last bit."""
    import pandas as pd

    import bddoia_tools.pipelines.train as T

    runs = {}
    for name, cpus, others, workers in (("one_cpu", 1, 0.0, 1), ("busy_4cpu", 4, 2.6, 2)):
        monkeypatch.setattr(T, "available_cpus", lambda c=cpus: c)
        monkeypatch.setattr(T, "others_load", lambda sample_s=0.25, o=others: o)
        out = tmp_path / name
        res = run_demo(DemoConfig(out=out, n=150, epochs_phase1=2, epochs_phase2=1, explain=0,
                                  workers=workers), log=lambda s: None)
        m = pd.concat([pd.read_parquet(out / "runs" / r / "metrics.parquet") for r in
                       ("phase1", "phase2")], ignore_index=True)
        assert set(m["torch_threads"]) == {1}
        runs[name] = (res.metrics, m[["train_loss", "val_loss", "val_auc"]])
    assert runs["one_cpu"][0] == runs["busy_4cpu"][0]
    pd.testing.assert_frame_equal(runs["one_cpu"][1], runs["busy_4cpu"][1], check_exact=True)
