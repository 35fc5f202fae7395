"""Progress and logs: plain lines without a TTY, one line per epoch, --quiet, --log-file."""

from __future__ import annotations

import json
import logging
import re

import pytest
from click.testing import CliRunner

from bddoia_tools.cli import cli
from bddoia_tools.progress import configure_logging, format_duration, progress

EPOCH_LINE = re.compile(
    r"^epoch (\d+)/(\d+) \(phase 1\): train_loss \d+\.\d{4} val_loss \d+\.\d{4} val_auc \d\.\d{4} "
    r"action F1all \d\.\d{3} explanation F1all \d\.\d{3}( \*)? \| \d+\.\d+s, ETA \S+$", re.M)


@pytest.fixture(autouse=True)
def _reset_logging():
    yield
    configure_logging(0)  # leave no file handler open for the next test


def test_plain_lines_without_a_tty(caplog):
    caplog.set_level(logging.INFO, logger="bddoia")
    out = list(progress(range(4), total=4, desc="images", unit="img", enabled=False, interval=0))
    assert out == [0, 1, 2, 3]
    msgs = [r.getMessage() for r in caplog.records if r.name == "bddoia.progress"]
    assert [m.split(",")[0] for m in msgs] == [
        "images: 1/4 img (25%)", "images: 2/4 img (50%)", "images: 3/4 img (75%)",
        "images: 4/4 img (100%)"]
    assert all("ETA" in m for m in msgs)


def test_short_step_stays_quiet_and_long_interval_logs_nothing(caplog):
    caplog.set_level(logging.INFO, logger="bddoia")
    assert list(progress(iter("abc"), desc="x", enabled=False, interval=3600)) == ["a", "b", "c"]
    assert not [r for r in caplog.records if r.name == "bddoia.progress"]


def test_format_duration():
    assert [format_duration(s) for s in (0, 59.4, 75.2, 3725)] == ["0s", "59s", "1m15s",
                                                                  "1h02m05s"]


def test_quiet_and_verbose_exclude_each_other():
    res = CliRunner().invoke(cli, ["--quiet", "--verbose", "inspect", "--help"])
    assert res.exit_code == 2 and "--quiet and --verbose exclude each other" in res.output


def test_log_file_that_cannot_be_opened_is_an_error(tmp_path):
    res = CliRunner().invoke(cli, ["--log-file", str(tmp_path), "inspect", str(tmp_path)])
    assert res.exit_code == 2 and "is a directory" in res.output
    (tmp_path / "f").write_text("x")
    res = CliRunner().invoke(cli, ["--log-file", str(tmp_path / "f" / "run.log"), "inspect",
                                   str(tmp_path)])
    assert res.exit_code == 1 and res.output.startswith("Error: "), res.output


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    from test_train import make_toy

    return make_toy(tmp_path_factory.mktemp("toy"), n={"train": 16, "val": 8, "test": 4})


def _train_args(toy, out, tmp_path):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"hidden": 16, "width": 8, "torch_threads": 1,
                               "cache_dir": str(tmp_path / "cache")}))
    return ["train", str(toy), "--out", str(out), "--config", str(cfg), "--epochs", "3",
            "--image-size", "96x64", "--batch-size", "8", "--patience", "5"]


def test_train_prints_one_line_per_epoch_without_a_tty(toy, tmp_path):
    log_file = tmp_path / "logs" / "run.log"
    res = CliRunner().invoke(cli, ["--log-file", str(log_file),
                                   *_train_args(toy, tmp_path / "run", tmp_path)])
    assert res.exit_code == 0, res.output
    lines = EPOCH_LINE.findall(res.stderr)
    assert [(int(a), int(b)) for a, b, _ in lines] == [(1, 3), (2, 3), (3, 3)]
    assert lines[0][2] == " *"  # the first epoch is always a new best
    last = next(ln for ln in res.stderr.splitlines() if ln.startswith("epoch 3/3"))
    assert last.endswith("ETA 0s")
    text = log_file.read_text()
    assert len(re.findall(r"INFO bddoia\.train: epoch \d/3 \(phase 1\)", text)) == 3
    # the command's own lines are in the file too: its status line (stderr) and its result
    # (stdout, the best checkpoint's path), so the file alone tells what the run printed
    assert re.search(r"INFO bddoia\.status: trained 3 epochs on 16 images", text)
    best = str(tmp_path / "run" / "best.pt")
    assert res.stdout.strip() == best
    assert f"INFO bddoia.result: {best}" in text
    assert "trained 3 epochs" not in res.stdout and "trained 3 epochs" in res.stderr


def test_quiet_silences_epoch_lines_but_not_the_log_file(toy, tmp_path):
    log_file = tmp_path / "run.log"
    res = CliRunner().invoke(cli, ["--quiet", "--log-file", str(log_file),
                                   *_train_args(toy, tmp_path / "run", tmp_path)])
    assert res.exit_code == 0, res.output
    assert not EPOCH_LINE.findall(res.stderr)
    assert "epoch 1/3" not in res.stderr
    assert "trained 3 epochs" not in res.stderr  # status lines are hidden, results are not
    assert res.stdout.strip() == str(tmp_path / "run" / "best.pt")
    assert "bddoia.status: trained 3 epochs" in log_file.read_text()
    assert len(re.findall(r"bddoia\.train: epoch \d/3", log_file.read_text())) == 3


def test_log_file_that_is_a_fifo_is_refused_at_once(tmp_path):
    import os
    import subprocess
    import sys

    fifo = tmp_path / "log.fifo"
    os.mkfifo(fifo)
    # in a subprocess: the old open() blocked forever here
    res = subprocess.run([sys.executable, "-m", "bddoia_tools", "--log-file", str(fifo),
                          "inspect", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1, res.stderr
    assert res.stderr.startswith("Error: ") and "Traceback" not in res.stderr
    assert "regular file" in res.stderr


@pytest.mark.parametrize("path", ["/dev/full", "/dev/null"])
def test_log_file_that_is_a_device_is_refused(path, tmp_path):
    res = CliRunner().invoke(cli, ["--log-file", path, "inspect", str(tmp_path)])
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert "--log-file is a character device; give a regular file" in res.output, res.output


def test_a_write_error_on_the_log_is_one_warning_not_a_traceback(tmp_path, capsys):
    from bddoia_tools.progress import status

    log_file = tmp_path / "run.log"
    configure_logging(0, log_file)
    handler = next(h for h in logging.getLogger("bddoia").handlers
                   if getattr(h, "path", None) == log_file)
    handler.stream.close()
    handler.stream = open("/dev/full", "w", encoding="utf-8")  # noqa: SIM115 (the handler owns it)
    for i in range(3):
        status(f"line {i}")
    err = capsys.readouterr().err
    assert err.count("warning: the log file cannot be written") == 1, err
    assert "No space left on device (ENOSPC)" in err
    assert "Traceback" not in err and "Logging error" not in err
    assert "line 2" in err  # stderr still gets every line
    assert (tmp_path / "run.log").read_text() == ""
