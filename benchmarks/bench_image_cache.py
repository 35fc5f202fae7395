"""Training that decodes once: images/s per epoch without and with the decoded-image
cache, in one run, on the same synthetic images and the same trainable tiny model.

    python benchmarks/bench_image_cache.py --work /tmp/bench-ic --n 300 --size 1280x720

Makes ``bddoia synth --n N --size SIZE --no-defects`` (JPEGs; unless WORK/clean/splits exists),
cleans and splits it, then trains three runs of ``--epochs`` epochs, each timed per epoch:

    before     image_cache off: epoch 0 decodes every JPEG, later epochs read the in-memory copy
               (the previous behaviour: at 1280x736 that copy is ~2.8 MB an image in RAM)
    cold       image cache on, empty: decodes once into the cache, then epochs read it
    warm       image cache on, filled (a second run, phase 2, a re-run): no decoding at all

and prints images/s of each epoch, the training seconds, wall and CPU seconds (the cold run's
include its one-time decode) and the ratio of ``before``'s wall time to each run's. A 1-epoch
warm-up run comes first, unreported, so no run pays the process's imports. The models are identical (same seed), so the runs differ only in where
the pixels come from.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import prepare


def run(name: str, splits: Path, work: Path, cache: Path, **kw) -> dict:
    from bddoia_tools.pipelines.train import TrainConfig, train

    out = work / "runs" / name
    cfg = TrainConfig(splits_dir=str(splits), out=str(out), force=True, cache_dir=str(cache),
                      **kw)
    c0, t0 = time.process_time(), time.perf_counter()
    s = train(cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    m = pd.read_parquet(out / "metrics.parquet")
    return {"run": name, "wall": wall, "cpu": cpu, "per_epoch": list(m["train_images_per_s"]),
            "train_s": float(m["train_seconds"].sum()), "images": s.train_images,
            "val_loss": list(m["val_loss"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bddoia-bench-ic"))
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--size", default="1280x720", help="synth image size (the released size)")
    ap.add_argument("--image-size", default="160x96", help="model input WxH")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--augment", action="store_true", help="conventional AG on (random, per epoch)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    load = os.getloadavg()
    splits = prepare(a.work, a.n, a.size, a.seed)
    w, h = (int(v) for v in a.image_size.split("x"))
    common = {"image_size": (w, h), "epochs": a.epochs, "batch_size": a.batch_size,
              "seed": a.seed, "hidden": 64, "width": 32, "patience": a.epochs,
              "early_stop": "val_loss", "augment": a.augment}
    # a new, empty cache folder for the cold run (made here, so nothing else is in it)
    a.work.mkdir(parents=True, exist_ok=True)
    cache = Path(tempfile.mkdtemp(prefix="ic-cache-", dir=a.work))
    # warm-up (not reported): the first run in a process also pays the imports of torch & co.
    run("warmup", splits, a.work, a.work / "ic-nocache", image_cache=False,
        **{**common, "epochs": 1, "patience": 1})
    before = run("before", splits, a.work, a.work / "ic-nocache", image_cache=False, **common)
    cold = run("cold", splits, a.work, cache, **common)
    warm = run("warm", splits, a.work, cache, **common)
    rows = [before, cold, warm]
    same = before["val_loss"] == cold["val_loss"] == warm["val_loss"]

    print(f"\nsynth --n {a.n} --size {a.size} (JPEG), {before['images']} train images, model "
          f"input {a.image_size}, {a.epochs} epochs, batch {a.batch_size}, "
          f"AG {'on' if a.augment else 'off'}; load average at start "
          f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} CPUs")
    eps = [f"ep{e} img/s" for e in range(a.epochs)]
    head = ["run", *eps, "train s", "wall s", "cpu s", "wall ratio"]
    print("".join(c.rjust(12) for c in head))
    for r in rows:
        vals = [*r["per_epoch"], r["train_s"], r["wall"], r["cpu"], before["wall"] / r["wall"]]
        print(r["run"].rjust(12) + "".join(f"{v:12.2f}" for v in vals))
    print(f"\nepoch 0 images/s, warm cache vs before: "
          f"{warm['per_epoch'][0] / before['per_epoch'][0]:.2f}x; "
          f"whole run: {before['wall'] / warm['wall']:.2f}x; "
          f"identical val losses in all three runs: {same}")


if __name__ == "__main__":
    main()
