"""Scale check: `bddoia clean` + `bddoia splits` on a 25,000-image synthetic set.

Prints wall time and peak resident memory of each command (each run in its own process, so the
memory is its own, workers included). Usage::

    python benchmarks/bench_scale.py [--n 25000] [--size 320x180] [--work /tmp/bench_scale]
                                     [--root EXISTING_SYNTH_DIR] [--workers 0]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

BDDOIA = [sys.executable, "-m", "bddoia_tools"]


def timed(args: list[str]) -> tuple[float, float]:
    """Run ``bddoia args``; return (wall seconds, peak RSS in MB of it and its children)."""
    code = (
        "import resource, subprocess, sys, time\n"
        "t = time.perf_counter()\n"
        "r = subprocess.run(sys.argv[1:])\n"
        "dt = time.perf_counter() - t\n"
        "kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss\n"
        "print(f'{dt} {kb}', file=sys.stderr)\n"
        "sys.exit(r.returncode)\n"
    )
    res = subprocess.run([sys.executable, "-c", code, *BDDOIA, *args], capture_output=True,
                         text=True)
    if res.returncode != 0:
        sys.exit(f"bddoia {' '.join(args)} failed:\n{res.stderr[-3000:]}")
    dt, kb = res.stderr.strip().splitlines()[-1].split()
    # ru_maxrss of RUSAGE_CHILDREN is the largest single descendant, in kB on Linux
    return float(dt), float(kb) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=25_000)
    ap.add_argument("--size", default="320x180")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_scale"))
    ap.add_argument("--root", type=Path, default=None, help="use this synth output")
    ap.add_argument("--workers", type=int, default=0)
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    root = a.root
    rows = []
    if root is None:
        root = a.work / "synth"
        if root.exists():
            shutil.rmtree(root)
        t, mb = timed(["synth", str(root), "--n", str(a.n), "--size", a.size,
                       "--workers", str(a.workers)])
        rows.append(("synth", t, mb))
    out = a.work / "clean"
    t, mb = timed(["clean", str(root), "--out", str(out), "--workers", str(a.workers), "--force"])
    rows.append(("clean", t, mb))
    t, mb = timed(["splits", str(out), "--force"])
    rows.append(("splits", t, mb))
    n_img = sum(1 for _ in os.scandir(root / "data"))
    print(f"{n_img} image files in {root} ({a.size}), {os.cpu_count()} cores")
    print(f"{'step':8s} {'seconds':>9s} {'images/s':>9s} {'peak RSS':>10s}")
    for name, t, mb in rows:
        print(f"{name:8s} {t:9.1f} {n_img / t:9.0f} {mb:8.0f}MB")


if __name__ == "__main__":
    main()
