"""The output-folder lock refuses a second live holder and takes over a stale one."""

import json
import os
import subprocess
import sys
import time
from collections import Counter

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


# ----------------------------------------------------------------------------- stale locks


def _dead_pid() -> int:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(done.stdout)


def _taker(folder: str, seen: str, rounds: int, start, tried) -> None:
    """One of many concurrent takers: each round, try the lock; a holder keeps it until every
    taker has tried, so two holders in one round would both be counted."""
    from bddoia_tools.errors import LockError
    from bddoia_tools.locking import output_lock

    for r in range(rounds):
        start.wait()
        try:
            with output_lock(folder, f"taker {os.getpid()}"):
                open(os.path.join(seen, f"{r}-{os.getpid()}"), "w").close()
                tried.wait()
        except LockError:
            tried.wait()


@pytest.mark.parametrize(
    ("n_procs", "rounds"),
    [(6, 12), pytest.param(20, 40, marks=pytest.mark.slow)],  # 20 takers, 40 rounds
)
def test_many_concurrent_takers_of_a_stale_lock_exactly_one_wins(tmp_path, n_procs, rounds):
    import multiprocessing as mp
    import socket

    ctx = mp.get_context("spawn")  # no fork after the suite's torch/OpenCV threads
    start, tried = ctx.Barrier(n_procs + 1), ctx.Barrier(n_procs + 1)
    seen = tmp_path / "holders"
    seen.mkdir()
    lock_dir = tmp_path / "out"
    lock_dir.mkdir()
    stale = json.dumps({"pid": _dead_pid(), "host": socket.gethostname(), "command": "clean"})
    procs = [ctx.Process(target=_taker, args=(str(lock_dir), str(seen), rounds, start, tried))
             for _ in range(n_procs)]
    for p in procs:
        p.start()
    try:
        for _ in range(rounds):
            deadline = time.monotonic() + 10
            while (lock_dir / LOCK_NAME).exists() and time.monotonic() < deadline:
                time.sleep(0.005)  # the last round's holder releases after the barrier
            (lock_dir / LOCK_NAME).write_text(stale)  # a lock left by a dead process
            start.wait(timeout=60)
            tried.wait(timeout=60)  # every taker has tried; holders still hold here
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    per_round = Counter(int(f.name.split("-")[0]) for f in seen.iterdir())
    assert [per_round[r] for r in range(rounds)] == [1] * rounds
    assert not (lock_dir / LOCK_NAME).exists()



def test_lock_of_a_killed_holder_is_free_at_once(tmp_path):
    # SIGKILL leaves the lock file behind, with a pid; the flock went with the process
    code = ("import sys, time; from bddoia_tools.locking import output_lock\n"
            "with output_lock(sys.argv[1], 'clean'):\n"
            "    print('held', flush=True); time.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(LockError, match=rf"in use by `clean` \(pid {p.pid} on "), \
                output_lock(tmp_path, "splits"):
            pass
    finally:
        p.kill()
        p.wait()
    assert json.loads((tmp_path / LOCK_NAME).read_text())["pid"] == p.pid  # left behind
    with output_lock(tmp_path, "splits") as lock:
        assert json.loads(lock.read_text())["command"] == "splits"


def test_lock_held_by_a_live_process_of_this_host_is_refused_even_with_a_dead_pid_text(tmp_path):
    # the text is only a message: a live flock holder wins even if the file names a dead pid
    import socket

    with output_lock(tmp_path, "clean") as lock:
        lock.write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(),
                                    "command": "clean"}))
        with pytest.raises(LockError, match="still holds the lock"), \
                output_lock(tmp_path, "clean"):
            pass
