"""An output-folder lock, so two runs never interleave their writes into one OUT.

The lock is the file ``OUT/.bddoia.lock`` with an exclusive ``flock`` held on it for the whole
run; the file's text (the holder's pid, host and command) is only for the message a refused run
prints. The kernel drops the ``flock`` the moment its holder dies (even by SIGKILL), so a stale
lock needs no takeover step that two processes could both win: whoever gets the ``flock`` holds
the folder, atomically. (Reading a dead holder's pid, unlinking and re-creating the lock file would let two
takers of one stale lock both succeed.)

A holder unlinks the file before it lets go of the ``flock``; a taker that opened the file just
before the unlink gets a ``flock`` on a file no longer at the path, sees that (the path names
another inode, or none) and tries again, so at most one process ever holds the lock at the path.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from bddoia_tools.errors import LockError, OutputError, describe_os_error, non_utf8_path_error

LOCK_NAME = ".bddoia.lock"

#: Attempts to take a lock whose file is replaced under us (a holder releasing it, another
#: taker re-creating it) before giving up; each attempt is a few system calls.
_ATTEMPTS = 50


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(path: Path) -> dict:
    try:
        held = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return held if isinstance(held, dict) else {}


def _acquire(path: Path) -> int | None:
    """An fd holding the ``flock`` on the file now at ``path``, or None if another holds it."""
    for _ in range(_ATTEMPTS):
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return None
            raise
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # we locked a file its holder had just unlinked; the path is a new one now
    raise LockError(f"{path}: could not take the lock (it kept being replaced); try again")


@contextlib.contextmanager
def output_lock(out: str | Path, command: str, name: str = LOCK_NAME) -> Iterator[Path]:
    """Hold ``OUT/<name>`` (default ``.bddoia.lock``) for the duration of the block.

    Runs that may share a folder on purpose (the shards of one audit) pass a name of their own.
    A lock file left by a dead process (no ``flock`` held on it) is taken over.

    Raises:
        LockError: another live process holds the folder.
        OutputError: the folder or its lock file cannot be made (the message says why).
    """
    out = Path(out)
    bad = non_utf8_path_error(out)
    if bad is not None:
        raise bad
    created = not out.exists()  # a folder made only for the lock goes again if nothing is written
    path = out / name
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = _acquire(path)
    except OSError as exc:  # /proc/x, a file on the way, read-only, permission denied
        raise OutputError(describe_os_error(exc, exc.filename or out)) from exc
    if fd is None:
        held = _holder(path)
        pid, host = held.get("pid"), held.get("host")
        alive = "" if not isinstance(pid, int) or host != socket.gethostname() or _alive(pid) \
            else " (its pid is gone, yet a process it started still holds the lock)"
        raise LockError(
            f"{out} is in use by `{held.get('command', '?')}` (pid {pid} on {host}){alive}; wait "
            f"for it to finish"
        )
    try:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": command}
        os.ftruncate(fd, 0)  # a stale holder's text goes; ours replaces it
        os.pwrite(fd, json.dumps(info).encode("utf-8"), 0)
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()  # before the flock goes, so no taker can lock a file that stays
        os.close(fd)
        if created:
            with contextlib.suppress(OSError):  # not empty: the run wrote something
                out.rmdir()
