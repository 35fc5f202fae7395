"""For train, audit, report, explain, export and apply: a full disk at any of
their writes gives one `Error:` line and exit 1, leaves no temp file and nothing that reads as
complete; a killed run's temps (of a dead pid) are swept by the next run."""

from __future__ import annotations

import csv
import errno
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_apply import make_dataset
from test_audit import config, fake_predictor, fake_scorer_factory, make_audit_fixture
from test_reliability_oserrors import _assert_error, _fail_on_write, _no_temps

from bddoia_tools.atomic import host_tag
from bddoia_tools.cli import cli
from bddoia_tools.outputs import incomplete_reasons, read_marker
from bddoia_tools.pipelines import audit as A
from bddoia_tools.pipelines.audit import run as R

DEAD = 2**22 + 4321  # above any default pid_max: no such process


def _stale(folder: Path, name: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / f".{name}.{DEAD}.h{host_tag()}.abc.bddoia-tmp"
    p.write_bytes(b"x" * 64)
    return p


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    pytest.importorskip("torch")
    from test_train import _cfg, make_toy

    from bddoia_tools.pipelines.train import train

    root = tmp_path_factory.mktemp("osc")
    splits = make_toy(root / "toy", {"train": 12, "val": 8, "test": 4}, seed=9)
    s = train(_cfg(splits, root / "run", epochs=1))
    return {"root": root, "splits": splits, "best": Path(s.best_checkpoint),
            "image": root / "toy" / "data" / "test0000.png"}


@pytest.fixture(scope="module")
def audited(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("osa")
    make_dataset(root)
    make_audit_fixture(root)
    A.run_audit(config(root), predictor=fake_predictor, scorer_factory=fake_scorer_factory)
    return root


@pytest.mark.parametrize("nth", [2, 3, 4])  # write 1 is the marker; then config, cache, checkpoints
def test_train_disk_full(run, tmp_path, monkeypatch, nth):
    out = tmp_path / "t"
    _fail_on_write(monkeypatch, nth, errno.ENOSPC, "No space left on device")
    res = CliRunner().invoke(cli, ["train", str(run["splits"]), "--out", str(out), "--epochs",
                                   "1", "--image-size", "96x64", "--cache-dir",
                                   str(tmp_path / "c")])
    _assert_error(res, "No space left on device")
    _no_temps(out)
    if out.exists():  # nothing complete-looking: the marker says so
        assert read_marker(out, "train")["complete"] is False


def test_train_sweeps_its_stale_temps(run, tmp_path):
    out = tmp_path / "t"
    from test_train import _cfg

    from bddoia_tools.pipelines.train import train

    train(_cfg(run["splits"], out, epochs=1))
    stale = _stale(out, "last.pt")
    train(_cfg(run["splits"], out, epochs=2, resume=True))
    assert not stale.exists() and read_marker(out, "train")["complete"] is True


@pytest.mark.parametrize("nth", [2, 4, 7])  # marker is write 1; six tables, a JSON
def test_audit_disk_full(audited, tmp_path, monkeypatch, nth):
    out = tmp_path / "a"
    _fail_on_write(monkeypatch, nth, errno.ENOSPC, "No space left on device")
    with pytest.raises(Exception) as exc:
        A.run_audit(config(audited, out=out), predictor=fake_predictor,
                    scorer_factory=fake_scorer_factory)
    assert "No space left on device" in str(exc.value)
    from bddoia_tools.errors import OutputError

    assert isinstance(exc.value, OutputError)
    _no_temps(out)
    assert not R.audit_completeness(out).complete


def test_audit_cli_disk_full_is_an_error_line(run, tmp_path, monkeypatch):
    out = tmp_path / "a"
    _fail_on_write(monkeypatch, 3, errno.ENOSPC, "No space left on device")
    res = CliRunner().invoke(cli, ["audit", "--checkpoint", str(run["best"]), str(run["splits"]),
                                   "--out", str(out), "--no-augment"])
    _assert_error(res, "No space left on device")
    _no_temps(out)
    assert not R.audit_completeness(out).complete


def test_report_disk_full_leaves_no_report(audited, tmp_path, monkeypatch):
    out = tmp_path / "rep"
    stale_dir = tmp_path / f".rep.{DEAD}.h{host_tag()}.abc.bddoia-tmp"
    stale_dir.mkdir()
    (stale_dir / "index.html").write_text("old")
    _fail_on_write(monkeypatch, 1, errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(Path, "write_text", _failing_write_text)
    res = CliRunner().invoke(cli, ["report", str(audited / "audit"), "--out", str(out)])
    _assert_error(res, "No space left on device")
    assert not (out / "index.html").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".bddoia-tmp")] == []


def _failing_write_text(self, *a, **kw):
    raise OSError(errno.ENOSPC, "No space left on device", str(self))


def test_report_sweeps_a_killed_runs_temp_folder(audited, tmp_path):
    out = tmp_path / "rep"
    stale_dir = tmp_path / f".rep.{DEAD}.h{host_tag()}.abc.bddoia-tmp"
    stale_dir.mkdir()
    (stale_dir / "index.html").write_text("old")
    res = CliRunner().invoke(cli, ["report", str(audited / "audit"), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert not stale_dir.exists() and (out / "index.html").is_file()


def test_export_disk_full_and_sweep(audited, tmp_path, monkeypatch):
    out = tmp_path / "ls"
    stale = _stale(out, "tasks.json")
    with monkeypatch.context() as m:
        _fail_on_write(m, 3, errno.ENOSPC, "No space left on device")  # marker, tasks, config
        res = CliRunner().invoke(cli, ["export", str(audited / "audit"), "--to", "labelstudio",
                                       "--out", str(out)])
    _assert_error(res, "No space left on device")
    _no_temps(out)
    assert not stale.exists()
    assert read_marker(out, "export")["complete"] is False
    res = CliRunner().invoke(cli, ["export", str(audited / "audit"), "--to", "labelstudio",
                                   "--out", str(out), "--force"])
    assert res.exit_code == 0, res.output
    assert read_marker(out, "export")["complete"] is True


def test_explain_disk_full_and_sweep(run, tmp_path, monkeypatch):
    out = tmp_path / "x"
    stale = _stale(out, "test0000.png")
    args = ["explain", "--checkpoint", str(run["best"]), str(run["image"]), "--out", str(out)]
    with monkeypatch.context() as m:
        _fail_on_write(m, 2, errno.ENOSPC, "No space left on device")  # marker, then the PNG
        res = CliRunner().invoke(cli, args)
    _assert_error(res, "No space left on device")
    _no_temps(out)
    assert not stale.exists() and not (out / "test0000.png").exists()
    assert read_marker(out, "explain")["complete"] is False
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert incomplete_reasons(out, "explain") == [] and read_marker(out, "explain")["complete"]


def test_apply_disk_full_and_sweep(audited, tmp_path, monkeypatch):
    fixes = tmp_path / "fixes.csv"
    with fixes.open("w", newline="") as f:
        w = csv.DictWriter(f, ["split", "file_name", "label", "value", "action"])
        w.writeheader()
        w.writerow({"split": "train", "file_name": "train0001.png", "label": "A1", "value": 1,
                    "action": "set"})
    new = tmp_path / "new"
    stale = _stale(new, "changes.csv")
    with monkeypatch.context() as m:
        _fail_on_write(m, 3, errno.ENOSPC, "No space left on device")
        res = CliRunner().invoke(cli, ["apply", str(audited), str(fixes), "--out", str(new)])
    _assert_error(res, "No space left on device")
    _no_temps(new)
    assert not stale.exists()
    assert read_marker(new, "apply")["complete"] is False
