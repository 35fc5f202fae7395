"""EDL vs BCE head on the same data, steps, seeds and start: per-label action F1.

    python benchmarks/bench_heads.py --work /tmp/bench_heads            # frozen CNN, cached features
    python benchmarks/bench_heads.py --work /tmp/bench_heads --trainable # the tiny CNN trained too

Makes clean synthetic data (``synth --n N --size 160x90 --no-defects``; kept when WORK has it),
then trains every ``--variants`` entry with every seed through ``bddoia_tools.pipelines.train.train``: same
splits, epochs, lr schedule, batch size and batch order (the order depends only on seed and
epoch), and the same initial weights of everything but the head's last layer (``torch.manual_seed``
before the model is built; the EDL head has two outputs per label, BCE one). The best epoch is
each head's ``--early-stop auto`` (val AUC for EDL, val loss for BCE) unless ``--monitor`` says
otherwise. Per label, a threshold is chosen on **val** (the one of a grid that maximises that
label's val F1; ``--thresholds 0.5`` keeps p > 0.5); test is scored once with it.

Printed: test F1 of the actions F, S, L, R, action F1all, explanation F1all as mean ± sd over
seeds, and each variant minus the first (the reference, ``bce``), paired by seed (mean ± sd of
the per-seed differences, and the min over seeds); the same at p > 0.5 on test and on val (what
settings are chosen by); then, without thresholds, val and test AUROC of p for L and R, its mean
over the 25 labels and over the 21 explanations, and AUROC(u, errors) (:data:`RANKING`).
Everything is also written to
``WORK/bench_heads.json`` / ``.parquet``. Numbers are from one run; nothing is tuned on test.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_phase2 import prepare  # the same data recipe as the phase-2 benchmark

from bddoia_tools.pipelines.metrics import f1_per_label, roc_counts, samples_prf

#: The EDL objective with softplus evidence and no logit BCE: the base of the screen,
#: spelled out so a variant keeps its meaning when the defaults move.
SOFTPLUS = {"head": "edl", "evidence": "softplus", "logit_bce": 0.0}
#: Named head/objective settings (TrainConfig fields). ``edl`` is the EDL default (now exp
#: evidence + logit BCE 2, the same settings as ``edl_exp_lbce2``).
VARIANTS: dict[str, dict] = {
    "bce": {"head": "bce"},
    # BCE with EDL's best-epoch monitor (val AUC): both heads' epochs chosen the same way
    "bce_auc": {"head": "bce", "early_stop": "val_auc"},
    "edl": {"head": "edl"},
    "edl_softplus": SOFTPLUS,
    "edl_exp": {**SOFTPLUS, "evidence": "exp"},
    "edl_log": {**SOFTPLUS, "loss": "log"},
    "edl_nokl": {**SOFTPLUS, "kl_scale": 0.0},
    "edl_kl01": {**SOFTPLUS, "kl_scale": 0.1},
    "edl_exp_kl01": {**SOFTPLUS, "evidence": "exp", "kl_scale": 0.1},
    "edl_kl3": {**SOFTPLUS, "kl_scale": 3.0},
    "edl_anneal2": {**SOFTPLUS, "kl_anneal_epochs": 2},
    "edl_mse": {**SOFTPLUS, "loss": "mse"},
    "edl_exp_log": {**SOFTPLUS, "evidence": "exp", "loss": "log"},
    "edl_pw4": {**SOFTPLUS, "action_pos_weight": (1.0, 1.0, 4.0, 4.0)},
    "edl_pw8": {**SOFTPLUS, "action_pos_weight": (1.0, 1.0, 8.0, 8.0)},
    "edl_lr1": {**SOFTPLUS, "lr": 1e-3},
    "edl_lr4": {**SOFTPLUS, "lr": 4e-3},
    "edl_paper": {**SOFTPLUS, "loss_reduction": "sum", "pos_weight": False},
    # + c · BCE on the evidence logit ln e+ − ln e− (TrainConfig.logit_bce; docs/MODEL.md)
    "edl_lbce05": {**SOFTPLUS, "logit_bce": 0.5},
    "edl_lbce1": {**SOFTPLUS, "logit_bce": 1.0},
    "edl_lbce2": {**SOFTPLUS, "logit_bce": 2.0},
    "edl_lbce1_kl01": {**SOFTPLUS, "logit_bce": 1.0, "kl_scale": 0.1},
    "edl_exp_lbce05": {"head": "edl", "evidence": "exp", "logit_bce": 0.5},
    "edl_exp_lbce1": {"head": "edl", "evidence": "exp", "logit_bce": 1.0},
    "edl_exp_lbce2": {"head": "edl", "evidence": "exp", "logit_bce": 2.0},
    "edl_exp_lbce4": {"head": "edl", "evidence": "exp", "logit_bce": 4.0},
    "edl_exp_lbce1_kl01": {"head": "edl", "evidence": "exp", "logit_bce": 1.0, "kl_scale": 0.1},
}
#: Threshold grid searched per label on val.
GRID = np.round(np.arange(0.05, 0.951, 0.025), 3)
ACTIONS = ("F", "S", "L", "R")
METRICS = ("F1_F", "F1_S", "F1_L", "F1_R", "action_F1all", "reason_F1all")
#: Ranking and uncertainty, no threshold: AUROC of p for left / right, the mean AUROC of p over
#: the 25 labels and over the 21 explanations, and AUROC(u, errors at p > 0.5) over all labels
#: (NaN for BCE: no u).
RANKING = ("auc_L", "auc_R", "auc_mean", "auc_expl", "auroc_u_errors")


def choose_thresholds(y: np.ndarray, p: np.ndarray, grid: np.ndarray = GRID) -> np.ndarray:
    """``(L,)`` per-label threshold of ``grid`` with the best val F1 (ties: closest to 0.5)."""
    order = np.argsort(np.abs(grid - 0.5), kind="stable")
    g = grid[order]
    f1 = np.stack([f1_per_label(y, p > t) for t in g])  # (G, L)
    return g[np.argmax(f1, axis=0)]


def scores(y: np.ndarray, p: np.ndarray, thr: np.ndarray) -> dict[str, float]:
    yhat = p > thr
    f1 = f1_per_label(y, yhat)
    out = {f"F1_{a}": float(f1[i]) for i, a in enumerate(ACTIONS)}
    out["action_F1all"] = samples_prf(y[:, :4], yhat[:, :4])[2]
    out["reason_F1all"] = samples_prf(y[:, 4:], yhat[:, 4:])[2]
    return out


def best_f1(y: np.ndarray, p: np.ndarray) -> float:
    """The F1 of one label at its best threshold on these very labels (every distinct ``p``):
    an upper bound, not a result. Beside the val-threshold F1 it tells a gap in ranking from a
    gap in how well a val threshold transfers."""
    tps, fps = roc_counts(y, p)
    if not tps[-1]:
        return float("nan")
    return float((2.0 * tps / (tps + fps + tps[-1])).max())


def ranking(y: np.ndarray, p: np.ndarray, u: np.ndarray | None) -> dict[str, float]:
    """:data:`RANKING` of one split (``u`` None: a head without evidence)."""
    from bddoia_tools.pipelines.metrics import auroc

    aucs = [auroc(y[:, j].astype(bool), p[:, j]) for j in range(y.shape[1])]
    return {"auc_L": aucs[2], "auc_R": aucs[3], "auc_mean": float(np.nanmean(aucs)),
            "auc_expl": float(np.nanmean(aucs[4:])),
            "auroc_u_errors": (float("nan") if u is None
                               else auroc((p > 0.5) != y.astype(bool), u))}


def run_one(name: str, kw: dict, seed: int, splits: Path, work: Path, a) -> dict:
    from bddoia_tools.pipelines.predict import predict
    from bddoia_tools.pipelines.train import TrainConfig, train

    out = work / "runs" / f"{name}_s{seed}"
    cfg = dict(splits_dir=str(splits), out=str(out), model="tiny", image_size=(160, 96),
                      hidden=a.hidden, freeze_backbone=not a.trainable,
                      boxes=str(splits.parent.parent / "synth" / "boxes.parquet"),
                      epochs=a.epochs, lr=a.lr, lr_step=max(1, (2 * a.epochs) // 3),
                      patience=a.epochs, batch_size=16, torch_threads=1, seed=seed,
                      cache_dir=str(work / "cache"), force=True,
                      **({"early_stop": a.monitor} if a.monitor != "auto" else {}))
    cfg.update(kw)  # a variant may set any TrainConfig field, lr included
    done = out / "bench_row.json"
    key = {k: str(v) for k, v in cfg.items()}
    saved = json.loads(done.read_text()) if a.reuse and done.is_file() else None
    if saved is not None and saved.get("config") == key and "best_checkpoint" in saved:
        best, best_epoch, secs = saved["best_checkpoint"], saved["best_epoch"], saved["seconds"]
    else:
        t0 = time.perf_counter()
        s = train(TrainConfig(**cfg))
        best, best_epoch, secs = s.best_checkpoint, s.best_epoch, time.perf_counter() - t0
        done.write_text(json.dumps({"config": key, "best_checkpoint": best,
                                    "best_epoch": best_epoch, "seconds": secs}))
    pv = predict(best, splits, "val", cache_dir=work / "cache")
    pt = predict(best, splits, "test", cache_dir=work / "cache")
    thr = (np.full(pv.y.shape[1], 0.5) if a.thresholds == "0.5"
           else choose_thresholds(pv.y, pv.p))
    half = np.full(thr.shape, 0.5)
    return {"variant": name, "seed": seed, "best_epoch": best_epoch, "seconds": secs,
            **scores(pt.y, pt.p, thr),
            **{f"thr_{c}": float(thr[i]) for i, c in enumerate(ACTIONS)},
            **{f"opt_F1_{c}": best_f1(pt.y[:, i], pt.p[:, i]) for i, c in enumerate(ACTIONS)},
            **{f"p05_{k}": v for k, v in scores(pt.y, pt.p, half).items()},
            # val at p > 0.5 (what a variant is chosen by; the val-threshold F1 is optimistic)
            **{f"val_p05_{k}": v for k, v in scores(pv.y, pv.p, half).items()},
            **{f"val_{k}": v for k, v in ranking(pv.y, pv.p, pv.u).items()},
            **{f"test_{k}": v for k, v in ranking(pt.y, pt.p, pt.u).items()}}


def summary_text(df: pd.DataFrame, ref: str, prefix: str = "",
                 metrics: tuple[str, ...] = METRICS) -> str:
    """Mean ± sd per variant of the ``prefix``-ed ``metrics``, then each minus ``ref``."""
    df = df[["variant", "seed", *(prefix + m for m in metrics)]].rename(
        columns={prefix + m: m for m in metrics})
    lines = [f"{'variant':14s}" + "".join(f"{m:>16s}" for m in metrics)]
    for v, g in df.groupby("variant", sort=False):
        cells = [f"{g[m].mean():.3f} ± {g[m].std(ddof=1):.3f}" for m in metrics]
        lines.append(f"{v:14s}" + "".join(f"{c:>16s}" for c in cells))
    lines += ["", f"variant − {ref}, paired by seed: mean ± sd [min over seeds]"]
    r = df[df["variant"] == ref].set_index("seed")
    for v, g in df.groupby("variant", sort=False):
        if v == ref:
            continue
        d = g.set_index("seed")[list(metrics)] - r[list(metrics)]
        cells = [f"{d[m].mean():+.3f}±{d[m].std(ddof=1):.3f} [{d[m].min():+.3f}]"
                 for m in metrics]
        lines.append(f"{v:14s}" + "".join(f"{c:>24s}" for c in cells))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bddoia-bench-heads"))
    ap.add_argument("--n", type=int, default=1500)
    ap.add_argument("--size", default="160x90")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0,
                    help="seeds FIRST .. FIRST+SEEDS-1 (two processes on one WORK can split the "
                         "seeds; a last --first-seed 0 --seeds N --reuse prints them all)")
    ap.add_argument("--variants", default="bce,edl", help=f"from {list(VARIANTS)}; first = ref")
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--trainable", action="store_true", help="train the tiny CNN too")
    ap.add_argument("--monitor", default="auto", choices=("auto", "val_auc", "val_loss"))
    ap.add_argument("--thresholds", default="val", choices=("val", "0.5"))
    ap.add_argument("--reuse", action="store_true",
                    help="keep the runs of WORK made with the same settings (add variants later)")
    a = ap.parse_args()
    names = a.variants.split(",")
    bad = [n for n in names if n not in VARIANTS]
    if bad:
        ap.error(f"unknown variants {bad}; choose from {list(VARIANTS)}")
    splits = prepare(a.work, "clean", a.n, a.size, 0)
    t_all = time.perf_counter()
    rows = []
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    for seed in seeds:
        for n in names:
            r = run_one(n, VARIANTS[n], seed, splits, a.work / "clean", a)
            rows.append(r)
            print(f"  seed {seed} {n:12s} L {r['F1_L']:.3f} R {r['F1_R']:.3f} action F1all "
                  f"{r['action_F1all']:.3f} ({r['seconds']:.0f} s)", file=sys.stderr, flush=True)
    df = pd.DataFrame(rows)
    text = "\n\n".join(f"{title}\n{summary_text(df, names[0], pre)}" for title, pre in (
        ("test, per-label thresholds chosen on val:", ""), ("test, p > 0.5:", "p05_"),
        ("val, p > 0.5 (what settings are chosen by):", "val_p05_")))
    text += ("\n\ntest, each label's F1 at its best threshold *on test* (an upper bound, not a "
             "result: ranking without threshold transfer):\n"
             + summary_text(df, names[0], "opt_", tuple(f"F1_{c}" for c in ACTIONS)))
    text += "\n\n" + "\n\n".join(
        f"{title}\n{summary_text(df, names[0], pre, RANKING)}" for title, pre in (
            ("val, ranking (AUROC of p) and AUROC(u, errors):", "val_"),
            ("test, ranking (AUROC of p) and AUROC(u, errors):", "test_")))
    how = "trainable tiny CNN" if a.trainable else "frozen tiny CNN, cached features"
    head = (f"synth --n {a.n} --size {a.size} --no-defects; {how}; {a.epochs} epochs lr {a.lr:g} "
            f"x0.1 at {max(1, (2 * a.epochs) // 3)}; batch 16; seeds {seeds.start}..{seeds.stop - 1}; "
            f"best epoch by {a.monitor}; thresholds {a.thresholds}; test; "
            f"{time.perf_counter() - t_all:.0f} s")
    print(head + "\n" + text)
    df.to_parquet(a.work / "bench_heads.parquet", index=False)
    (a.work / "bench_heads.json").write_text(json.dumps({"setup": head, "table": text,
                                                         "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
