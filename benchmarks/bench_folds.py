"""Out-of-fold audit at cached-feature speed: K fold models for the released train
split's 16,082 images, trained on cached features, against the main run's own training.

With a frozen extractor (``oia-r50``, ``tiny --freeze-backbone``) ``bddoia audit --folds K``
retrains only what sits on the features (global/local nets, selectors, heads) K times, in memory
(:func:`bddoia_tools.pipelines.crossfit.crossfit_features`). This benchmark times exactly that function on
features of the real shapes, drawn at random (no images are decoded: the feature cache is what
the folds read), for

- ``tiny``: the tiny CNN frozen at width 32 (64 channels on a 3x5 grid, 20 boxes x 256-d, the
  demo's hidden size 64);
- ``r50``: the dimensions of ``oia-r50`` (FPN 256 channels on the 3x5 grid, 20 boxes x 1,024-d
  ``fc7`` features), with its hidden size 128.

and prints, per configuration, the seconds of one epoch of the main run's training on all the
rows (the baseline: what a run with ``--folds 0`` pays per epoch), the seconds of the K-fold
cross-fit in one process and in the worker processes the audit uses (the fold models side by
side, one torch thread each), their speed-up, whether both gave identical scores, the
*matmul floor* (:func:`matmul_floor`: the local net's two matrix products of every fold batch,
timed alone, over the workers: no fold training on this CPU can be faster at these settings),
and the target (K = 5 in under a minute). Labels are drawn at
fixed rates (actions common, explanations rare); the time does not depend on them.

    python benchmarks/bench_folds.py                        # K 5, 16,082 rows, 10 epochs
    python benchmarks/bench_folds.py --rows 4000 --epochs 2   # quick
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: label rates of the draw: actions often on, explanations rare (an assumption of this
#: benchmark, not the released split's measured rates; speed does not depend on them)
TRAIN_FREQ = np.array([0.60, 0.35, 0.28, 0.30] + [0.06] * 21)

CONFIGS = {  # name -> (channels, box_dim, hidden)
    "tiny": (64, 256, 64),
    "r50": (256, 1024, 128),
}


class _Arrays:
    """The cache's ``take(idx)`` over in-memory arrays (float16 as the feature cache stores)."""

    def __init__(self, n: int, channels: int, box_dim: int, boxes: int, grid, image_size, seed):
        g = np.random.default_rng(seed)
        gh, gw = grid
        self.glob = g.standard_normal((n, channels, gh, gw)).astype(np.float16)
        self.local = g.standard_normal((n, boxes, box_dim)).astype(np.float16)
        w, h = image_size
        xy = g.random((n, boxes, 2)) * [w * 0.8, h * 0.8]
        wh = 8 + g.random((n, boxes, 2)) * [w * 0.2, h * 0.2]
        self.boxes = np.concatenate([xy, xy + wh], axis=-1).astype(np.float32)
        self.mask = g.random((n, boxes)) < 0.7
        self.mask[:, 0] = True

    def __len__(self) -> int:
        return len(self.glob)

    def take(self, idx):
        return {"global": self.glob[idx], "local": self.local[idx], "boxes": self.boxes[idx],
                "mask": self.mask[idx]}


def make_model_factory(channels: int, box_dim: int, hidden: int, grid, image_size):
    import torch
    from torch import nn

    from bddoia_tools.model.config import ModelConfig
    from bddoia_tools.model.network import OIANet

    class FrozenFeatures(nn.Module):
        frozen = True

        def __init__(self):
            super().__init__()
            self.channels, self.box_dim, self.grid = channels, box_dim, grid

        def forward(self, images, boxes):  # pragma: no cover - the cache is read instead
            raise RuntimeError("features come from the cache")

    cfg = ModelConfig(name="tiny", hidden=hidden, image_size=image_size, grid=grid,
                      freeze_backbone=True)

    def make(fold: int):
        torch.manual_seed(1000 + fold)
        return OIANet(cfg, FrozenFeatures())

    return make


def matmul_floor(name: str, rows: int, k: int, epochs: int, batch: int, workers: int,
                 boxes: int = 20, reps: int = 200) -> float:
    """Seconds the K-fold training needs for the local net's two matrix products alone.

    Each training batch multiplies its ``batch x boxes`` box rows ``(box_dim + 4)``-wide by the
    local net's weight (forward) and the output gradient back onto the same rows (the weight's
    gradient; the features need none). Timed on one torch thread, best of three rounds of
    ``reps``, times the batches of K fold models x ``epochs`` on ``(K - 1) / K`` of the rows,
    divided by ``workers``: a lower bound of the fold training on this CPU at these settings
    (everything else — the other layers, Adam, the loss — comes on top).
    """
    import torch

    _, box_dim, hidden = CONFIGS[name]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        x = torch.randn(batch * boxes, box_dim + 4)
        w = torch.randn(hidden, box_dim + 4)
        g = torch.randn(batch * boxes, hidden)
        for _ in range(10):
            x @ w.t(), g.t() @ x
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(reps):
                x @ w.t(), g.t() @ x
            best = min(best, (time.perf_counter() - t0) / reps)
    finally:
        torch.set_num_threads(threads)
    batches = math.ceil(rows * (k - 1) / k / batch) * k * epochs
    return best * batches / max(1, workers)


