"""The demo (or a fixed short training run) quiet and beside two busy processes: wall time, CPU
time and the busy/quiet ratio, for this checkout and optionally a baseline.

    python benchmarks/bench_demo.py --what demo                      # the demo, n = 2000
    python benchmarks/bench_demo.py --what train --epochs 4 --baseline-src /tmp/base

``--what demo`` runs ``bddoia demo`` as a user would (``--n``, ``--epochs``,
``--epochs-phase2``); ``--what train`` runs a fixed ``bddoia train`` on a synthetic dataset
(made once under WORK) with the tiny model at 160x96, the demo's model settings. Each is run
quiet, then beside two busy processes (``python -c 'while True: pass'``, started a second
before; ``--pin`` pins them and the run to the same CPUs). Fair share beside two busy
processes on 2 CPUs is 2x the quiet wall time, with the same CPU time; CPU time that grows
under load is threads spinning, not working. ``--baseline-src`` runs the same with another
checkout (``git archive <commit> | tar -x -C DIR``) in the same invocation, so the two compare
on the same machine state; each child runs with its working directory in the checkout it is
meant to import, and the script checks that it does (``benchmarks/checkout.py``: before that,
a run started from the repository root measured this checkout twice).

The machine's load average is printed before every measurement: on a machine shared with other
work, "quiet" means "without our two busy processes", and the numbers mean only that.

A shared host's speed drifts by tens of percent within minutes (this project's 2-core machine:
the same synth stage took 11 s and 17.5 s half an hour apart), so one run per checkout can
invert a small gain. ``--rounds K`` runs each mode K times per checkout, interleaved in ABBA
order (this, baseline, baseline, this, ...) so that a steady drift cancels, and prints the
median of each column and the median of the per-round ratios baseline / this (> 1: this
checkout is faster). ``--modes quiet`` skips the busy runs.

    python benchmarks/bench_demo.py --what train --epochs 4 --baseline-src /tmp/base \
        --rounds 3 --modes quiet
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from checkout import HERE, check_imports_from, checkout_env

SPIN = "while True: pass"


def _env(src: Path) -> dict:
    env = checkout_env(src)  # run with cwd=src as well (benchmarks/checkout.py)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # measure what a user gets
        env.pop(k, None)
    return env


def _pin(cpus):
    return (lambda: os.sched_setaffinity(0, cpus)) if cpus else None


def timed(cmd: list[str], env: dict, log: Path, cpus=None,
          cwd: Path = HERE) -> tuple[float, float]:
    """Run ``cmd`` in ``cwd`` (the checkout it imports); (wall s, CPU s of that process and its
    children)."""
    t0 = time.perf_counter()
    with log.open("w") as fh:
        p = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT,
                             preexec_fn=_pin(cpus), cwd=cwd)
        _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}); see {log}")
    return wall, ru.ru_utime + ru.ru_stime


def prepare_train_data(work: Path, n: int, src: Path) -> Path:
    splits = work / "data" / "clean" / "splits"
    if (splits / "test.parquet").is_file():
        return splits
    env = _env(src)
    py = [sys.executable, "-m", "bddoia_tools"]
    d = work / "data"
    for args in (["synth", str(d / "synth"), "--n", str(n), "--size", "320x180", "--force"],
                 ["clean", str(d / "synth"), "--out", str(d / "clean"), "--expected-size",
                  "320x180", "--force"],
                 ["splits", str(d / "clean")]):
        subprocess.run(py + args, env=env, check=True, stdout=subprocess.DEVNULL, cwd=src)
    return splits


def command(a, work: Path, src: Path, tag: str) -> list[str]:
    py = [sys.executable, "-m", "bddoia_tools"]
    out = work / "runs" / tag  # --force: each command replaces only what it wrote there
    if a.what == "demo":
        return [*py, "demo", "--out", str(out), "--n", str(a.n), "--epochs", str(a.epochs),
                "--epochs-phase2", str(a.epochs_phase2), "--force"]
    splits = prepare_train_data(work, a.n, HERE)
    conf = work / "train.json"  # the demo's model settings (tiny, width 32, hidden 64)
    conf.write_text(json.dumps({"image_size": [160, 96], "batch_size": 16, "hidden": 64,
                                "width": 32, "epochs": a.epochs, "patience": a.epochs,
                                "early_stop": "val_auc", "lr": 2e-3}))
    return [*py, "train", str(splits), "--out", str(out), "--config", str(conf),
            "--cache-dir", str(work / "runs" / f"{tag}-cache"), "--force"]


def run_once(a, work: Path, name: str, src: Path, mode: str, k: int) -> dict:
    """One timed run of checkout ``src`` in ``mode`` (quiet or busy); round ``k``."""
    env = _env(src)
    check_imports_from(src)
    cpus = set(sorted(os.sched_getaffinity(0))[:2]) if a.pin else None
    load = os.getloadavg()
    spinners = []
    if mode == "busy":
        spinners = [subprocess.Popen([sys.executable, "-c", SPIN], preexec_fn=_pin(cpus))
                    for _ in range(2)]
        time.sleep(1.0)
    tag = f"{name}-{mode}" if a.rounds == 1 else f"{name}-{mode}-{k}"
    try:
        wall, cpu = timed(command(a, work, src, tag), env, work / f"{tag}.log", cpus, cwd=src)
    finally:
        for s in spinners:
            s.kill()
            s.wait()
    round_ = f" round {k + 1}/{a.rounds}" if a.rounds > 1 else ""
    print(f"  {name:9s} {mode:5s}{round_}: wall {wall:7.1f} s, cpu {cpu:7.1f} s "
          f"(load average at start {load[0]:.2f})", flush=True)
    return {"wall": wall, "cpu": cpu, "load": load[0]}


def measure_all(a, work: Path, checkouts: list[tuple[str, Path]]) -> dict:
    """``{(name, mode): [run, ...]}``, rounds interleaved ABBA across the checkouts."""
    runs: dict = {}
    for mode in a.modes:
        for k in range(a.rounds):
            order = checkouts if k % 2 == 0 else checkouts[::-1]
            for name, src in order:
                runs.setdefault((name, mode), []).append(run_once(a, work, name, src, mode, k))
    return runs


def parse_modes(text: str) -> list[str]:
    """``--modes`` as a list, quiet before busy whatever the order given (the table's ratio
    columns are busy / quiet); empty when it names anything else."""
    asked = {m.strip() for m in text.split(",") if m.strip()}
    if not asked or asked - {"quiet", "busy"}:
        return []
    return [m for m in ("quiet", "busy") if m in asked]


def _median(runs: list[dict], key: str) -> float:
    return statistics.median(r[key] for r in runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--what", choices=["demo", "train"], default="demo")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bddoia-bench-demo"))
    ap.add_argument("--n", type=int, default=2000, help="synthetic images")
    ap.add_argument("--epochs", type=int, default=None,
                    help="phase-1 epochs (default: the demo's own default; train: 4)")
    ap.add_argument("--epochs-phase2", type=int, default=None,
                    help="phase-2 epochs (default: the demo's own default)")
    ap.add_argument("--baseline-src", type=Path, default=None,
                    help="another checkout to run the same way (e.g. main before this change)")
    ap.add_argument("--pin", action="store_true",
                    help="pin the run and the busy processes to the same 2 CPUs")
    ap.add_argument("--rounds", type=int, default=1,
                    help="runs per checkout and mode, interleaved ABBA; medians are printed")
    ap.add_argument("--modes", default="quiet,busy", help="quiet, busy or both (default)")
    a = ap.parse_args()
    a.modes = parse_modes(a.modes)
    if not a.modes:
        ap.error("--modes takes quiet, busy or quiet,busy")
    if a.rounds < 1:
        ap.error("--rounds must be >= 1")
    a.work = a.work.resolve()  # the children run in the checkout they import
    sys.path.insert(0, str(HERE))
    from bddoia_tools.cli.demo import DemoConfig, machine

    defaults = DemoConfig(out=a.work)
    if a.epochs is None:
        a.epochs = defaults.epochs_phase1 if a.what == "demo" else 4
    if a.epochs_phase2 is None:
        a.epochs_phase2 = defaults.epochs_phase2
    a.work.mkdir(parents=True, exist_ok=True)
    what = (f"bddoia demo --n {a.n} --epochs {a.epochs} --epochs-phase2 {a.epochs_phase2}"
            if a.what == "demo" else
            f"bddoia train (tiny, 160x96, batch 16) {a.epochs} epochs on synth --n {a.n}")
    print(f"{what}; {os.cpu_count()} CPUs, {len(os.sched_getaffinity(0))} in this process's "
          f"affinity{', pinned to 2' if a.pin else ''}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    m = machine()  # the digits depend on these besides the seed (docs/BENCHMARKS.md, "The demo's output, seed 0")
    print(f"CPU {m['cpu']} (torch kernels {m['torch_cpu_capability']}); torch {m['torch']}, "
          f"numpy {m['numpy']}, OpenCV {m['opencv']}", flush=True)
    checkouts = [("this", HERE)]
    if a.baseline_src is not None:
        checkouts.append(("baseline", a.baseline_src.resolve()))
    runs = measure_all(a, a.work, checkouts)
    cols = ["checkout"]
    for m in a.modes:
        cols += [f"{m} wall s", f"{m} cpu s"]
    if len(a.modes) == 2:
        cols += ["wall ratio", "cpu ratio"]
    print(f"\nmedian of {a.rounds} rounds:" if a.rounds > 1 else "")
    print("".join(c.rjust(13) for c in cols))
    for name, _ in checkouts:
        vals = []
        for m in a.modes:
            vals += [_median(runs[(name, m)], "wall"), _median(runs[(name, m)], "cpu")]
        if len(a.modes) == 2:
            vals += [vals[2] / vals[0], vals[3] / vals[1]]
        print(name.rjust(13) + "".join(f"{v:13.2f}" for v in vals))
    if a.baseline_src is not None:
        for m in a.modes:
            pairs = list(zip(runs[("this", m)], runs[("baseline", m)], strict=True))
            text = []
            for key in ("wall", "cpu"):
                r = [b[key] / t[key] for t, b in pairs]
                text.append(f"{key} {statistics.median(r):.3f} (rounds: "
                            f"{', '.join(f'{x:.3f}' for x in r)})")
            print(f"{m}: baseline / this, {', '.join(text)}; > 1: this checkout is faster")
    print("\ntargets: wall ratio <= 3 (fair share beside two busy processes on 2 CPUs: 2), "
          "cpu ratio ~1 (no spinning); demo <= 180 s quiet, <= 360 s busy on 2 cores")
    if a.what == "demo" and len(a.modes) == 2:
        q = _median(runs[("this", "quiet")], "wall")
        b = _median(runs[("this", "busy")], "wall")
        print(f"this checkout: quiet {q:.0f} s ({'met' if q <= 180 else 'not met'}), busy "
              f"{b:.0f} s ({'met' if b <= 360 else 'not met'}), ratio {b / q:.2f} "
              f"({'met' if b / q <= 3 else 'not met'}); 'quiet' = without our two busy "
              f"processes, at the load average printed above")


if __name__ == "__main__":
    main()
