"""Progress and logs for people, wherever they look.

* :func:`progress` wraps an iterable: a ``tqdm.auto`` bar on a terminal or in a notebook (tqdm
  picks the widget), and plain periodic lines through :mod:`logging` when stderr is neither (a
  log file, CI, ``nohup``), so a long step is never silent.
* :func:`configure_logging` is the one logging setup, called by the root ``bddoia`` group for
  ``--quiet`` / ``--verbose`` / ``--log-file``: messages of the ``bddoia`` logger tree go to stderr
  as plain lines (level WARNING, INFO or DEBUG) and, with a log file, to that file with a time
  stamp (INFO, or DEBUG with ``--verbose``; ``--quiet`` silences only stderr).

* :func:`status` and :func:`result` are how commands talk to people: a status line (``[1/9] synth
  ...``, ``wrote ...``) is an INFO message on stderr, hidden by ``--quiet``; a result (a table, a
  path a script reads) goes to stdout whatever the verbosity. Both are also written to the log
  file, so the file alone tells what a run did and printed.

Library code logs to ``logging.getLogger("bddoia.<module>")`` and never configures handlers.
"""

from __future__ import annotations

import contextlib
import logging
import os
import stat
import sys
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

import click

from bddoia_tools.errors import OutputError, describe_os_error

T = TypeVar("T")

LOGGER = "bddoia"
#: seconds between two plain progress lines when stderr is not a terminal: a line comes at
#: least every 30 s while a loop's items take under 10 s each
PLAIN_INTERVAL_S = 20.0
_HANDLER_TAG = "_bddoia_handler"
_state = {"quiet": False}  # set by configure_logging: --quiet also hides bars

log = logging.getLogger(f"{LOGGER}.progress")
#: results printed to stdout are recorded under this logger: file handlers only, never stderr
RESULT_LOGGER = f"{LOGGER}.result"
#: lines a library printed to stderr itself (shown even when logging is not set up, as in a
#: notebook that calls ``bddoia_tools.pipelines.train.train``) are recorded here: file handlers only
PRINTED_LOGGER = f"{LOGGER}.printed"
_FILE_ONLY = frozenset({RESULT_LOGGER, PRINTED_LOGGER})


def status(msg: str) -> None:
    """A line for the person running the command: stderr (not with ``--quiet``) and the log file."""
    logging.getLogger(f"{LOGGER}.status").info(msg)


def result(msg: str) -> None:
    """What the command produced, on stdout (whatever the verbosity), also in the log file."""
    click.echo(msg)
    logging.getLogger(RESULT_LOGGER).info(msg)


def printed(msg: str) -> None:
    """Print ``msg`` to stderr (whatever logging says) and record it in the log file."""
    print(msg, file=sys.stderr, flush=True)
    logging.getLogger(PRINTED_LOGGER).info(msg)


def in_notebook() -> bool:
    """True inside a Jupyter kernel (where stderr is no TTY but a tqdm widget shows)."""
    shell = sys.modules.get("IPython")
    if shell is None or "ipykernel" not in sys.modules:
        return False
    try:
        ip = shell.get_ipython()  # type: ignore[attr-defined]
    except Exception:  # any failure means "not a notebook"
        return False
    return ip is not None and "IPKernelApp" in getattr(ip, "config", {})


def bars_wanted() -> bool:
    """A live bar makes sense: stderr is a terminal, or we run in a notebook, and not --quiet."""
    if _state["quiet"]:
        return False
    return bool(getattr(sys.stderr, "isatty", lambda: False)()) or in_notebook()


