"""Audit speed benchmarks: scoring, a full 23,000-image audit and the canned queries.

Run:  .venv/bin/python benchmarks/bench_audit.py [--quick]

The mislabel-ranking quality comparison with cleanlab that used to live here simulated flipped
labels whose evidence stayed clean (the model confident in the true value), unlike the
simulation's own model mistakes, which flattered the audit by construction; it was removed.
The quality comparison is ``benchmarks/bench_noise.py`` (real model output, out-of-fold and
in-sample, uniform and annotator noise, >= 5 seeds, paired bootstrap; docs/AUDIT.md).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bddoia_tools.labels import N_LABELS
from bddoia_tools.pipelines import audit as A
from bddoia_tools.tables import write_parquet

RELEASED = {"train": 16082, "val": 2270, "test": 4572}  # 22,924 images


def _splits_fixture(root: Path, sizes: dict[str, int], seed: int = 0) -> dict[str, tuple]:
    g = np.random.default_rng(seed)
    out = {}
    for split, n in sizes.items():
        y = (g.random((n, N_LABELS)) < 0.2).astype(np.int8)
        names = [f"{split}{i:06d}.jpg" for i in range(n)]
        df = pd.DataFrame({"split": split, "file_name": names,
                           "image_path": [f"data/{f}" for f in names],
                           "source_video_id": [f[:-4] for f in names],
                           "actions": [r[:4].tolist() for r in y],
                           "reasons": [r[4:].tolist() for r in y],
                           "sha256": names, "dup_group": pd.array([None] * n, "Int64")})
        write_parquet(root / "splits" / f"{split}.parquet", df, {"config": {"root": str(root)}})
        e = g.gamma(1.5, 8.0, size=(n, N_LABELS, 2))
        wrong = g.random((n, N_LABELS)) < 0.1
        t = np.where(wrong, 1 - y, y)
        alpha = 1.0 + np.where(t == 1, e[..., 0] * 3, e[..., 1] * 0.2)
        beta = 1.0 + np.where(t == 1, e[..., 1] * 0.2, e[..., 0] * 3)
        out[split] = (names, y, alpha, beta)
    return out


def fixture_predictor(data: dict[str, tuple]):
    """A predictor (``run_audit(predictor=)``) that returns :func:`_splits_fixture`'s evidence
    for the rows of each split table it is given."""

    def predictor(split, df):
        names, y, a, b = data[split]
        idx = {f: i for i, f in enumerate(names)}
        sel = np.array([idx[f] for f in df["file_name"]], dtype=np.int64)
        return SimpleNamespace(file_name=list(df["file_name"]), y=y[sel], alpha=a[sel],
                               beta=b[sel], p=a[sel] / (a[sel] + b[sel]))

    return predictor


def bench_speed(sizes: dict[str, int], repeats: int = 5) -> tuple[list[dict], list[dict]]:
    from bddoia_tools.reports.db import canned_queries, connect_read_only, run_query

    n_total = sum(sizes.values())
    rows = []
    with tempfile.TemporaryDirectory() as tmpd:
        root = Path(tmpd)
        data = _splits_fixture(root, sizes)
        _, y, alpha, beta = data["train"]
        # 1. scoring from evidence (what the cached-feature head gives): u, H, E[H], MI, aggregates
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            s = A.score_split("train", data["train"][0], y, alpha, beta)
            A.image_scores(s, "actions")
            best = min(best, time.perf_counter() - t0)
        rows.append({"step": f"score {len(y)} images x 25 labels", "seconds": round(best, 3),
                     "images/s": int(len(y) / best), "target": ">= 5,000 images/s"})

        # 2. a full audit, no augmentation search: predictions -> six tables -> Parquet -> DuckDB
        predictor = fixture_predictor(data)
        cfg = A.AuditConfig(checkpoint=root / "none.pt", splits_dir=root / "splits",
                            out=root / "audit", augment=False)
        t0 = time.perf_counter()
        res = A.run_audit(cfg, predictor=predictor)
        full = time.perf_counter() - t0
        rows.append({"step": f"full audit of {n_total} images (no augmentation search)",
                     "seconds": round(full, 2), "images/s": int(n_total / full),
                     "target": "< 60 s"})
        # 3. canned queries over n_total x 25 label rows
        qrows = []
        con = connect_read_only(root / "audit")
        for name, path in canned_queries().items():
            sql = path.read_text()
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                n = len(con.execute(sql).fetchall())
                times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            run_query(root / "audit", sql)
            cold = time.perf_counter() - t0
            qrows.append({"query": name, "rows": n, "median ms": round(1000 * float(np.median(times)), 1),
                          "max ms": round(1000 * max(times), 1),
                          "with connect ms": round(1000 * cold, 1), "target": "< 100 ms"})
        con.close()
        qrows.append({"query": f"(label rows: {res.rows['label_scores']})", "rows": "",
                      "median ms": "", "max ms": "", "with connect ms": "", "target": ""})
    return rows, qrows


def _print(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(pd.DataFrame(rows).to_string(index=False))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    args = ap.parse_args(argv)
    sizes = {k: v // 10 for k, v in RELEASED.items()} if args.quick else RELEASED
    speed, queries = bench_speed(sizes)
    _print("Speed (this machine; synthetic evidence in the released split sizes)", speed)
    _print("Canned queries (reports/sql/*.sql) on the audit database", queries)


if __name__ == "__main__":
    main()
