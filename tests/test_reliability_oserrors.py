"""OS errors (disk full, ``ulimit -f``, /proc, a file on the way, a non-UTF-8 name,
permission denied) give ``Error: ...`` and exit 1, never a traceback, and leave no temp file and
nothing that looks complete."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

import bddoia_tools.atomic as atomic
import bddoia_tools.tables as tables
from bddoia_tools.cli import cli
from bddoia_tools.errors import OutputError, describe_os_error

CLEAN_FILES = ("manifest.parquet", "duplicates.parquet", "clean_report.json")
SPLIT_FILES = ("train.parquet", "val.parquet", "test.parquet", "leakage.json",
               "distribution.json")


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rel_os") / "ds"
    res = CliRunner().invoke(cli, ["synth", str(root), "--n", "40", "--size", "160x90",
                                   "--workers", "1"])
    assert res.exit_code == 0, res.output
    return root


@pytest.fixture(scope="module")
def cleaned(ds, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rel_os_clean") / "out"
    res = CliRunner().invoke(cli, ["clean", str(ds), "--out", str(out), "--workers", "1"])
    assert res.exit_code == 0, res.output
    return out


def _fail_on_write(monkeypatch, nth: int, err: int, msg: str) -> list[str]:
    """Make the ``nth`` file write fail half-way with ``err`` (as a full disk does)."""
    seen: list[str] = []
    real = atomic._write_file

    def write(tmp: Path, data) -> None:
        seen.append(tmp.name)
        if len(seen) == nth:
            with open(tmp, "wb") as f:
                f.write(bytes(data)[: len(data) // 2])
            raise OSError(err, msg, str(tmp))
        real(tmp, data)

    monkeypatch.setattr(atomic, "_write_file", write)
    return seen


def _no_temps(folder: Path) -> None:
    left = [p for p in folder.rglob("*") if p.name.endswith(tables.TEMP_SUFFIX)] \
        if folder.exists() else []
    assert left == []


def _assert_error(res, *parts: str) -> None:
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    assert res.output.count("Error: ") == 1
    for p in parts:
        assert p in res.output, res.output


@pytest.mark.parametrize("nth", [1, 2, 3])
def test_clean_disk_full_at_each_output(ds, tmp_path, monkeypatch, nth):
    seen = _fail_on_write(monkeypatch, nth + 1, errno.ENOSPC, "No space left on device")
    out = tmp_path / "out"  # (the first write is the "incomplete" marker)
    res = CliRunner().invoke(cli, ["clean", str(ds), "--out", str(out), "--workers", "1"])
    name = seen[-1].split(".")[1] + "." + seen[-1].split(".")[2]
    _assert_error(res, f"{out / name}: No space left on device (ENOSPC); the disk is full")
    assert name == CLEAN_FILES[nth - 1]
    _no_temps(tmp_path)
    assert not (out / CLEAN_FILES[nth - 1]).exists()
    from bddoia_tools.outputs import read_marker

    assert read_marker(out, "clean")["complete"] is False  # what is there reads as incomplete


@pytest.mark.parametrize("nth", [1, 3, 5])
def test_splits_disk_full(cleaned, tmp_path, monkeypatch, nth):
    import shutil

    out = tmp_path / "c"
    shutil.copytree(cleaned, out)
    _fail_on_write(monkeypatch, nth + 1, errno.ENOSPC, "No space left on device")
    res = CliRunner().invoke(cli, ["splits", str(out)])
    _assert_error(res, f"{out / 'splits' / SPLIT_FILES[nth - 1]}: No space left on device "
                       "(ENOSPC); the disk is full; free space")
    _no_temps(out)


def test_synth_disk_full_leaves_nothing(tmp_path, monkeypatch):
    _fail_on_write(monkeypatch, 2, errno.ENOSPC, "No space left on device")
    out = tmp_path / "s"
    res = CliRunner().invoke(cli, ["synth", str(out), "--n", "10", "--size", "160x90",
                                   "--workers", "1"])
    _assert_error(res, "No space left on device (ENOSPC); the disk is full")
    assert list(tmp_path.iterdir()) == []  # no stage folder, no half dataset


@pytest.mark.parametrize("cmd", ["clean", "synth"])
def test_permission_denied_on_write(ds, tmp_path, monkeypatch, cmd):
    _fail_on_write(monkeypatch, 1, errno.EACCES, "Permission denied")
    out = tmp_path / "o"
    args = ["clean", str(ds), "--out", str(out), "--workers", "1"] if cmd == "clean" else \
        ["synth", str(out), "--n", "10", "--size", "160x90", "--workers", "1"]
    res = CliRunner().invoke(cli, args)
    _assert_error(res, "Permission denied (EACCES); permission denied; choose a folder you can "
                       "write")
    _no_temps(tmp_path)
    assert not out.exists()


def test_permission_denied_folder(ds, tmp_path, monkeypatch):
    from eacces import deny

    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    deny(monkeypatch, ro, write=True)  # as root: what the mode does to anyone else
    res = CliRunner().invoke(cli, ["clean", str(ds), "--out", str(ro / "o"), "--workers", "1"])
    _assert_error(res, f"Error: {ro / 'o'}: Permission denied (EACCES); permission denied; "
                       "choose a folder you can write, or fix its permissions")
    assert list(ro.iterdir()) == []


def _bad_outs(tmp_path: Path) -> list[tuple[str, str]]:
    (tmp_path / "afile").write_text("x")
    cases = [(str(tmp_path / "afile" / "sub"), "Not a directory (ENOTDIR); a part of the path "
                                                "is a file"),
             (os.fsdecode(os.fsencode(str(tmp_path)) + b"/o\xff"),
              "/o\\xff: the path has bytes that are not UTF-8")]
    if os.path.isdir("/proc/self"):
        cases.append(("/proc/x", "/proc/x: No such file or directory (ENOENT)"))
    return cases


def test_clean_bad_out_paths(ds, tmp_path):
    for out, msg in _bad_outs(tmp_path):
        res = CliRunner().invoke(cli, ["clean", str(ds), "--out", out, "--workers", "1"])
        _assert_error(res, msg)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_synth_bad_out_paths(tmp_path):
    for out, msg in _bad_outs(tmp_path):
        res = CliRunner().invoke(cli, ["synth", out, "--n", "10", "--size", "160x90",
                                       "--workers", "1"])
        assert res.exit_code == 1 and "Traceback" not in res.output, res.output
        assert res.output.startswith("Error: "), res.output
        assert msg.split("; ")[0].split(": ", 1)[-1] in res.output or "cannot create" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_splits_bad_out_paths(cleaned, tmp_path):
    import shutil

    out = tmp_path / "c"
    shutil.copytree(cleaned, out)
    (out / "splits").write_text("a file where the splits folder goes")
    res = CliRunner().invoke(cli, ["splits", str(out)])
    _assert_error(res, "splits exists and is not a folder")
    weird = Path(os.fsdecode(os.fsencode(str(tmp_path)) + b"/c\xff"))
    shutil.copytree(cleaned, weird)
    res = CliRunner().invoke(cli, ["splits", str(weird)])
    _assert_error(res, "the path has bytes that are not UTF-8")
    assert not (weird / "splits").exists()


_EFBIG_CHILD = """
import resource, sys
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))  # as `ulimit -f 4`
from bddoia_tools.cli import main
sys.argv = ["bddoia"] + sys.argv[1:]
main()
"""


def test_file_size_limit_efbig_in_a_subprocess(ds, tmp_path):
    out = tmp_path / "o"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _EFBIG_CHILD, "clean", str(ds), "--out",
                           str(out), "--workers", "1"], capture_output=True, text=True,
                          env=env, timeout=120)
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr
    assert f"Error: {out / 'manifest.parquet'}: File too large (EFBIG); the file is larger " \
        "than this process may write (`ulimit -f`)" in done.stderr
    # nothing complete-looking: only the marker that says the run did not finish
    from bddoia_tools.outputs import read_marker

    assert sorted(p.name for p in out.iterdir()) == [".bddoia-clean.json"]
    assert read_marker(out, "clean")["complete"] is False


@pytest.mark.parametrize(
    ("err", "text"),
    [(errno.ENOSPC, "the disk is full"), (errno.EDQUOT, "quota"), (errno.EROFS, "read-only"),
     (errno.EFBIG, "ulimit -f"), (errno.ENOTDIR, "is a file, not a folder"),
     (errno.EIO, "input/output error"), (errno.ELOOP, "fix the cause above")],
)
def test_describe_os_error_table(err, text):
    msg = describe_os_error(OSError(err, os.strerror(err), "/x/y"))
    assert msg.startswith(f"/x/y: {os.strerror(err)} ({errno.errorcode[err]}); ")
    assert text in msg


def test_write_helpers_raise_output_error(tmp_path, monkeypatch):
    _fail_on_write(monkeypatch, 1, errno.ENOSPC, "No space left on device")
    with pytest.raises(OutputError, match=r"t\.json: No space left on device \(ENOSPC\)"):
        tables.write_json_atomic(tmp_path / "t.json", {"a": 1})
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "f").write_text("")
    with pytest.raises(OutputError, match=r"/f: File exists \(EEXIST\); a file of that name is in "
                       "the way"):
        tables.write_json_atomic(tmp_path / "f" / "t.json", {"a": 1})