def _fmt_s(s: float) -> str:
    s = max(0, round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


def format_duration(seconds: float) -> str:
    """``75.2`` -> ``"1m15s"``; ``3725`` -> ``"1h02m05s"`` (for log lines)."""
    return _fmt_s(seconds)


def _plain(it: Iterable[T], total: int | None, desc: str, unit: str,
           interval: float) -> Iterator[T]:
    """Yield from ``it``, logging ``desc: i/total (p%), rate, ETA`` every ``interval`` seconds."""
    t0 = last = time.monotonic()
    i = logged = 0
    for i, x in enumerate(it, 1):
        yield x
        now = time.monotonic()
        if now - last >= interval:
            last, logged = now, i
            log.info(_line(desc, i, total, unit, now - t0))
    if logged and logged != i:  # a step long enough to log also logs its end
        log.info(_line(desc, i, total, unit, time.monotonic() - t0))


def _line(desc: str, i: int, total: int | None, unit: str, elapsed: float) -> str:
    rate = i / elapsed if elapsed > 0 else float("inf")
    head = f"{desc or 'progress'}: {i}"
    if total:
        head += f"/{total} {unit} ({100 * i / total:.0f}%)"
        eta = (total - i) / rate if rate not in (0, float("inf")) else 0.0
        tail = f", {_fmt_s(elapsed)} elapsed, ETA {_fmt_s(eta)}"
    else:
        tail = f" {unit}, {_fmt_s(elapsed)} elapsed"
    return f"{head}{tail}, {rate:.1f} {unit}/s" if rate != float("inf") else head + tail


def progress(it: Iterable[T], total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool | None = None, interval: float | None = None) -> Iterator[T]:
    """Wrap ``it`` for a person watching.

    Args:
        it: the iterable.
        total: its length, when known (percent and ETA need it).
        desc: what is being counted (``"images"``, ``"epoch 3"``).
        unit: the unit of one item.
        enabled: ``True`` forces a tqdm bar, ``False`` plain lines only; default: a bar on a
            terminal or in a notebook, else plain lines.
        interval: seconds between plain lines (default :data:`PLAIN_INTERVAL_S`).
    """
    show = bars_wanted() if enabled is None else enabled
    if not show:
        yield from _plain(it, total, desc, unit, PLAIN_INTERVAL_S if interval is None else interval)
        return
    from tqdm.auto import tqdm

    yield from tqdm(it, total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)


class _StderrHandler(logging.StreamHandler):
    """Writes to the *current* ``sys.stderr`` (so Click's test runner and notebooks capture it)."""

    def __init__(self) -> None:
        super().__init__()
        self.addFilter(lambda record: record.name not in _FILE_ONLY)  # printed already

    @property
    def stream(self):  # type: ignore[override]
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler.__init__ assigns it; we always follow stderr
        pass


_FILE_KINDS = {stat.S_IFIFO: "a FIFO", stat.S_IFCHR: "a character device",
               stat.S_IFBLK: "a block device", stat.S_IFSOCK: "a socket",
               stat.S_IFDIR: "a folder"}


def open_log_file(path: Path):
    """``path`` opened for appending: an existing regular file, or a new one.

    Opened without blocking (a FIFO with no reader would block ``open`` forever) and refused
    unless it is a regular file.

    Raises:
        OutputError: ``path`` is not a regular file, or the OS refuses to open it.
    """
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NONBLOCK, 0o666)
    except OSError as exc:  # ENXIO: a FIFO nobody reads
        raise OutputError(describe_os_error(exc, path) + " (--log-file must be a regular "
                          "file)") from exc
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise OutputError(f"{path}: --log-file is {_FILE_KINDS.get(stat.S_IFMT(mode), 'not a regular file')}"
                          "; give a regular file (it is created if missing)")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "a", encoding="utf-8")


class _LogFileHandler(logging.StreamHandler):
    """Writes to the log file; the first write that fails is one warning on stderr, and the
    file gets nothing more (a full disk never ends a run nor prints a traceback)."""

    def __init__(self, path: Path):
        super().__init__(open_log_file(path))
        self.path = path
        self.failed = False

    def emit(self, record: logging.LogRecord) -> None:
        if not self.failed:
            super().emit(record)

    def handleError(self, record: logging.LogRecord) -> None:
        if self.failed:
            return
        self.failed = True
        exc = sys.exc_info()[1]
        why = describe_os_error(exc, self.path) if isinstance(exc, OSError) else \
            f"{self.path}: {exc}"
        with contextlib.suppress(Exception):
            sys.stderr.write(f"warning: the log file cannot be written ({why}); "
                             "logging to it stops, the run goes on\n")

    def close(self) -> None:
        with contextlib.suppress(OSError):
            super().close()
            if self.stream is not None:
                self.stream.close()


def configure_logging(verbosity: int = 0, log_file: Path | None = None) -> None:
    """Route the ``bddoia`` loggers to stderr (and a file); safe to call again (replaces ours).

    Args:
        verbosity: -1 quiet (warnings and errors only), 0 normal (INFO), 1 verbose (DEBUG).
        log_file: append plain, time-stamped lines here (INFO, DEBUG when verbose) whatever
            ``verbosity`` says about stderr; its folder is created.

    Raises:
        OutputError: the log file is not a regular file or cannot be opened.
    """
    root = logging.getLogger(LOGGER)
    for h in [h for h in root.handlers if getattr(h, _HANDLER_TAG, False)]:
        root.removeHandler(h)
        h.close()
    _state["quiet"] = verbosity < 0
    err_level = {-1: logging.WARNING, 0: logging.INFO}.get(verbosity, logging.DEBUG)
    err = _StderrHandler()
    err.setLevel(err_level)
    err.setFormatter(logging.Formatter("%(message)s"))
    setattr(err, _HANDLER_TAG, True)
    root.addHandler(err)
    level = err_level
    if log_file is not None:
        log_file = Path(log_file)
        try:
            log_file.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(describe_os_error(exc, log_file.parent)) from exc
        fh = _LogFileHandler(log_file)
        file_level = logging.DEBUG if verbosity > 0 else logging.INFO
        fh.setLevel(file_level)
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        setattr(fh, _HANDLER_TAG, True)
        root.addHandler(fh)
        level = min(level, file_level)
    root.setLevel(level)
    root.propagate = False
