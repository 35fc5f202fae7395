"""Atomic file writes and this toolkit's temp files: the lowest layer every writer uses.

A file is written to a temp file beside it (``.<name>.<pid>.h<host>.<random>.bddoia-tmp``) and
renamed onto its path only when complete; :func:`sweep_stale_temps` removes temps of dead runs. OS
errors become :class:`~bddoia_tools.errors.OutputError` with what to do. Re-exported by
:mod:`bddoia_tools.tables`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bddoia_tools.errors import BddoiaError, OutputError, describe_os_error, non_utf8_path_error

#: Every temp file this toolkit writes ends so: ``.<name>.<pid>.h<host>.<random>.bddoia-tmp``,
#: beside its output. The pid lets :func:`sweep_stale_temps` tell a dead run's temp from a live
#: one's; ``<host>`` (8 hex digits of the host name's hash) says whose pid it is, so a folder
#: shared between machines (NFS) never loses another machine's temp to this one's pid check.
TEMP_SUFFIX = ".bddoia-tmp"
#: The whole pattern, host tag included, must match before a sweep removes anything: a file a
#: person named ``.x.123.y.bddoia-tmp`` is not this toolkit's and is kept. (A DuckDB file built
#: in such a temp may leave its ``<temp>.wal`` beside it.)
_TEMP_RE = re.compile(r"^\..+\.(?P<pid>\d+)\.h(?P<host>[0-9a-f]{8})\.[A-Za-z0-9_]+"
                      + re.escape(TEMP_SUFFIX) + r"(\.wal)?$")
#: Another host's temp is removed only when it has not changed for this long (its writer's pid
#: cannot be asked from here; no write of this toolkit takes a day).
FOREIGN_TEMP_AGE_S = 24 * 3600.0


def host_tag() -> str:
    """8 hex digits naming this machine in temp names (a hash of its host name)."""
    return hashlib.blake2b(socket.gethostname().encode("utf-8", "replace"),
                           digest_size=4).hexdigest()


def _temp_prefix(path: Path) -> str:
    return f".{path.name}.{os.getpid()}.h{host_tag()}."


def _writable_name(path: str | Path) -> Path:
    """``path`` as a Path; an :class:`OutputError` when it cannot be a file name here."""
    path = Path(path)
    bad = non_utf8_path_error(path)
    if bad is not None:
        raise bad
    return path


def new_temp(path: str | Path) -> Path:
    """Create (exclusively) and return an empty temp file for ``path``, in its folder, named so
    that :func:`sweep_stale_temps` can remove it if this process dies before renaming it.

    Raises:
        OutputError: the folder cannot be made or written (message says why and what to do).
    """
    path = _writable_name(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=TEMP_SUFFIX,
                                   dir=path.parent)
    except OSError as exc:
        raise OutputError(describe_os_error(exc, exc.filename or path.parent)) from exc
    os.close(fd)
    return Path(tmp)


def new_temp_dir(path: str | Path) -> Path:
    """Create and return an empty temp folder for ``path`` (beside it, named like
    :func:`new_temp`'s files), for outputs built whole and then installed (``report``).

    Raises:
        OutputError: the folder cannot be made (message says why and what to do).
    """
    path = _writable_name(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=_temp_prefix(path), suffix=TEMP_SUFFIX,
                                     dir=path.parent))
    except OSError as exc:  # named by the output, not by the temp's random name
        raise OutputError(describe_os_error(exc, path)) from exc


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # someone else's live process (or a pid we cannot ask about): keep
    return True


def sweep_stale_temps(folder: str | Path, *, now: float | None = None) -> list[Path]:
    """Remove this toolkit's temp files (and temp folders, with what they hold) in ``folder``
    (not below it) whose writer is dead.

    A run killed by SIGKILL leaves ``.<name>.<pid>.h<host>.<random>.bddoia-tmp`` behind; the next
    run into the same folder calls this while it holds the folder's lock. A temp of a live
    process, and every file not named like this toolkit's temps, is kept. A temp of another
    host (a folder shared over the network) is kept unless it is older than
    :data:`FOREIGN_TEMP_AGE_S` (``now``: the clock to compare with, for tests).

    Returns:
        The removed paths, sorted.
    """
    folder = Path(folder)
    removed: list[Path] = []
    try:
        entries = sorted(os.scandir(folder), key=lambda e: e.name)
    except (FileNotFoundError, NotADirectoryError):
        return removed
    mine = host_tag()
    for e in entries:
        m = _TEMP_RE.match(e.name)
        is_dir = e.is_dir(follow_symlinks=False)
        if m is None or not (is_dir or e.is_file(follow_symlinks=False)):
            continue
        if m["host"] != mine:
            try:  # its pid means nothing here: only its age can say it is dead
                age = (time.time() if now is None else now) - e.stat(follow_symlinks=False).st_mtime
            except FileNotFoundError:
                continue
            if age < FOREIGN_TEMP_AGE_S:
                continue
        else:
            pid = int(m["pid"])
            if pid > 0 and _pid_alive(pid):
                continue
        with contextlib.suppress(FileNotFoundError):
            if is_dir:  # a whole output built in a temp folder (new_temp_dir)
                shutil.rmtree(e.path)
            else:
                os.unlink(e.path)
            removed.append(Path(e.path))
    return removed


@contextlib.contextmanager
def _atomic_path(path: Path):
    """Yield a temp path in ``path``'s folder; rename onto ``path`` only if the body succeeds.

    Raises:
        OutputError: the write failed for an OS reason (disk full, ``ulimit -f``, read-only,
            a file where a folder should be, ...); the temp is removed and ``path`` untouched.
    """
    tmp = new_temp(path)
    try:
        yield tmp
        # mkstemp makes the file private (0600); give it the permissions of a normal new file
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, BddoiaError):
            raise OutputError(describe_os_error(exc, path)) from exc
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_file(tmp: Path, data: bytes | memoryview) -> None:
    """The one place bytes reach a temp file (tests make it fail as a full disk would)."""
    with open(tmp, "wb") as f:
        f.write(data)


def write_bytes_atomic(path: str | Path, data: bytes | memoryview) -> None:
    """Write ``data`` to ``path`` atomically (temp file + rename).

    Raises:
        OutputError: the OS refused the write (the temp is removed, ``path`` untouched).
    """
    with _atomic_path(Path(path)) as tmp:
        _write_file(tmp, data)


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as stable, sorted, indented JSON, atomically."""
    text = json.dumps(obj, indent=2, sort_keys=True, ensure_ascii=False, default=_json_default)
    write_bytes_atomic(path, (text + "\n").encode("utf-8"))


def _json_default(o: Any) -> Any:

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, set | frozenset):
        return sorted(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
