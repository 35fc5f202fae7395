"""Process pools that are safe to start from a process that already ran threads.

Forking a parent whose OpenCV, OpenMP (torch) or BLAS thread pools have run can deadlock the
child, so pools start from a clean ``forkserver`` process. forkserver (like spawn) re-imports
``__main__`` from its file; a ``__main__`` without a file (``python -``, a REPL) gets plain fork.
Platforms without fork get spawn.

Also the one place that decides how many CPUs a process has (:func:`available_cpus`: affinity
and cgroup quota) and how many threads each of its pools gets (:func:`plan_threads`).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass
from multiprocessing.context import BaseContext
from pathlib import Path


def pool_context() -> BaseContext:
    """The multiprocessing context every pool of the toolkit uses (see the module doc)."""
    if not hasattr(os, "fork"):
        return mp.get_context("spawn")
    main_file = getattr(sys.modules.get("__main__"), "__file__", None)
    if main_file is None or not os.path.isfile(main_file):
        return mp.get_context("fork")
    return mp.get_context("forkserver")


# ----------------------------------------------------------------------------- CPUs and threads
#: cgroup v1 and v2 files that state a CPU quota (quota and period in microseconds).
_CGROUP_ROOT = "/sys/fs/cgroup"


def parse_cpu_max(text: str) -> float | None:
    """CPUs allowed by a cgroup v2 ``cpu.max`` line (``"<quota> <period>"`` or ``"max ..."``)."""
    parts = text.split()
    if not parts or parts[0] == "max":
        return None
    try:
        quota = int(parts[0])
        period = int(parts[1]) if len(parts) > 1 else 100_000
    except ValueError:
        return None
    return quota / period if quota > 0 and period > 0 else None


def _read(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None


def cgroup_cpu_limit(root: str | Path = _CGROUP_ROOT,
                     proc_cgroup: str | Path = "/proc/self/cgroup") -> float | None:
    """The CPU quota of this process's cgroup (the tightest along its path), or ``None``.

    cgroup v2: ``cpu.max`` of the process's group and each parent. cgroup v1:
    ``cpu.cfs_quota_us / cpu.cfs_period_us`` of the ``cpu`` controller's group.
    """
    root = Path(root)
    lines = (_read(Path(proc_cgroup)) or "").splitlines()
    limits: list[float] = []
    for line in lines:
        hier, _, rest = line.partition(":")
        controllers, _, rel = rest.partition(":")
        rel = rel.strip().lstrip("/")
        if hier == "0" and controllers == "":  # v2 unified
            base = root if (root / "cgroup.controllers").exists() else root / "unified"
            d = base / rel if rel else base
            while True:
                text = _read(d / "cpu.max")
                lim = parse_cpu_max(text) if text else None
                if lim is not None:
                    limits.append(lim)
                if d == base or base not in d.parents:
                    break
                d = d.parent
        elif "cpu" in controllers.split(","):  # v1
            for name in (controllers, "cpu", "cpu,cpuacct"):
                d = root / name / rel
                q, p = _read(d / "cpu.cfs_quota_us"), _read(d / "cpu.cfs_period_us")
                if q is not None and p is not None:
                    lim = parse_cpu_max(f"{q.strip()} {p.strip()}".replace("-1 ", "max "))
                    if lim is not None:
                        limits.append(lim)
                    break
    return min(limits) if limits else None


def available_cpus() -> int:
    """CPUs this process may actually run on: its affinity mask, capped by its cgroup quota.

    ``os.cpu_count()`` counts the machine's CPUs, which in a container or under ``taskset`` is
    more than the process gets; a thread pool sized by it oversubscribes. A fractional quota
    rounds up (1.5 CPUs -> 2), as the Go and Java runtimes do.
    """
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    limit = cgroup_cpu_limit()
    if limit is not None:
        n = min(n, max(1, math.ceil(limit - 1e-9)))
    return max(1, n)


def _cpu_ticks(cpus: set[int]) -> tuple[float, float]:
    """(busy, total) jiffies summed over ``cpus`` from /proc/stat."""
    busy = total = 0.0
    text = _read(Path("/proc/stat")) or ""
    for line in text.splitlines():
        if not line.startswith("cpu") or line.startswith("cpu "):
            continue
        f = line.split()
        try:
            cpu = int(f[0][3:])
        except ValueError:
            continue
        if cpu not in cpus:
            continue
        v = [float(x) for x in f[1:9]]
        idle = v[3] + v[4]  # idle + iowait
        total += sum(v)
        busy += sum(v) - idle
    return busy, total


def others_load(sample_s: float = 0.25) -> float:
    """CPUs kept busy by *other* processes right now, measured over ``sample_s`` on this
    process's CPUs (/proc/stat minus this process's own CPU time); 0.0 where unknown.

    The load average lags by a minute; a short sample sees two busy processes that started a
    second ago.
    """
    try:
        cpus = set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return 0.0
    b0, t0 = _cpu_ticks(cpus)
    if t0 == 0:
        return 0.0
    mine0, w0 = time.process_time(), time.perf_counter()
    time.sleep(sample_s)
    b1, t1 = _cpu_ticks(cpus)
    mine = time.process_time() - mine0
    wall = time.perf_counter() - w0
    if t1 <= t0 or wall <= 0:
        return 0.0
    busy_cpus = (b1 - b0) / (t1 - t0) * len(cpus)
    return max(0.0, busy_cpus - mine / wall)


@dataclass(frozen=True)
class ThreadPlan:
    """How many threads each pool of a run gets, so that together they fit the CPUs.

    Decoding (image workers) and the forward/backward (torch) do not overlap in training: the
    image cache is filled before the first epoch, and without it a batch is decoded before its
    step. So each gets the whole share; what must not happen is a pool inside a pool (OpenCV's
    own threads inside decode workers) or more threads than the share (threads that wait on
    each other at every barrier while other processes hold the cores).
    """

    cpus: int  # CPUs this process may use (available_cpus)
    others: float  # CPUs busy with other processes when the plan was made
    share: int  # CPUs this run uses: cpus minus others' load, at least 1
    torch_threads: int  # torch intra-op threads
    interop_threads: int  # torch inter-op threads (one model, no parallel branches)
    decode_workers: int  # image-decoding threads
    opencv_threads: int  # OpenCV's own pool in this process (the workers are the parallelism)

    def describe(self) -> str:
        busy = f", {self.others:.1f} busy with other work" if self.others >= 0.5 else ""
        over = ("; more torch threads than CPUs wait on each other at every step (slower, "
                "not faster): --torch-threads 0 chooses" if self.torch_threads > self.cpus else "")
        return (f"{self.cpus} CPUs available{busy}: torch {self.torch_threads} threads, "
                f"{self.decode_workers} decode workers, OpenCV {self.opencv_threads} thread{over}")


def plan_threads(*, torch_threads: int = 0, decode_workers: int = 0, cpus: int | None = None,
                 others: float | None = None) -> ThreadPlan:
    """Thread counts for one process from the CPUs it has and the load beside it.

    Args:
        torch_threads, decode_workers: what the user asked for (0 = choose).
        cpus: available CPUs (default :func:`available_cpus`).
        others: CPUs busy with other processes (default: measured by :func:`others_load`).
    """
    cpus = available_cpus() if cpus is None else max(1, int(cpus))
    if others is None:  # measured only when something is left to choose
        others = others_load() if not (torch_threads and decode_workers) else 0.0
    others = max(0.0, float(others))
    # the free CPUs, rounded to the nearest whole one; at least 1 (fair share beside a busy
    # machine, never threads spinning on cores that other processes hold)
    share = max(1, min(cpus, int(cpus - others + 0.5)))
    return ThreadPlan(cpus=cpus, others=round(others, 2), share=share,
                      torch_threads=torch_threads or share, interop_threads=1,
                      decode_workers=decode_workers or share, opencv_threads=1)


def set_opencv_threads(n: int = 1) -> None:
    """OpenCV's own pool size in this process (1 inside workers: they are the parallelism)."""
    import cv2

    cv2.setNumThreads(int(n))
