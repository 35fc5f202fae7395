"""Does the audit's fused "review first" ranking find planted annotation errors better than cleanlab?

Two stages, so that every choice is fixed before the reported seeds are scored:

1. **fit** (the expensive part, one pickle per dataset in ``--work``): for each noise generator and
   seed, ``bddoia synth`` -> ``bddoia clean`` -> ``bddoia splits`` -> the demo's phase-1 model (the
   trainable tiny CNN, the demo's schedule: ``bddoia_tools.cli.demo.phase1_config``) -> its
   evidence, penultimate features and training dynamics on train and val. Two generators:
   ``annotator`` (the tool's crowd-annotator noise, ``bddoia synth --noise annotator``) and
   ``structural`` (written here, unlike it: a record carries another image's labels, an
   explanation is added that the scene does not show, or an action is dropped while its
   explanation stays), planted on a noise-free synthetic set after ``bddoia splits``.
2. **score**: every method ranks the kept train images from the same evidence: the audit's fused
   score (:mod:`bddoia_tools.pipelines.audit.fusion`, coefficients shipped in the package and
   fitted by ``--fit-fusion`` on the tuning seeds only), each of its evidence columns alone, and
   every cleanlab multilabel aggregator (default EMA, ``np.min``, ``np.mean``, softmin T = 0.1,
   0.2, 0.5) on the same probabilities. AUPRC, precision@k and recall@k per noise kind, paired
   bootstrap intervals against the best cleanlab aggregator on the reported seeds, the error
   of ``estimated_label_errors``, the kind-separation AUROCs and whether the rules were learned.
3. **fit --folds K / score --folds K** (cleanlab's documented configuration scores out-of-sample
   probabilities): ``bddoia audit --folds K`` on each fit's checkpoint (the library's
   ``run_audit`` with the CLI's fold trainer: the audit's group-aware folds, K whole trainings of
   the main run's recipe), its out-of-fold train evidence stored per fit and checked out of fold;
   then the same tables on it (the fused score with the shipped coefficients, every cleanlab
   aggregator on the out-of-fold p) beside in-sample, paired over the same images, and the fold
   trainings' wall time against the main run's.

Run (tuning seeds first, reported seeds after; ``--fit-fusion`` prints the coefficients):

    python benchmarks/bench_noise.py fit --noise annotator --seeds 1000,1001 --work W
    python benchmarks/bench_noise.py fit-fusion --work W --seeds 1000,1001
    python benchmarks/bench_noise.py fit --noise annotator --seeds 0,1,2,3,4 --work W
    python benchmarks/bench_noise.py score --work W --seeds 0,1,2,3,4 [--out OUT.md]
    python benchmarks/bench_noise.py fit --folds 3 --noise annotator --seeds 0,1,2 --work W
    python benchmarks/bench_noise.py score --folds 3 --work W --seeds 0,1,2 [--out OUT.md]
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, N_LABELS

NOISES = ("annotator", "structural")
#: cleanlab multilabel aggregators compared (``aggregator_kwargs`` of get_label_quality_scores)
CLEANLAB_AGGREGATORS: dict[str, dict | None] = {
    "cleanlab default (EMA)": None,
    "cleanlab np.min": {"method": np.min},
    "cleanlab np.mean": {"method": np.mean},
    "cleanlab softmin T=0.1": {"method": "softmin", "temperature": 0.1},
    "cleanlab softmin T=0.2": {"method": "softmin", "temperature": 0.2},
    "cleanlab softmin T=0.5": {"method": "softmin", "temperature": 0.5},
}
#: shares of the structural generator's kinds
STRUCTURAL_KINDS = {"shifted_record": 0.5, "spurious_reason": 0.25, "dropped_action": 0.25}


# ----------------------------------------------------------------------------- metrics
def average_precision(score: np.ndarray, positive: np.ndarray) -> float:
    """AUPRC as average precision (ties broken by row order, as a stable ranking does)."""
    pos = np.asarray(positive, bool)
    if not pos.any():
        return float("nan")
    order = np.argsort(-np.asarray(score, np.float64), kind="stable")
    hits = pos[order]
    tp = np.cumsum(hits)
    prec = tp / np.arange(1, len(hits) + 1)
    return float(prec[hits].sum() / pos.sum())


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (ties count one half)."""
    from scipy.stats import rankdata

    pos = np.asarray(positive, bool)
    n1, n0 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(np.asarray(score, np.float64))
    return float((r[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def at_k(score: np.ndarray, positive: np.ndarray, k: int) -> tuple[float, float]:
    """(precision@k, recall@k)."""
    pos = np.asarray(positive, bool)
    if pos.sum() == 0 or k == 0:
        return float("nan"), float("nan")
    top = np.argsort(-np.asarray(score, np.float64), kind="stable")[:k]
    hit = float(pos[top].sum())
    return hit / k, hit / pos.sum()


def paired_bootstrap(pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], reps: int = 1000,
                     seed: int = 0, metric=None) -> tuple[float, float, float]:
    """Mean over seeds of metric(a) − metric(b), with a 95 % percentile interval from
    resampling images within each seed (the same resample for both methods).

    Args:
        pairs: per seed ``(a, b, truth)``: each method's per-image values and what they are
            scored against.
        metric: ``metric(values, truth) -> float`` (default :func:`average_precision`, AUPRC).
    """
    metric = metric or average_precision
    g = np.random.default_rng(seed)
    point = float(np.mean([metric(a, p) - metric(b, p) for a, b, p in pairs]))
    diffs = []
    for _ in range(reps):
        d = []
        for a, b, p in pairs:
            idx = g.integers(0, len(p), len(p))
            d.append(metric(a[idx], p[idx]) - metric(b[idx], p[idx]))
        diffs.append(np.nanmean(d))
    lo, hi = np.nanpercentile(diffs, [2.5, 97.5])
    return point, float(lo), float(hi)


# ----------------------------------------------------------------------------- noise
def plant_structural(synth: Path, rate: float, seed: int) -> dict:
    """Plant the structural generator's errors into the raw annotation files of ``synth``
    (before ``bddoia clean``, so every later step sees only the noisy labels).

    Returns ``{(split, file_name): {"kind", "labels", "clean", "noisy"}}``.
    """
    g = np.random.default_rng(10_000 + seed)
    codes = DEFAULT_LABEL_MAP.codes
    kinds = list(STRUCTURAL_KINDS)
    shares = np.array(list(STRUCTURAL_KINDS.values()))
    planted: dict = {}
    for split in ("train", "val", "test"):
        ap = synth / f"{split}_25k_images_actions.json"
        rp = synth / f"{split}_25k_images_reasons.json"
        acts_doc, reas_doc = json.loads(ap.read_text()), json.loads(rp.read_text())
        name_of = {im["id"]: im["file_name"] for im in acts_doc["images"]}
        reason_of = {r["file_name"]: r for r in reas_doc if isinstance(r, dict)}
        # category: the 4 actions, usually followed by the confuse flag (kept as it is)
        usable = [a for a in acts_doc["annotations"]
                  if len(a.get("category") or []) in (N_ACTIONS, N_ACTIONS + 1)
                  and all(v in (0, 1) for v in a["category"]) and a["id"] in name_of
                  and len((reason_of.get(name_of[a["id"]]) or {}).get("reason") or []) == 21]
        chosen = g.choice(len(usable), size=round(rate * len(usable)), replace=False)
        for i in chosen:
            ann = usable[int(i)]
            fname = name_of[ann["id"]]
            rrow = reason_of[fname]
            clean = list(ann["category"][:N_ACTIONS]) + list(rrow["reason"])
            kind = kinds[int(g.choice(len(kinds), p=shares))]
            if kind == "dropped_action" and sum(clean[:N_ACTIONS]) == 0:
                kind = "spurious_reason"
            noisy = list(clean)
            if kind == "shifted_record":
                for j in g.permutation(len(usable))[:50]:
                    o = usable[int(j)]
                    cand = (list(o["category"][:N_ACTIONS])
                            + list(reason_of[name_of[o["id"]]]["reason"]))
                    if cand != clean:
                        noisy = cand
                        break
            elif kind == "spurious_reason":
                off = [k for k in range(N_ACTIONS, N_LABELS) if clean[k] == 0]
                noisy[int(g.choice(off))] = 1
            else:
                on = [k for k in range(N_ACTIONS) if clean[k] == 1]
                noisy[int(g.choice(on))] = 0
            if noisy == clean:
                continue
            ann["category"] = noisy[:N_ACTIONS] + list(ann["category"][N_ACTIONS:])
            rrow["reason"] = noisy[N_ACTIONS:]
            planted[(split, fname)] = {
                "kind": kind, "clean": clean, "noisy": noisy,
                "labels": [codes[k] for k in range(N_LABELS) if clean[k] != noisy[k]]}
        ap.write_text(json.dumps(acts_doc))
        rp.write_text(json.dumps(reas_doc))
    return planted


def make_dataset(root: Path, seed: int, noise: str, n: int, rate: float,
                 amb_rate: float) -> tuple[Path, dict, set]:
    """The data of one seed; returns (splits dir, planted errors by (split, file), ambiguous)."""
    from bddoia_tools.clean import CleanConfig, clean
    from bddoia_tools.cli.demo import DemoConfig
    from bddoia_tools.splits import run_splits
    from bddoia_tools.synth import ambiguous_scenes, generate, load_truth

    size = DemoConfig(out=root).synth_size
    generate(root / "synth", n, seed=seed, size=size, workers=1, force=True,
             noise="annotator" if noise == "annotator" else "none",
             noise_rate=rate if noise == "annotator" else None, ambiguous_rate=amb_rate,
             show_progress=False)
    if noise == "annotator":
        planted = {(str(r.split), str(r.file_name)): {"kind": r.kind, "labels": list(r.labels),
                                                       "clean": r.clean, "noisy": r.noisy}
                   for r in load_truth(root / "synth").itertuples(index=False)}
    else:
        planted = plant_structural(root / "synth", rate, seed)
    clean(CleanConfig(root=root / "synth", expected_size=size, workers=1), root / "out",
          force=True)
    run_splits(root / "out", force=True)
    splits = root / "out" / "splits"
    amb = {(str(r.split), str(r.file_name)) for r in
           ambiguous_scenes(root / "synth").itertuples(index=False)}
    return splits, planted, amb


def fit_dataset(root: Path, splits: Path, seed: int, epochs: int | None) -> dict:
    """Train the demo's phase-1 model and collect evidence, features and dynamics."""
    from bddoia_tools.cli.demo import DemoConfig, phase1_config
    from bddoia_tools.pipelines import predict as P
    from bddoia_tools.pipelines import train as T
    from bddoia_tools.pipelines.audit.scorer import penultimate_features

    dcfg = DemoConfig(out=root, seed=seed, force=True,
                      **({} if epochs is None else {"epochs_phase1": epochs}))
    p = {"splits": splits, "synth": root / "synth", "phase1": root / "run"}
    t0 = time.perf_counter()
    summary = T.train(phase1_config(dcfg, p))
    seconds_train = time.perf_counter() - t0
    model, cfg = P.load_model(summary.best_checkpoint)
    out: dict = {"seconds_train": seconds_train, "val_metrics": summary.val}
    for split in ("train", "val"):
        with penultimate_features(model) as parts:
            pred = P.predict_loaded(model, cfg, splits, split,
                                    cache_dir=P.default_cache_dir(splits))
        out[split] = {"names": np.array(pred.file_name, dtype=object),
                      "y": pred.y.astype(np.int8), "alpha": pred.alpha, "beta": pred.beta,
                      "features": np.concatenate(parts).astype(np.float32)}
    out["dynamics"] = run_dynamics_of(Path(summary.out), out["train"]["names"])
    return out


def run_dynamics_of(run_dir: Path, names: np.ndarray) -> dict | None:
    """The run's per-epoch train evidence, rows in ``names`` order (None: the run has none)."""
    try:
        from bddoia_tools.pipelines.run_dynamics import load_run_dynamics
    except ImportError:
        return None
    dyn = load_run_dynamics(run_dir)
    if dyn is None:
        return None
    pos = {str(f): i for (s, f), i in zip(dyn.keys, range(len(dyn.keys)), strict=True)
           if s == "train"}
    rows = np.array([pos.get(str(f), -1) for f in names])
    a = np.full((dyn.alpha.shape[0], len(names), N_LABELS), np.nan, np.float32)
    b = np.full_like(a, np.nan)
    ok = rows >= 0
    a[:, ok], b[:, ok] = dyn.alpha[:, rows[ok]], dyn.beta[:, rows[ok]]
    return {"alpha": a, "beta": b}


def fit_main(args) -> None:
    work = Path(args.work)
    for noise in args.noise.split(","):
        for seed in [int(s) for s in args.seeds.split(",")]:
            dest = work / "fits" / f"{noise}-{seed}.pkl"
            if dest.is_file():
                print(f"{dest} exists, skipped", flush=True)
                continue
            t0 = time.perf_counter()
            root = work / f"{noise}-{seed}"
            splits, planted, amb = make_dataset(root, seed, noise, args.n, args.noise_rate,
                                                args.ambiguous_rate)
            t_data = time.perf_counter() - t0
            fit = fit_dataset(root, splits, seed, args.epochs)
            fit.update(noise=noise, seed=seed, planted=planted, ambiguous=amb,
                       seconds_data=t_data, manifest=str(root / "out" / "manifest.parquet"))
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_suffix(".tmp")
            tmp.write_bytes(pickle.dumps(fit))
            tmp.replace(dest)
            ntr = len(fit["train"]["names"])
            npl = int(truth_of(fit)["error"].sum())
            print(f"{noise} seed {seed}: {ntr} train images, {npl} with a planted error; data "
                  f"{t_data:.0f} s, train {fit['seconds_train']:.0f} s, val "
                  f"{json.dumps({k: round(v, 3) for k, v in fit['val_metrics'].items() if isinstance(v, float)})}",
                  flush=True)


# ----------------------------------------------------------------------------- fit --folds
def folds_path(work: Path, noise: str, seed: int, k: int) -> Path:
    """The pickle of one fit's out-of-fold evidence (``K`` folds), beside the fit's own."""
    return work / "fits" / f"{noise}-{seed}-folds{k}.pkl"


def oof_evidence(names: np.ndarray, label_scores, codes) -> dict:
    """The out-of-fold train evidence of an audit's ``label_scores``, rows in ``names`` order.

    Args:
        names: ``(N,)`` the fit's train file names.
        label_scores: the audit's ``label_scores`` rows (a DataFrame: split, file_name, label,
            alpha, beta, fold).
        codes: the label codes, in column order.

    Returns:
        ``{"alpha", "beta"}`` ``(N, 25)`` and ``"fold"`` ``(N,)`` int16.

    Raises:
        ValueError: a train image or label is missing, or a row has no fold (scored in-sample).
    """
    tr = label_scores[label_scores["split"] == "train"]
    col = {c: j for j, c in enumerate(codes)}
    pos = {str(f): i for i, f in enumerate(names)}
    n = len(names)
    alpha = np.full((n, len(codes)), np.nan)
    beta = np.full_like(alpha, np.nan)
    fold = np.full((n, len(codes)), -1, np.int64)
    i = np.array([pos.get(str(f), -1) for f in tr["file_name"]])
    j = np.array([col.get(str(c), -1) for c in tr["label"]])
    ok = (i >= 0) & (j >= 0)
    alpha[i[ok], j[ok]] = tr["alpha"].to_numpy(float)[ok]
    beta[i[ok], j[ok]] = tr["beta"].to_numpy(float)[ok]
    fold[i[ok], j[ok]] = tr["fold"].fillna(-1).to_numpy(np.int64)[ok]
    if not (np.isfinite(alpha).all() and np.isfinite(beta).all()):
        miss = int((~np.isfinite(alpha).all(axis=1)).sum())
        raise ValueError(f"the audit's label_scores lack {miss} of {n} train images (or labels)")
    if (fold < 0).any() or (fold != fold[:, :1]).any():
        raise ValueError("some train rows were scored in-sample or by two folds")
    return {"alpha": alpha, "beta": beta, "fold": fold[:, 0].astype(np.int16)}


def check_scored_out_of_fold(names: np.ndarray, fold: np.ndarray,
                             trained: dict[int, set[str]]) -> None:
    """Raise ``ValueError`` unless every row was scored by a fold model that never trained on it
    and every fold model trained on all rows of the other folds."""
    names = np.array([str(f) for f in names], dtype=object)
    fold = np.asarray(fold)
    for f in np.unique(fold):
        seen = trained.get(int(f))
        if seen is None:
            raise ValueError(f"fold {int(f)} scored rows but no training of it was recorded")
        leak = [x for x in names[fold == f] if x in seen]
        if leak:
            raise ValueError(f"fold {int(f)} model trained on {len(leak)} of the rows it "
                             f"scored (e.g. {leak[0]})")
        missing = [x for x in names[fold != f] if x not in seen]
        if missing:
            raise ValueError(f"fold {int(f)} model did not train on {len(missing)} rows of the "
                             f"other folds (e.g. {missing[0]})")


def fit_folds_dataset(fit: dict, root: Path, k: int) -> dict:
    """``bddoia audit --folds K`` on the fit's checkpoint (the library's run_audit with the CLI's
    fold trainer) and its out-of-fold train evidence, checked out of fold.

    The audit's fold path with a trainable backbone keeps only the fold models' Beta evidence of
    the held-out rows: no penultimate features (no neighbours' view) and no training dynamics,
    so this stores alpha/beta, the fold of each row, the files each fold model trained on, the
    audit's own review_score and estimate, and the wall time of each fold training.
    """
    import pandas as pd
    import pyarrow.parquet as pq

    from bddoia_tools.pipelines.audit import AuditConfig, run_audit
    from bddoia_tools.pipelines.train import fold_run

    trained: dict[int, set[str]] = {}
    seconds: dict[int, float] = {}

    def timed_fold_run(train_config: dict) -> str:
        f = int(Path(train_config["out"]).parent.name.split("-")[-1])  # .../fold-F/run
        t0 = time.perf_counter()
        best = fold_run(train_config)
        seconds[f] = time.perf_counter() - t0
        used = pq.read_table(Path(train_config["splits_dir"]) / "train.parquet",
                             columns=["file_name"]).column("file_name").to_pylist()
        trained[f] = {str(x) for x in used}
        return best

    out = root / f"audit-folds{k}"
    config = AuditConfig(checkpoint=root / "run" / "best.pt", splits_dir=root / "out" / "splits",
                         out=out, splits=("train", "val"), augment=False, folds=k, force=True)
    t0 = time.perf_counter()
    res = run_audit(config, say=lambda line: print(line, flush=True), train_run=timed_fold_run)
    seconds_audit = time.perf_counter() - t0
    ls = pd.concat([pd.read_parquet(f) for f in sorted((out / "label_scores").glob("*.parquet"))])
    names = fit["train"]["names"]
    ev = oof_evidence(names, ls, DEFAULT_LABEL_MAP.codes)
    check_scored_out_of_fold(names, ev["fold"], trained)
    img = pd.concat([pd.read_parquet(f) for f in sorted((out / "image_scores").glob("*.parquet"))])
    img = img[img["split"] == "train"].set_index("file_name")
    rw = pd.concat([pd.read_parquet(f) for f in sorted((out / "reweighting").glob("*.parquet"))])
    rw = rw.set_index("file_name")
    key = [str(f) for f in names]
    return {**ev, "names": names, "k": k, "trained": trained,
            "seconds_folds": [seconds[f] for f in sorted(seconds)],
            "seconds_audit": seconds_audit, "seconds_main": fit["seconds_train"],
            "audit_review_score": img.loc[key, "review_score"].to_numpy(float),
            "audit_flag": img.loc[key, "confident_disagreement"].to_numpy(bool),
            "audit_weight": rw.loc[key, "weight"].to_numpy(float),
            "audit_estimate": dict(res.estimated_label_errors),
            "notices": list(res.notices)}


def retime_main_run(root: Path) -> float:
    """Seconds of the main run's training repeated now (its checkpoint's own recipe, into a
    scratch run folder that is removed), so that the fold trainings' cost is compared with a
    main run under the same load."""
    import shutil

    from bddoia_tools.atomic import new_temp_dir
    from bddoia_tools.model.checkpoint import load_checkpoint
    from bddoia_tools.pipelines.train import fold_run

    tc = dict(load_checkpoint(root / "run" / "best.pt")["train_config"])
    scratch = new_temp_dir(root / "run-retime")  # made here, so removing it removes only this
    try:
        tc.update(out=str(scratch / "run"), force=True, resume=False)
        t0 = time.perf_counter()
        fold_run(tc)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _write_pickle(dest: Path, obj: dict) -> None:
    tmp = dest.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(obj))
    tmp.replace(dest)


def fit_folds_main(args) -> None:
    """``fit --folds K``: the out-of-fold evidence of every existing fit (skips existing); with
    ``--retime-main``, the main run's training repeated beside the fold trainings (right after
    them, or later for a fit that has them), for their cost under the same load."""
    work = Path(args.work)
    for noise in args.noise.split(","):
        for seed in [int(s) for s in args.seeds.split(",")]:
            dest = folds_path(work, noise, seed, args.folds)
            src = work / "fits" / f"{noise}-{seed}.pkl"
            if dest.is_file() and args.retime_main:
                oof = pickle.loads(dest.read_bytes())
                if "seconds_main_rerun" not in oof:
                    oof["seconds_main_rerun"] = retime_main_run(work / f"{noise}-{seed}")
                    _write_pickle(dest, oof)
                print(f"{noise} seed {seed}: the main run's training again "
                      f"{oof['seconds_main_rerun']:.0f} s (first {oof['seconds_main']:.0f} s); the "
                      f"fold trainings {sum(oof['seconds_folds']):.0f} s", flush=True)
                continue
            if dest.is_file():
                print(f"{dest} exists, skipped", flush=True)
                continue
            if not src.is_file():
                print(f"{src} missing: run `fit` for {noise} seed {seed} first", flush=True)
                continue
            fit = pickle.loads(src.read_bytes())
            oof = fit_folds_dataset(fit, work / f"{noise}-{seed}", args.folds)
            oof.update(noise=noise, seed=seed)
            if args.retime_main:  # right after the fold trainings, under the same load
                oof["seconds_main_rerun"] = retime_main_run(work / f"{noise}-{seed}")
            _write_pickle(dest, oof)
            sf = oof["seconds_folds"]
            print(f"{noise} seed {seed} --folds {args.folds}: fold trainings "
                  + ", ".join(f"{s:.0f}" for s in sf) + f" s (sum {sum(sf):.0f} s = "
                  f"{sum(sf) / oof['seconds_main']:.2f}x the main run's {oof['seconds_main']:.0f}"
                  f" s); whole audit {oof['seconds_audit']:.0f} s; estimate "
                  f"{oof['audit_estimate']}", flush=True)


# ----------------------------------------------------------------------------- evidence
def load_fits(work: Path, noise: str, seeds: list[int]) -> list[dict]:
    out = []
    for seed in seeds:
        f = work / "fits" / f"{noise}-{seed}.pkl"
        if f.is_file():
            out.append(pickle.loads(f.read_bytes()))
    return out


def scored_splits(fit: dict) -> dict:
    """The fit's train and val as the audit's ScoredSplits (features, main-run dynamics)."""
    from dataclasses import replace

    from bddoia_tools.pipelines.audit.scores import score_split
    from bddoia_tools.pipelines.dynamics import training_dynamics

    out = {}
    for split in ("train", "val"):
        d = fit[split]
        s = score_split(split, d["names"], d["y"], d["alpha"], d["beta"])
        s = replace(s, features=d["features"])
        if split == "train" and fit.get("dynamics") is not None:
            dyn = fit["dynamics"]
            s = replace(s, dynamics=training_dynamics(dyn["alpha"], dyn["beta"], d["y"]))
        out[split] = s
    return out


def audit_of(fit: dict, *, with_dynamics: bool = True) -> dict:
    """Everything the default audit computes on the fit's train and val (library code only)."""
    from dataclasses import replace

    import pandas as pd

    from bddoia_tools.pipelines.audit import (
        audit_scored,
        duplicate_conflicts,
        fuse,
        split_evidence,
    )
    from bddoia_tools.rules import as_rules, learn_rules

    codes = DEFAULT_LABEL_MAP.codes
    sc = scored_splits(fit)
    if not with_dynamics:
        sc["train"] = replace(sc["train"], dynamics=None)
    tr = sc["train"]
    rules = as_rules(learn_rules(tr.y[:, :N_ACTIONS], tr.y[:, N_ACTIONS:], p=tr.scores.p), codes)
    plain = as_rules(learn_rules(tr.y[:, :N_ACTIONS], tr.y[:, N_ACTIONS:]), codes)
    manifest = pd.read_parquet(fit["manifest"], columns=["split", "file_name", "dup_group",
                                                         "keep", "actions", "reasons"])
    conflicts = duplicate_conflicts(manifest, codes)
    ev = {k: split_evidence(s, tr, label_map=DEFAULT_LABEL_MAP, conflicts=conflicts,
                            consistency_rules=rules) for k, s in sc.items()}
    tables = audit_scored(sc, conflicts=conflicts, consistency_rules=rules)
    return {"scored": sc, "rules": rules, "plain_rules": plain, "evidence": ev,
            "fused": {k: fuse(e) for k, e in ev.items()}, "tables": tables}


def truth_of(fit: dict, split: str = "train") -> dict:
    """Planted-error and ambiguous-scene masks over a split's rows, and each error's kind."""
    names, y = fit[split]["names"], fit[split]["y"]
    err = np.zeros(len(names), bool)
    kind = np.full(len(names), "", dtype=object)
    # by file name: `bddoia splits` re-splits, and file names are unique over the released splits
    planted = {f: r for (_s, f), r in fit["planted"].items()}
    ambiguous = {f for _s, f in fit["ambiguous"]}
    for i, f in enumerate(names):
        r = planted.get(str(f))
        if r is None or (r["noisy"] is not None and list(r["noisy"]) != [int(v) for v in y[i]]):
            continue  # the kept record does not carry the planted labels
        err[i], kind[i] = True, r["kind"]
    amb = np.array([str(f) in ambiguous for f in names])
    return {"error": err, "kind": kind, "ambiguous": amb}


def cleanlab_scores(y: np.ndarray, p: np.ndarray, aggregator: dict | None) -> np.ndarray:
    """cleanlab multilabel label-quality ranking, as an error score (1 − quality)."""
    from cleanlab.multilabel_classification import rank as cl_rank

    labels = [list(np.nonzero(r)[0]) for r in y]
    p = np.clip(p, 1e-6, 1 - 1e-6)
    kw = {} if aggregator is None else {"aggregator_kwargs": aggregator}
    return 1.0 - cl_rank.get_label_quality_scores(labels, p, **kw)


# ----------------------------------------------------------------------------- fit-fusion
def fusion_design(ev, names: list[str]) -> np.ndarray:
    from bddoia_tools.pipelines.audit.fusion import design

    return design(ev, names)


def fit_fusion_main(args) -> None:
    """Fit the shipped logistic coefficients on the tuning seeds (prints FusionModel lines)."""
    from sklearn.linear_model import LogisticRegression

    from bddoia_tools.pipelines.audit.fusion import FUSION_MODELS

    seeds = [int(s) for s in args.seeds.split(",")]
    fits = [f for nz in args.noise.split(",") for f in load_fits(Path(args.work), nz, seeds)]
    print(f"fit-fusion on {len(fits)} tuning fits: "
          + ", ".join(f"{f['noise']} {f['seed']}" for f in fits))
    audits = [(f, audit_of(f)) for f in fits]
    for m in FUSION_MODELS:
        names = [n for n in ("label_quality", "neighbours", "rule_violation",
                             "duplicate_conflict", "dynamics") if n in m.weights]
        xs, ys = [], []
        for f, a in audits:
            ev = a["evidence"]["train"]
            if any(ev.column(n) is None for n in names):
                continue
            xs.append(fusion_design(ev, names))
            ys.append(truth_of(f)["error"])
        if not xs:
            print(f"no tuning fit has {names}")
            continue
        x, y = np.concatenate(xs), np.concatenate(ys)
        ok = np.isfinite(x).all(axis=1)
        lr = LogisticRegression(C=1.0, max_iter=2000).fit(x[ok], y[ok])
        w = ", ".join(f'"{n}": {c:.3f}' for n, c in zip(names, lr.coef_[0], strict=True))
        print(f"    FusionModel({lr.intercept_[0]:.3f}, {{{w}}}),  # {int(ok.sum())} images, "
              f"{int(y[ok].sum())} planted")
    for f, a in audits:
        est = a["tables"].estimated_label_errors
        print(f"{f['noise']} {f['seed']}: estimated {est}, planted train "
              f"{int(truth_of(f)['error'].sum())}, val {int(truth_of(f, 'val')['error'].sum())}; "
              f"rules learned with p {len(a['rules'])}, plain {len(a['plain_rules'])}")


# ----------------------------------------------------------------------------- score
def method_scores(fit: dict, a: dict, seed: int) -> dict[str, np.ndarray]:
    tr = a["scored"]["train"]
    ev = a["evidence"]["train"]
    p = tr.scores.p
    out = {"ours: fused review_score": a["fused"]["train"].score,
           "ours: label_quality alone": ev.label_quality}
    if ev.neighbours is not None:
        out["ours: neighbours alone"] = ev.neighbours
    if ev.dynamics is not None:
        out["ours: dynamics (1 - confidence) alone"] = np.nan_to_num(ev.dynamics)
    for name, agg in CLEANLAB_AGGREGATORS.items():
        out[name] = cleanlab_scores(tr.y, p, agg)
    out["random"] = np.random.default_rng(seed).random(tr.n)
    return out


def seed_facts(f: dict, a: dict, t: dict) -> dict:
    """One seed's estimate, rules, flags, RW weights and kind-separation AUROCs."""
    from bddoia_tools.rules import learn_rules

    pos = t["error"]
    k = int(pos.sum())
    clean_y = f["train"]["y"].copy()  # the train labels without the planted errors
    planted = {fn: r for (_s, fn), r in f["planted"].items()}
    for i in np.nonzero(pos)[0]:
        clean_y[i] = planted[str(f["train"]["names"][i])]["clean"]
    rules_clean = len(learn_rules(clean_y[:, :N_ACTIONS], clean_y[:, N_ACTIONS:]))
    p_train = a["scored"]["train"].scores.p
    # how well the evidence predicts the train images' true labels (the fold models' held-out p
    # out of fold): mean AUROC over the labels that have both values
    label_auc = [auroc(p_train[:, j], clean_y[:, j] == 1) for j in range(N_LABELS)
                 if 0 < clean_y[:, j].sum() < len(clean_y)]
    tables = a["tables"]
    est = tables.estimated_label_errors
    tv = truth_of(f, "val")
    rw = tables.reweighting.to_pandas()
    w = rw["weight"].to_numpy(float)
    img = tables.image_scores.to_pandas()
    itr = img[img["split"] == "train"]
    amb_score = a["scored"]["train"].scores.expected_entropy[:, :N_ACTIONS].max(axis=1)
    if a["scored"]["train"].dyn_expected_entropy is not None:
        dyn_eh = a["scored"]["train"].dyn_expected_entropy[:, :N_ACTIONS]
        amb_score = np.where(np.isfinite(dyn_eh).all(axis=1), dyn_eh.max(axis=1),
                             amb_score)
    both = pos | t["ambiguous"]
    return {
        "seed": f["seed"], "n_train": len(pos), "planted": k,
        "estimate_train": est.get("train"), "planted_val": int(tv["error"].sum()),
        "estimate_val": est.get("val"),
        "rules_clean": rules_clean, "rules_with_p": len(a["rules"]),
        "rules_plain": len(a["plain_rules"]),
        "rule_rows": int(a["evidence"]["train"].rule_violation.sum()),
        "rule_rows_planted": int((a["evidence"]["train"].rule_violation & pos).sum()),
        "dup_rows": int(a["evidence"]["train"].duplicate_conflict.sum()),
        "dup_rows_planted": int((a["evidence"]["train"].duplicate_conflict & pos).sum()),
        "flagged": int(itr["confident_disagreement"].sum()),
        "flagged_planted": int((itr["confident_disagreement"].to_numpy() & pos).sum()),
        "weight_planted": float(w[pos].mean()), "weight_clean": float(w[~pos].mean()),
        "auroc_ambiguous": auroc(amb_score[both], t["ambiguous"][both]),
        "auroc_mislabeled": auroc(a["fused"]["train"].score[both], pos[both]),
        "n_ambiguous": int(t["ambiguous"].sum()),
        "dynamics": a["evidence"]["train"].dynamics is not None,
        "train_auc_clean": float(np.mean(label_auc)) if label_auc else float("nan"),
        "val_auc": f["val_metrics"].get("val_auc"),
        "val_action_F1all": f["val_metrics"].get("val_action_F1all"),
    }


def evaluate(fits: list[dict], audits: list[dict], boot: int,
             extra_methods: list[dict[str, np.ndarray]] | None = None) -> dict:
    """Every method's AUPRC, precision@k, recall@k (overall and per noise kind) on each fit, the
    best cleanlab aggregator (highest mean AUPRC over the fits), paired bootstrap intervals of
    ours against it, and each seed's facts (:func:`seed_facts`).

    Args:
        fits, audits: one :func:`audit_of` per fit.
        boot: bootstrap resamples.
        extra_methods: per fit, more scores to rank by (named ``ours: ...`` to be bootstrapped).
    """
    per: dict[str, list] = {}
    scores_by: dict[str, list] = {}
    extra: list[dict] = []
    for i, (f, a) in enumerate(zip(fits, audits, strict=True)):
        t = truth_of(f)
        pos = t["error"]
        k = int(pos.sum())
        ms = method_scores(f, a, f["seed"])
        if extra_methods is not None:
            ms.update(extra_methods[i])
        for name, sc in ms.items():
            pk, rk = at_k(sc, pos, k)
            kinds = {kd: at_k(sc, pos & (t["kind"] == kd), k)[1]
                     for kd in sorted(set(t["kind"][pos]))}
            per.setdefault(name, []).append((average_precision(sc, pos), pk, rk, kinds))
            scores_by.setdefault(name, []).append((sc, pos))
        extra.append(seed_facts(f, a, t))
    cl = [m for m in per if m.startswith("cleanlab")]
    best_cl = max(cl, key=lambda m: np.mean([v[0] for v in per[m]]))
    boots = {ours: paired_bootstrap(pairs_of(scores_by, ours, best_cl), boot)
             for ours in per if ours.startswith("ours")}
    return {"per": per, "scores_by": scores_by, "best_cleanlab": best_cl, "boot": boots,
            "extra": extra}


def pairs_of(scores_by: dict, a: str, b: str, scores_b: dict | None = None) -> list:
    """``(score a, score b, planted)`` per fit, for :func:`paired_bootstrap`; method ``b`` from
    ``scores_b`` when given (another setting over the same rows)."""
    other = scores_by if scores_b is None else scores_b
    out = []
    for (sa, pa), (sb, pb) in zip(scores_by[a], other[b], strict=True):
        if not np.array_equal(pa, pb):
            raise ValueError("paired methods must rank the same rows with the same truth")
        out.append((sa, sb, pa))
    return out


def report_tables(r: dict, say) -> None:
    """The method table, recall per noise kind, per-seed facts and the estimate's error."""
    per, best_cl, boots, extra = r["per"], r["best_cleanlab"], r["boot"], r["extra"]
    say("| method | AUPRC | precision@k | recall@k | Δ AUPRC vs best cleanlab [95 % paired "
        "bootstrap] |")
    say("|---|---|---|---|---|")
    for m in sorted(per, key=lambda m: -np.mean([v[0] for v in per[m]])):
        v = np.array([x[:3] for x in per[m]], dtype=float)
        sd = v.std(axis=0, ddof=1) if len(v) > 1 else np.zeros(3)
        b = boots.get(m)
        bt = f"{b[0]:+.3f} [{b[1]:+.3f}, {b[2]:+.3f}]" if b else \
            ("(best cleanlab)" if m == best_cl else "")
        say(f"| {m} | {v[:, 0].mean():.3f} ± {sd[0]:.3f} | {v[:, 1].mean():.3f} ± "
            f"{sd[1]:.3f} | {v[:, 2].mean():.3f} | {bt} |")
    kinds = sorted({kd for x in per["ours: fused review_score"] for kd in x[3]})
    say("\nrecall@k per noise kind (k = planted images; mean over seeds):\n")
    say("| method | " + " | ".join(kinds) + " |")
    say("|---|" + "---|" * len(kinds))
    for m in ("ours: fused review_score", best_cl, "random"):
        say(f"| {m} | " + " | ".join(
            f"{np.nanmean([x[3].get(kd, np.nan) for x in per[m]]):.3f}" for kd in kinds)
            + " |")
    say("\nper seed:\n")
    keys = list(extra[0])
    say("| " + " | ".join(keys) + " |")
    say("|" + "---|" * len(keys))
    for e in extra:
        say("| " + " | ".join(f"{v:.3f}" if isinstance(v, float) else str(v)
                              for v in e.values()) + " |")
    est_err = [(e["estimate_train"] - e["planted"]) / e["planted"] for e in extra]
    say(f"\nestimate error on train (estimate − planted)/planted: mean "
        f"{np.mean(est_err):+.3f}, per seed " + ", ".join(f"{v:+.3f}" for v in est_err))
    flagged = sum(e["flagged"] for e in extra)
    hit = sum(e["flagged_planted"] for e in extra)
    planted = sum(e["planted"] for e in extra)
    say(f"flag `likely_mislabeled` over the seeds: precision {hit / max(flagged, 1):.3f} "
        f"({hit} of {flagged}), recall {hit / max(planted, 1):.3f}; mean RW weight of planted "
        f"errors {np.mean([e['weight_planted'] for e in extra]):.3f}, of clean rows "
        f"{np.mean([e['weight_clean'] for e in extra]):.3f}")


# ----------------------------------------------------------------------------- score --folds
#: the out-of-fold fused score with the main run's neighbours' view and dynamics kept (a
#: diagnostic of what the audit's fold path leaves out, not what ``bddoia audit --folds`` does)
HYBRID = "ours: fused, out-of-fold p + main-run neighbours and dynamics"
#: the review_score that ``bddoia audit --folds K`` itself wrote (its rules also include the
#: clean report's)
WRITTEN = "ours: review_score as written by the audit"


def oof_fit(fit: dict, oof: dict, *, main_run_views: bool = False) -> dict:
    """The fit with its train evidence replaced by the out-of-fold evidence.

    As the audit's fold path holds it (default): the fold models' Beta evidence only, without
    penultimate features or training dynamics; with ``main_run_views`` the main run's features
    and dynamics stay beside the out-of-fold evidence.

    Raises:
        ValueError: the out-of-fold rows are not the fit's train rows.
    """
    if [str(f) for f in oof["names"]] != [str(f) for f in fit["train"]["names"]]:
        raise ValueError(f"{fit['noise']} seed {fit['seed']}: out-of-fold rows differ from the "
                         "fit's train rows")
    train = {**fit["train"], "alpha": oof["alpha"], "beta": oof["beta"]}
    out = {**fit, "train": train}
    if not main_run_views:
        train["features"] = None
        out["dynamics"] = None
    return out


def load_folds(work: Path, noise: str, seeds: list[int], k: int) -> dict[int, dict]:
    """The out-of-fold pickles of ``fit --folds K`` that exist, by seed."""
    out = {}
    for seed in seeds:
        f = folds_path(work, noise, seed, k)
        if f.is_file():
            out[seed] = pickle.loads(f.read_bytes())
    return out


def _ci(b: tuple[float, float, float]) -> str:
    return f"{b[0]:+.3f} [{b[1]:+.3f}, {b[2]:+.3f}]"


def compare_settings(ins: dict, oof: dict, boot: int, say) -> dict:
    """In-sample against out-of-fold for the fused score and cleanlab's best aggregator (each
    setting's own best), paired over the same rows; returns the intervals."""
    fused = "ours: fused review_score"
    cl_in, cl_oof = ins["best_cleanlab"], oof["best_cleanlab"]
    pairs = {
        "fused: out of fold − in-sample": pairs_of(oof["scores_by"], fused, fused,
                                                   ins["scores_by"]),
        "best cleanlab: out of fold − in-sample": pairs_of(oof["scores_by"], cl_oof, cl_in,
                                                           ins["scores_by"]),
        "fused out of fold − best cleanlab out of fold": pairs_of(oof["scores_by"], fused,
                                                                 cl_oof),
        "fused in-sample (the default audit) − best cleanlab out of fold (cleanlab's "
        "documented configuration)": pairs_of(ins["scores_by"], fused, cl_oof,
                                              oof["scores_by"]),
        "fused in-sample − best cleanlab in-sample": pairs_of(ins["scores_by"], fused, cl_in),
    }
    res = {name: paired_bootstrap(p, boot) for name, p in pairs.items()}

    def row(r: dict, m: str) -> str:
        v = np.array([x[:2] for x in r["per"][m]], float)
        return f"{v[:, 0].mean():.3f} ± {v[:, 0].std(ddof=1) if len(v) > 1 else 0:.3f} | " \
               f"{v[:, 1].mean():.3f}"

    say("| method | in-sample AUPRC | in-sample precision@k | out-of-fold AUPRC | "
        "out-of-fold precision@k |")
    say("|---|---|---|---|---|")
    say(f"| fused review_score | {row(ins, fused)} | {row(oof, fused)} |")
    say(f"| best cleanlab (in-sample: {cl_in}; out of fold: {cl_oof}) | {row(ins, cl_in)} "
        f"| {row(oof, cl_oof)} |")
    say("\n| paired difference | Δ AUPRC [95 % paired bootstrap] |")
    say("|---|---|")
    for name, b in res.items():
        say(f"| {name} | {_ci(b)} |")
    return res


def cost_line(folds: list[dict]) -> str:
    """The K fold trainings' wall time against the main run's training, per seed and mean."""
    ratio = [sum(o["seconds_folds"]) / o["seconds_main"] for o in folds]
    line = ("wall time of the K fold trainings / the main run's training: mean "
            f"{np.mean(ratio):.2f}x, per seed " + ", ".join(
                f"{sum(o['seconds_folds']):.0f}/{o['seconds_main']:.0f} s" for o in folds)
            + "; the whole `audit --folds` per seed " + ", ".join(
                f"{o['seconds_audit']:.0f} s" for o in folds))
    again = [o for o in folds if "seconds_main_rerun" in o]
    if again:
        line += ("; against the main run's training repeated beside them (`--retime-main`): "
                 f"mean {np.mean([sum(o['seconds_folds']) / o['seconds_main_rerun'] for o in again]):.2f}x, "
                 + ", ".join(f"{sum(o['seconds_folds']):.0f}/{o['seconds_main_rerun']:.0f} s"
                             for o in again))
    return line


def score_main(args) -> dict:
    seeds = [int(s) for s in args.seeds.split(",")]
    work = Path(args.work)
    k = getattr(args, "folds", 0) or 0
    res: dict = {"seeds": seeds, "noises": {}}
    lines: list[str] = []

    def say(line: str = "") -> None:
        print(line, flush=True)
        lines.append(line)

    for noise in args.noise.split(","):
        fits = load_fits(work, noise, seeds)
        folds = load_folds(work, noise, [f["seed"] for f in fits], k) if k else {}
        if k:  # the same seeds in both settings
            fits = [f for f in fits if f["seed"] in folds]
        if not fits:
            continue
        audits = [audit_of(f) for f in fits]
        r = evaluate(fits, audits, args.boot)
        res["noises"][noise] = r
        say(f"\n### {noise} noise, in-sample: seeds {[f['seed'] for f in fits]} (mean ± sd over "
            "seeds)\n")
        report_tables(r, say)
        if not k:
            continue
        oofs = [folds[f["seed"]] for f in fits]
        o_fits = [oof_fit(f, o) for f, o in zip(fits, oofs, strict=True)]
        o_audits = [audit_of(f) for f in o_fits]
        extra = [{HYBRID: audit_of(oof_fit(f, o, main_run_views=True))["fused"]["train"].score,
                  WRITTEN: o["audit_review_score"]} for f, o in zip(fits, oofs, strict=True)]
        ro = evaluate(o_fits, o_audits, args.boot, extra)
        say(f"\n### {noise} noise, out of fold (`--folds {k}`): seeds "
            f"{[f['seed'] for f in fits]} (mean ± sd over seeds)\n")
        report_tables(ro, say)
        gap = [float(np.max(np.abs(a["fused"]["train"].score - o["audit_review_score"])))
               for a, o in zip(o_audits, oofs, strict=True)]
        say("\nthe benchmark's out-of-fold fused score against the audit's written "
            "review_score: max |difference| per seed " + ", ".join(f"{g:.3g}" for g in gap))
        say("audit --folds estimate (train) per seed: " + ", ".join(
            f"{o['audit_estimate'].get('train')} (planted {e['planted']})"
            for o, e in zip(oofs, ro["extra"], strict=True)))
        say(f"\n### {noise} noise: in-sample against out of fold (`--folds {k}`)\n")
        ro["compare"] = compare_settings(r, ro, args.boot, say)
        say("\n" + cost_line(oofs))
        res["noises"][noise] = {"in_sample": r, "out_of_fold": ro}
    if args.out:
        tmp = Path(args.out).with_suffix(".tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(args.out)
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="stage", required=True)
    f = sub.add_parser("fit", help="make the datasets and train (one pickle per dataset)")
    f.add_argument("--noise", default=",".join(NOISES))
    f.add_argument("--seeds", required=True, help="comma-separated seeds")
    f.add_argument("--n", type=int, default=2000)
    f.add_argument("--epochs", type=int, default=None, help="default: the demo's")
    f.add_argument("--noise-rate", type=float, default=0.08)
    f.add_argument("--ambiguous-rate", type=float, default=0.03)
    f.add_argument("--work", required=True)
    f.add_argument("--folds", type=int, default=0,
                   help="K: run `bddoia audit --folds K` on each existing fit and store its "
                        "out-of-fold evidence (one pickle per fit)")
    f.add_argument("--retime-main", action="store_true",
                   help="with --folds, for fits that have it: train the main run's recipe again "
                        "now, for the fold trainings' cost under the same load")
    ff = sub.add_parser("fit-fusion", help="fit the shipped fusion coefficients (tuning seeds)")
    ff.add_argument("--noise", default="annotator")
    ff.add_argument("--seeds", required=True)
    ff.add_argument("--work", required=True)
    sc = sub.add_parser("score", help="score the reported seeds")
    sc.add_argument("--noise", default=",".join(NOISES))
    sc.add_argument("--seeds", required=True)
    sc.add_argument("--work", required=True)
    sc.add_argument("--boot", type=int, default=1000)
    sc.add_argument("--out", default=None, help="also write the tables (markdown) here")
    sc.add_argument("--folds", type=int, default=0,
                    help="K: also score the out-of-fold evidence of `fit --folds K`, side by "
                         "side with in-sample")
    args = ap.parse_args(argv)
    print("command: python benchmarks/bench_noise.py " + " ".join(argv or sys.argv[1:]),
          flush=True)
    if args.stage == "fit" and args.folds:
        fit_folds_main(args)
    elif args.stage == "fit":
        fit_main(args)
    elif args.stage == "fit-fusion":
        fit_fusion_main(args)
    else:
        score_main(args)


if __name__ == "__main__":
    main()
