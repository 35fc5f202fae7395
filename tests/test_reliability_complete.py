"""Clean and splits: a multi-file output is complete only when its marker says so;
readers refuse a folder whose last run did not finish or whose parts changed."""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

import bddoia_tools.atomic as atomic
from bddoia_tools.cli import cli
from bddoia_tools.errors import ManifestError
from bddoia_tools.outputs import marker_path, read_marker, require_complete
from bddoia_tools.splits import read_split_table

CLEAN_FILES = ["clean_report.json", "duplicates.parquet", "manifest.parquet"]
SPLIT_FILES = ["distribution.json", "leakage.json", "test.parquet", "train.parquet",
               "val.parquet"]


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rel_c") / "ds"
    res = CliRunner().invoke(cli, ["synth", str(root), "--n", "40", "--size", "160x90",
                                   "--workers", "1"])
    assert res.exit_code == 0, res.output
    return root


@pytest.fixture(scope="module")
def done(ds, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rel_c_out") / "out"
    assert CliRunner().invoke(cli, ["clean", str(ds), "--out", str(out), "--workers", "1"]
                              ).exit_code == 0
    assert CliRunner().invoke(cli, ["splits", str(out)]).exit_code == 0
    return out


def _fail_nth_write(monkeypatch, nth: int) -> None:
    calls = []
    real = atomic._write_file

    def write(tmp, data):
        calls.append(tmp)
        if len(calls) == nth:
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
        real(tmp, data)

    monkeypatch.setattr(atomic, "_write_file", write)


def test_markers_list_every_part_with_size_and_sha256(done):
    for folder, command, names in ((done, "clean", CLEAN_FILES),
                                   (done / "splits", "splits", SPLIT_FILES)):
        doc = json.loads(marker_path(folder, command).read_text())
        assert doc["complete"] is True and doc["command"] == command
        assert sorted(doc["files"]) == names
        for n in names:
            data = (folder / n).read_bytes()
            assert doc["files"][n] == len(data)
            assert doc["sha256"][n] == hashlib.sha256(data).hexdigest()
    require_complete(done / "manifest.parquet")
    assert len(read_split_table(done / "splits", "train")) > 0


@pytest.mark.parametrize("nth", [1, 2, 3])
def test_clean_that_failed_midway_is_refused_by_splits(ds, tmp_path, monkeypatch, nth):
    out = tmp_path / "out"
    _fail_nth_write(monkeypatch, nth + 1)  # the first write is the "incomplete" marker
    res = CliRunner().invoke(cli, ["clean", str(ds), "--out", str(out), "--workers", "1"])
    assert res.exit_code == 1 and "ENOSPC" in res.output
    assert read_marker(out, "clean")["complete"] is False
    monkeypatch.undo()
    res = CliRunner().invoke(cli, ["splits", str(out)])
    missing = ", ".join(sorted(CLEAN_FILES[i] for i in {2: [0, 1], 3: [0]}.get(nth, [0, 1, 2])))
    if nth == 1:
        # nothing but the marker was written; the manifest is not there at all
        assert res.exit_code == 1 and "manifest not found" in res.output
        return
    assert res.exit_code == 1, res.output
    assert f"Error: {out} is incomplete (its last run did not finish; {missing} missing); " \
        "re-run `bddoia clean` with --force" in res.output
    assert "Traceback" not in res.output
    # the re-run the message asks for makes it complete
    res = CliRunner().invoke(cli, ["clean", str(ds), "--out", str(out), "--workers", "1",
                                   "--force"])
    assert res.exit_code == 0, res.output
    assert read_marker(out, "clean")["complete"] is True
    assert CliRunner().invoke(cli, ["splits", str(out)]).exit_code == 0


def test_splits_that_failed_midway_is_refused_by_readers(done, tmp_path, monkeypatch):
    out = tmp_path / "c"
    shutil.copytree(done, out)
    _fail_nth_write(monkeypatch, 4)  # marker, train, val written; test.parquet fails
    res = CliRunner().invoke(cli, ["splits", str(out), "--force"])
    assert res.exit_code == 1 and "ENOSPC" in res.output
    monkeypatch.undo()
    with pytest.raises(ManifestError, match=r"splits is incomplete \(its last run did not "
                       r"finish\); re-run `bddoia splits` with --force"):
        read_split_table(out / "splits", "train")  # train.parquet itself is there and new


def test_a_part_removed_or_changed_afterwards_is_refused(done, tmp_path):
    out = tmp_path / "c"
    shutil.copytree(done, out)
    (out / "splits" / "val.parquet").unlink()
    with pytest.raises(ManifestError, match=r"splits is incomplete \(val\.parquet missing\)"):
        read_split_table(out / "splits", "train")
    t = out / "splits" / "test.parquet"
    data = bytearray(t.read_bytes())
    data[-20] ^= 0xFF  # same size, other bytes
    t.write_bytes(bytes(data))
    with pytest.raises(ManifestError, match=r"test\.parquet changed since it was written"):
        read_split_table(out / "splits", "test")
    (out / "duplicates.parquet").write_bytes(b"x")  # other size
    res = CliRunner().invoke(cli, ["splits", str(out), "--force"])
    assert res.exit_code == 1
    assert "incomplete (duplicates.parquet changed since it was written)" in res.output


def test_folder_without_marker_is_read_as_is(done, tmp_path):
    # made by hand or by a version before markers: nothing says it is incomplete
    out = tmp_path / "c"
    shutil.copytree(done, out)
    marker_path(out, "clean").unlink()
    marker_path(out / "splits", "splits").unlink()
    require_complete(out / "manifest.parquet")
    assert len(read_split_table(out / "splits", "val")) > 0
