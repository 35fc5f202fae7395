"""An output-folder lock, so two runs never interleave their writes into one OUT.

The lock is a file ``OUT/.bddoia.lock`` created with ``O_EXCL`` holding the holder's pid, host
and command. A lock left by a process that no longer runs (same host) is stale and is taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from bddoia_tools.errors import LockError

LOCK_NAME = ".bddoia.lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def output_lock(out: str | Path, command: str, name: str = LOCK_NAME) -> Iterator[Path]:
    """Hold ``OUT/<name>`` (default ``.bddoia.lock``) for the duration of the block.

    Runs that may share a folder on purpose (the shards of one audit) pass a name of their own.

    Raises:
        LockError: another live process holds the folder.
    """
    out = Path(out)
    created = not out.exists()  # a folder made only for the lock goes again if nothing is written
    out.mkdir(parents=True, exist_ok=True)
    path = out / name
    info = {"pid": os.getpid(), "host": socket.gethostname(), "command": command}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                held = json.loads(path.read_text() or "{}")
            except (OSError, json.JSONDecodeError):
                held = {}
            pid, host = held.get("pid"), held.get("host")
            if isinstance(pid, int) and host == info["host"] and not _alive(pid):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()  # stale: its holder is gone
                continue
            raise LockError(
                f"{out} is in use by `{held.get('command', '?')}` (pid {pid} on {host}); wait for "
                f"it to finish, or remove {path} if that process is gone"
            ) from None
        with os.fdopen(fd, "w") as f:
            json.dump(info, f)
        break
    else:  # pragma: no cover - two stale takeovers in a row
        raise LockError(f"{path}: could not take the lock")
    try:
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
        if created:
            with contextlib.suppress(OSError):  # not empty: the run wrote something
                out.rmdir()
