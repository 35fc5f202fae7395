"""Audit benchmarks: speed (scoring, a full 23,000-image audit, canned queries) and the quality
of the mislabel ranking against cleanlab's multilabel label-issue ranking.

Run:  .venv/bin/python benchmarks/bench_audit.py [--quick] [--no-quality] [--no-speed]

Quality set-up (stated in the printed table). Without a model: a simulated, calibrated EDL
model on 25 labels. Most images are clear scenes where the model has much evidence for the true
label; 15% are ambiguous scenes where some labels are genuinely uncertain (latent θ ~ U(0.2, 0.8),
the annotation is a draw from θ and the model has little evidence, p ≈ θ); 1% of clear labels are
confident model mistakes; and k clear images get one planted flipped label. Both methods get the
*same* predicted probabilities p: cleanlab ranks by
``cleanlab.multilabel_classification.rank.get_label_quality_scores(labels, p)`` (ascending),
the audit by its confident-disagreement score max_j |y − p| (1 − u) (descending), which also
uses the evidence S behind p. Precision@k counts planted images among the top k (k = the number
of planted flips).

``--real N`` adds the same comparison on ``bddoia synth N`` (its ``truth.json`` lists the
flipped labels) -> ``bddoia clean`` -> ``bddoia splits`` -> a tiny EDL model trained on CPU
(``--epochs``, ``--size``; early stop on val AUC) -> ``bddoia audit``, over every audited image.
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
from bddoia_tools.tables import write_parquet
from pipelines import audit as A

RELEASED = {"train": 16082, "val": 2270, "test": 4572}  # 22,924 images


def simulate(n: int, n_flips: int, seed: int = 0, ambiguous_share: float = 0.15,
             prevalence: float = 0.2):
    """Simulated EDL evidence with planted flips (see the module docstring)."""
    g = np.random.default_rng(seed)
    y_true = (g.random((n, N_LABELS)) < prevalence).astype(np.int8)
    e_true = 5.0 + g.gamma(2.0, 15.0, size=(n, N_LABELS))
    e_other = g.gamma(1.0, 0.5, size=(n, N_LABELS))
    alpha = 1.0 + np.where(y_true == 1, e_true, e_other)
    beta = 1.0 + np.where(y_true == 1, e_other, e_true)
    y_obs = y_true.copy()
    amb_img = g.random(n) < ambiguous_share
    amb = amb_img[:, None] & (g.random((n, N_LABELS)) < 0.3)
    theta = g.uniform(0.2, 0.8, size=(n, N_LABELS))
    s_amb = 2.0 + g.gamma(2.0, 2.0, size=(n, N_LABELS))  # little evidence
    y_obs[amb] = (g.random(amb.sum()) < theta[amb]).astype(np.int8)
    alpha[amb] = 1.0 + theta[amb] * s_amb[amb]
    beta[amb] = 1.0 + (1.0 - theta[amb]) * s_amb[amb]
    # confident model mistakes on clear labels: moderate evidence for the wrong side
    mistake = ~amb & (g.random((n, N_LABELS)) < 0.01)
    e_wrong = 3.0 + g.gamma(2.0, 3.0, size=(n, N_LABELS))
    alpha[mistake & (y_true == 0)] = 1.0 + e_wrong[mistake & (y_true == 0)]
    beta[mistake & (y_true == 0)] = 1.0 + 0.3
    beta[mistake & (y_true == 1)] = 1.0 + e_wrong[mistake & (y_true == 1)]
    alpha[mistake & (y_true == 1)] = 1.0 + 0.3
    clear = np.nonzero(~amb_img)[0]
    flipped = np.sort(g.choice(clear, size=n_flips, replace=False))
    labels = g.integers(0, N_LABELS, size=n_flips)
    y_obs[flipped, labels] = 1 - y_obs[flipped, labels]
    return y_obs, alpha, beta, flipped


def precision_at_k(order: np.ndarray, planted: np.ndarray) -> float:
    k = len(planted)
    return float(np.isin(order[:k], planted).sum()) / k


def bench_quality(n: int, n_flips: int, seeds: list[int]) -> list[dict]:
    from cleanlab.multilabel_classification import filter as cl_filter
    from cleanlab.multilabel_classification import rank as cl_rank

    rows = []
    for seed in seeds:
        y, alpha, beta, flipped = simulate(n, n_flips, seed)
        s = A.score_split("train", [str(i) for i in range(n)], y, alpha, beta)
        p = s.scores.p
        _, ours = A.disagreement_scores(s)
        no_u = np.abs(y - p).max(axis=1)
        labels = [list(np.nonzero(r)[0]) for r in y]
        t0 = time.perf_counter()
        cl = cl_rank.get_label_quality_scores(labels, p)
        cl_s = time.perf_counter() - t0
        cl_min = cl_rank.get_label_quality_scores(
            labels, p, aggregator_kwargs={"method": "softmin", "temperature": 0.1})
        issues = cl_filter.find_label_issues(labels, p)
        t0 = time.perf_counter()
        ours_order = np.lexsort((np.arange(n), -ours))
        ours_s = time.perf_counter() - t0
        rows.append({
            "seed": seed, "images": n, "k (planted)": n_flips,
            "audit P@k": precision_at_k(ours_order, flipped),
            "audit w/o u P@k": precision_at_k(np.lexsort((np.arange(n), -no_u)), flipped),
            "cleanlab P@k": precision_at_k(np.lexsort((np.arange(n), cl)), flipped),
            "cleanlab softmin P@k": precision_at_k(np.lexsort((np.arange(n), cl_min)), flipped),
            "cleanlab find_label_issues": f"{int(issues.sum())} flagged, "
                                          f"{int(np.isin(np.nonzero(issues)[0], flipped).sum())} "
                                          "planted",
            "cleanlab s": round(cl_s, 3), "audit s": round(ours_s, 4),
        })
    return rows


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


def bench_speed(sizes: dict[str, int], repeats: int = 5) -> tuple[list[dict], list[dict]]:
    from reports.db import canned_queries, connect_read_only, run_query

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
        def predictor(split, df):
            names, yy, a, b = data[split]
            idx = {f: i for i, f in enumerate(names)}
            sel = np.array([idx[f] for f in df["file_name"]], dtype=np.int64)
            return SimpleNamespace(file_name=list(df["file_name"]), y=yy[sel], alpha=a[sel],
                                   beta=b[sel], p=a[sel] / (a[sel] + b[sel]))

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


def bench_real(n: int, epochs: int, size: tuple[int, int] = (256, 144), seed: int = 0,
               keep: Path | None = None) -> list[dict]:
    """``bddoia synth`` -> clean -> splits -> tiny EDL model -> audit; rank the planted flips.

    Both methods get the same model's p on every audited image (train, val and test; the model
    saw the train labels, flips included, so this is in-sample for train).
    """
    import json

    from cleanlab.multilabel_classification import rank as cl_rank

    from bddoia_tools.clean import CleanConfig, clean
    from bddoia_tools.splits import run_splits
    from bddoia_tools.synth import generate
    from pipelines.train import TrainConfig, train

    tmp = tempfile.TemporaryDirectory() if keep is None else None
    root = Path(tmp.name) if tmp else keep
    t0 = time.perf_counter()
    generate(root / "synth", n, seed=seed, size=size, workers=2, force=True)
    clean(CleanConfig(root=root / "synth", expected_size=size), root / "out", force=True)
    run_splits(root / "out", force=True)
    t_data = time.perf_counter() - t0
    t0 = time.perf_counter()
    run = train(TrainConfig(splits_dir=str(root / "out" / "splits"), out=str(root / "run"),
                            image_size=size, epochs=epochs, batch_size=16, seed=seed,
                            proposals="table", boxes=str(root / "synth" / "boxes.parquet"),
                            cache_dir=str(root / "cache"), early_stop="val_auc", force=True))
    t_train = time.perf_counter() - t0
    t0 = time.perf_counter()
    A.run_audit(A.AuditConfig(checkpoint=Path(run.best_checkpoint),
                              splits_dir=root / "out" / "splits", out=root / "audit",
                              augment=False, cache_dir=root / "cache", force=True))
    t_audit = time.perf_counter() - t0
    import pyarrow.parquet as pq

    ls = pq.read_table(root / "audit" / "label_scores").to_pandas()
    ls = ls.sort_values(["split", "file_name"], kind="stable")
    names = ls["file_name"].to_numpy()[::N_LABELS]
    y = ls["y"].to_numpy().reshape(-1, N_LABELS)
    alpha = ls["alpha"].to_numpy().reshape(-1, N_LABELS)
    beta = ls["beta"].to_numpy().reshape(-1, N_LABELS)
    truth = json.loads((root / "synth" / "truth.json").read_text())
    flipped_names = {f["file_name"] for f in truth["flipped_labels"]}
    planted = np.nonzero(np.isin(names, list(flipped_names)))[0]
    s = A.score_split("all", list(names), y, alpha, beta)
    p = s.scores.p
    _, ours = A.disagreement_scores(s)
    no_u = np.abs(y - p).max(axis=1)
    cl = cl_rank.get_label_quality_scores([list(np.nonzero(r)[0]) for r in y], p)
    m = len(names)
    if tmp:
        tmp.cleanup()
    return [{
        "images audited": m, "k (planted flips)": len(planted),
        "audit P@k": round(precision_at_k(np.lexsort((np.arange(m), -ours)), planted), 3),
        "audit w/o u P@k": round(precision_at_k(np.lexsort((np.arange(m), -no_u)), planted), 3),
        "cleanlab P@k": round(precision_at_k(np.lexsort((np.arange(m), cl)), planted), 3),
        "random P@k": round(len(planted) / m, 3),
        "val_auc": round(float(run.val.get("val_auc", float("nan"))), 3),
        "data s": round(t_data, 1), "train s": round(t_train, 1), "audit s": round(t_audit, 1),
    }]


def _print(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    print(pd.DataFrame(rows).to_string(index=False))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a smoke run)")
    ap.add_argument("--no-quality", action="store_true")
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--real", type=int, default=0, metavar="N",
                    help="also run bddoia synth N -> clean -> splits -> train -> audit")
    ap.add_argument("--epochs", type=int, default=8, help="training epochs for --real")
    ap.add_argument("--keep", type=Path, default=None, help="keep --real's files here")
    ap.add_argument("--size", default="256x144", help="image size WxH for --real")
    args = ap.parse_args(argv)
    if not args.no_speed:
        sizes = {k: v // 10 for k, v in RELEASED.items()} if args.quick else RELEASED
        speed, queries = bench_speed(sizes)
        _print("Speed (this machine; synthetic evidence in the released split sizes)", speed)
        _print("Canned queries (reports/sql/*.sql) on the audit database", queries)
    if not args.no_quality:
        n, k = (2000, 50) if args.quick else (10000, 200)
        rows = bench_quality(n, k, seeds=[0, 1, 2])
        _print("Mislabel ranking, simulated calibrated EDL model with planted flips "
               "(same p for both methods)", rows)
        mean = {c: round(float(np.mean([r[c] for r in rows])), 3)
                for c in ("audit P@k", "audit w/o u P@k", "cleanlab P@k",
                          "cleanlab softmin P@k")}
        print(f"mean precision@k: {mean}")
    if args.real:
        _print(f"Mislabel ranking on bddoia synth {args.real} + a tiny EDL model trained "
               f"{args.epochs} epochs (same p for both methods)",
               bench_real(args.real, args.epochs, keep=args.keep,
                          size=tuple(int(v) for v in args.size.lower().split("x"))))


if __name__ == "__main__":
    main()
