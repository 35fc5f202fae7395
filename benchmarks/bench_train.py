"""Quality bar of the tiny model on synthetic BDD-OIA, with the CPU time taken.

    python benchmarks/bench_train.py --work /tmp/bench --n 3000

Makes ``bddoia synth --n N --no-defects`` (unless WORK/clean/splits exists), cleans and splits
it, trains the tiny EDL model and the tiny BCE baseline (the original OIA head) on the CPU,
evaluates both on test and prints a table:

    bar: EDL trained in <= 300 s reaches action F1all >= 0.85, explanation F1all >= 0.6,
         AUROC(u, errors) >= 0.75 on test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

BARS = {"seconds": 300.0, "action_F1all": 0.85, "reason_F1all": 0.60, "auroc_u_errors": 0.75}


def _bddoia(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "bddoia_tools", *args], check=True)


def prepare(work: Path, n: int, size: str, seed: int) -> Path:
    splits = work / "clean" / "splits"
    if (splits / "test.parquet").is_file():
        return splits
    _bddoia("synth", str(work / "synth"), "--n", str(n), "--seed", str(seed), "--size", size,
            "--no-defects", "--force")
    _bddoia("clean", str(work / "synth"), "--out", str(work / "clean"), "--expected-size", "any",
            "--force")
    _bddoia("splits", str(work / "clean"))
    return splits


def run(name: str, splits: Path, work: Path, **kw) -> dict:
    from bddoia_tools.pipelines.evaluate import evaluate
    from bddoia_tools.pipelines.train import TrainConfig, train

    out = work / "runs" / name
    cfg = TrainConfig(splits_dir=str(splits), out=str(out), force=True,
                      cache_dir=str(work / "cache"), **kw)
    c0, t0 = time.process_time(), time.perf_counter()
    s = train(cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ev = evaluate(s.best_checkpoint, splits, "test", name=name, cache_dir=work / "cache")
    return {"run": name, "seconds": wall, "cpu_seconds": cpu, "epochs": s.epochs_completed,
            "best_epoch": s.best_epoch, "images_per_s": s.train_images_per_s,
            "train_images": s.train_images, **ev.row}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bddoia-bench"))
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--size", default="320x180", help="synth image size")
    ap.add_argument("--image-size", default="160x96", help="model input WxH")
    ap.add_argument("--epochs", type=int, default=45)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--torch-threads", type=int, default=0,
                    help="0 (default): the CPUs free for the run (bddoia_tools.parallel), so a "
                         "busy machine gets 1 (oversubscribed threads were ~40x slower)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-bce", action="store_true")
    a = ap.parse_args()
    import torch

    splits = prepare(a.work, a.n, a.size, a.seed)
    w, h = (int(v) for v in a.image_size.split("x"))
    common = {"image_size": (w, h), "epochs": a.epochs, "batch_size": a.batch_size, "lr": a.lr,
              "lr_step": max(1, (3 * a.epochs) // 4), "seed": a.seed, "hidden": 64,
              "width": 32, "patience": a.epochs, "early_stop": "val_loss", "threads": 0,
              "torch_threads": a.torch_threads}
    rows = [run("tiny-edl", splits, a.work, **common)]
    if not a.skip_bce:
        rows.append(run("tiny-bce", splits, a.work, head="bce", **common))
    cols = ["seconds", "cpu_seconds", "epochs", "images_per_s", "action_F1all", "reason_F1all",
            "action_mF1", "reason_mF1", "auroc_u_errors", "ece_action", "ece_reason"]
    print(f"\nsynth --n {a.n} --no-defects, {rows[0]['train_images']} train images, model input "
          f"{a.image_size}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("run".ljust(10) + "".join(c[:13].rjust(14) for c in cols))
    for r in rows:
        print(r["run"].ljust(10) + "".join(f"{r.get(c, float('nan')):14.3f}" for c in cols))
    edl = rows[0]
    ok = {k: (edl[k] <= v if k == "seconds" else edl[k] >= v) for k, v in BARS.items()}
    print("\nbars (tiny-edl): " + ", ".join(f"{k} {'>=' if k != 'seconds' else '<='} {v}: "
                                            f"{'PASS' if ok[k] else 'MISS'} ({edl[k]:.3f})"
                                            for k, v in BARS.items()))
    (a.work / "bench_train.json").write_text(json.dumps(rows, indent=2, default=float))


if __name__ == "__main__":
    main()