def run(name: str, rows: int, k: int, epochs: int, batch: int, seed: int,
        workers: int | None) -> dict:
    import torch

    from bddoia_tools.pipelines import crossfit as CF
    from bddoia_tools.pipelines.features import CachedSource

    channels, box_dim, hidden = CONFIGS[name]
    grid, image_size = (3, 5), (1280, 736)
    arrays = _Arrays(rows, channels, box_dim, 20, grid, image_size, seed)
    g = np.random.default_rng(seed + 1)
    y = (g.random((rows, 25)) < TRAIN_FREQ).astype(np.int8)
    source = CachedSource(arrays, y, np.ones(rows, np.float32))
    make = make_model_factory(channels, box_dim, hidden, grid, image_size)
    cfg = CF.FitConfig(epochs=epochs, batch_size=batch, seed=seed)
    # warm-up (torch's first calls), then the baseline: one epoch of the main run's training on
    # every row (what --folds 0 pays per epoch)
    CF.fit_on_features(make(-2), source, np.arange(min(rows, 4 * batch)),
                       CF.FitConfig(epochs=1, batch_size=batch, seed=seed))
    t0 = time.perf_counter()
    CF.fit_on_features(make(-1), source, np.arange(rows), CF.FitConfig(epochs=1, batch_size=batch,
                                                                       seed=seed))
    one_epoch = time.perf_counter() - t0
    groups = [f"v{i // 5}" for i in range(rows)]  # 5 frames per source video
    folds = CF.assign_folds(groups, k, seed=seed)
    out = {"model": name, "rows": rows, "k": k, "epochs": epochs, "batch": batch,
           "threads": torch.get_num_threads(), "one_epoch_s": one_epoch}
    names = [f"{i}.jpg" for i in range(rows)]
    for tag, w in (("one_process", 1), ("workers", workers)):
        t0 = time.perf_counter()
        cf = CF.crossfit_features(make, source, folds, cfg, file_names=names, workers=w)
        out[f"{tag}_s"] = time.perf_counter() - t0
        assert np.isfinite(cf.alpha).all(), "every row must be scored out of fold"
        out[f"{tag}_alpha"] = cf.alpha
    out["same"] = bool(np.array_equal(out.pop("one_process_alpha"), out.pop("workers_alpha")))
    out["n_workers"] = CF.fold_workers(k) if workers is None else min(workers, k)
    out["floor_s"] = matmul_floor(name, rows, k, epochs, batch, out["n_workers"])
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=16082, help="train rows (released split: 16,082)")
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=10, help="epochs per fold model (the main "
                    "run's best epoch + 1)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--models", default="tiny,r50")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the one-epoch "
                    "baseline (default 1; fold models always train with one)")
    ap.add_argument("--workers", type=int, default=None, help="fold processes (default: what "
                    "`bddoia audit --folds` picks, the free CPUs)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    print(f"load average {os.getloadavg()[0]:.1f}; torch {a.threads} thread(s)")
    head = (f"{'model':6s} {'rows':>6s} {'K':>2s} {'epochs':>6s} {'batch':>5s} "
            f"{'1 epoch (s)':>11s} {'K folds, 1 proc (s)':>19s} {'K folds, N procs (s)':>21s} "
            f"{'speed-up':>8s} {'same':>4s} {'matmul floor (s)':>16s}  target")
    print(head)
    print("-" * len(head))
    for name in a.models.split(","):
        r = run(name, a.rows, a.k, a.epochs, a.batch_size, a.seed, a.workers)
        ok = "met" if r["workers_s"] < 60 else "not met"
        procs = f"{r['workers_s']:.1f} ({r['n_workers']})"
        print(f"{r['model']:6s} {r['rows']:6d} {r['k']:2d} {r['epochs']:6d} {r['batch']:5d} "
              f"{r['one_epoch_s']:11.1f} {r['one_process_s']:19.1f} {procs:>21s} "
              f"{r['one_process_s'] / r['workers_s']:7.2f}x {'yes' if r['same'] else 'NO':>4s}"
              f" {r['floor_s']:16.1f}  < 60 s: {ok}", flush=True)
    print("1 epoch: the main run's training on all rows (one process); K folds x E epochs on "
          "(K-1)/K of the rows each is about E x (K-1) epochs, plus scoring. N procs: fold "
          "models side by side (one torch thread each, the features memory-mapped); same: "
          "identical scores either way. Matmul floor: the local net's forward and weight-gradient "
          "products alone, timed on one thread, for every batch of the K folds, divided by the N "
          "procs: the fold training cannot be faster on this CPU at these settings.")


if __name__ == "__main__":
    main()
