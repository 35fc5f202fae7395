"""The output-folder lock refuses a second live holder and takes over a stale one."""

import json
import subprocess
import sys

import pytest

from bddoia_tools.errors import LockError
from bddoia_tools.locking import LOCK_NAME, output_lock


def test_second_holder_refused(tmp_path):
    with (
        output_lock(tmp_path, "clean"),
        pytest.raises(LockError, match=r"in use by `clean` \(pid"),
        output_lock(tmp_path, "audit"),
    ):
        pass
    assert not (tmp_path / LOCK_NAME).exists()


def test_stale_lock_taken_over(tmp_path):
    import socket

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    pid = int(dead.stdout)
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": socket.gethostname(),
                                                  "command": "clean"}))
    with output_lock(tmp_path, "clean") as p:
        assert json.loads(p.read_text())["command"] == "clean"


def test_named_locks_are_independent(tmp_path):
    # the shards of one audit write into one folder at once; each holds its own lock
    with (
        output_lock(tmp_path, "audit", name=".a-0.lock"),
        output_lock(tmp_path, "audit", name=".a-1.lock"),
        pytest.raises(LockError),
        output_lock(tmp_path, "audit", name=".a-0.lock"),
    ):
        pass


def test_failed_run_leaves_no_empty_folder(tmp_path):
    out = tmp_path / "new"
    with pytest.raises(RuntimeError), output_lock(out, "train"):
        raise RuntimeError("bad input found after the lock was taken")
    assert not out.exists()
    with output_lock(out, "train"):
        (out / "table.parquet").write_bytes(b"x")
    assert (out / "table.parquet").exists() and not (out / LOCK_NAME).exists()
