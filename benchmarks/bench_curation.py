"""What does a curator gain by fixing the images a ranking puts first?

For each dataset of ``benchmarks/bench_noise.py fit`` (a noise generator and a seed; its
12-epoch trainable phase-1 model gives the rankings) and each ranking of the kept train
images -- the audit's fused ``review_score``, cleanlab's best multilabel aggregator (chosen by
detection AUPRC on the tuning seed, never on a reported one) and a seeded random order -- a
truthful simulated reviewer looks at the top k (a share of train) and, for every looked-at
image whose labels differ from the planted truth, writes a correction with the true labels.
The corrections go through ``bddoia apply`` (:func:`bddoia_tools.apply.apply_corrections`)
into a corrected copy of the released-format dataset, then ``bddoia clean`` (it must keep
exactly the images the uncorrected run kept: :func:`check_membership`) and ``bddoia splits``.
``splits --mode resplit`` stratifies on the labels, so on corrected labels it moves images
between splits (how many is recorded); the arms therefore keep the uncorrected run's
assignment with the corrected copy's labels (:func:`matched_splits`), and every arm trains,
validates and tests on the same images. The model then retrains from the seed's phase-1
checkpoint with the same seed, schedule and data order in every arm (:func:`retrain_config`:
the demo's phase-2 schedule as a plain fine-tune),
and is scored on test against the clean (planted-truth) labels. Two bounds per seed: ``none``
(no fixes, the corrections file is empty) and ``oracle`` (every planted train error fixed).

One JSON line per finished training goes to ``WORK/results.jsonl`` (``--reuse`` skips those),
the test probabilities to ``WORK/<noise>-<seed>/<arm>/test_p.npy``; the table (per arm mean ±
sd over seeds; paired differences with a 95 % bootstrap interval over test images resampled
within seed, the same resample for both arms, pooled over seeds) is printed at the end.

Run (``--fits`` is ``bench_noise.py fit``'s work folder; it is only read):

    python benchmarks/bench_curation.py --fits /tmp/bn30 --work /tmp/bc30 --seeds 0,1,2 \
        --noise annotator [--shares 0.02,0.05,0.1] [--reuse] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_noise import (
    CLEANLAB_AGGREGATORS,
    NOISES,
    audit_of,
    average_precision,
    cleanlab_scores,
    load_fits,
    paired_bootstrap,
    truth_of,
)

from bddoia_tools.errors import BddoiaError
from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS
from bddoia_tools.schema import SPLITS

#: The rankings a reviewer works down (the bounds ``none`` and ``oracle`` need none).
RANKINGS = ("fused", "cleanlab_best", "random")
NONE, ORACLE = "none", "oracle"
DEFAULT_SHARES = (0.02, 0.05, 0.10)
TUNING_SEED = 1000
RESULTS_FILE = "results.jsonl"
CORRECTION_COLUMNS = ("split", "file_name", "label", "value")


class MembershipError(BddoiaError):
    """The corrected copy's splits hold other images than the uncorrected run's."""


# ----------------------------------------------------------------------------- pure parts
def top_k(score: np.ndarray, share: float) -> np.ndarray:
    """Row indices of the ``round(share * n)`` highest scores (ties in row order)."""
    score = np.asarray(score, np.float64)
    k = round(share * len(score))
    return np.argsort(-score, kind="stable")[:k]


def true_labels(names: np.ndarray, y: np.ndarray, planted: dict) -> np.ndarray:
    """(N, 25) planted-truth labels of rows ``names``: a planted error's clean labels, else the
    labels the row carries. ``planted`` maps ``(released split, file_name)`` to a record with
    ``clean``; file names are unique over the released splits, so it is matched by name."""
    clean = {str(f): r["clean"] for (_s, f), r in planted.items()}
    out = np.asarray(y, np.int8).copy()
    for i, f in enumerate(names):
        c = clean.get(str(f))
        if c is not None:
            out[i] = np.asarray(c, np.int8)
    return out


def reviewer_corrections(looked: np.ndarray, names: np.ndarray, released: np.ndarray,
                         y: np.ndarray, truth: np.ndarray) -> list[dict]:
    """What a truthful reviewer writes after looking at rows ``looked``: for every looked-at
    image whose labels differ from ``truth``, one ``set`` row per label that differs, with the
    true value (an image that is right changes nothing). Rows follow ``apply``'s table format
    (``split`` is the record's released split)."""
    codes = DEFAULT_LABEL_MAP.codes
    rows = []
    for i in np.asarray(looked, np.int64):
        for j in np.nonzero(np.asarray(y[i]) != np.asarray(truth[i]))[0]:
            rows.append({"split": str(released[i]), "file_name": str(names[i]),
                         "label": codes[int(j)], "value": int(truth[i, j])})
    return rows


def check_membership(before: dict[str, set[str]], after: dict[str, set[str]]) -> None:
    """Raise :class:`MembershipError` unless every split holds the same file names."""
    bad = []
    for s in sorted(set(before) | set(after)):
        b, a = before.get(s, set()), after.get(s, set())
        if a != b:
            bad.append(f"{s}: {len(b - a)} images left, {len(a - b)} arrived "
                       f"(e.g. {sorted(b ^ a)[:3]})")
    if bad:
        raise MembershipError("the corrected copy's splits differ from the uncorrected run's: "
                              + "; ".join(bad) + ". The arms would not train on the same images")


def action_f1all(y: np.ndarray, p: np.ndarray) -> float:
    """The paper's action F1all (sample-averaged F1 of the 4 actions at p > 0.5)."""
    from bddoia_tools.pipelines.metrics import decide, samples_prf

    return samples_prf(y[:, :N_ACTIONS], decide(p[:, :N_ACTIONS]))[2]


def mean_label_f1(y: np.ndarray, p: np.ndarray) -> float:
    """The mean over the 25 labels of the per-label F1 at p > 0.5."""
    from bddoia_tools.pipelines.metrics import decide, f1_per_label

    return float(f1_per_label(y, decide(p)).mean())


def mean_label_auroc(y: np.ndarray, p: np.ndarray) -> float:
    """The mean over the labels of the per-label AUROC of p (labels with one class in ``y``
    left out)."""
    from bddoia_tools.pipelines.metrics import roc_auc

    return float(np.nanmean([roc_auc(y[:, j], p[:, j]) for j in range(y.shape[1])]))


#: The test metrics reported, each ``(y, p) -> float``.
METRICS = {"action_F1all": action_f1all, "mean_label_F1": mean_label_f1,
           "mean_label_AUROC": mean_label_auroc}


def test_metrics(y: np.ndarray, p: np.ndarray) -> dict[str, float]:
    """Every metric of :data:`METRICS` on one test split."""
    return {name: float(fn(np.asarray(y), np.asarray(p))) for name, fn in METRICS.items()}


def paired_diff(pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], metric: str,
                reps: int = 1000, seed: int = 0) -> tuple[float, float, float]:
    """Mean over seeds of metric(a) − metric(b) with a 95 % percentile interval: per replicate,
    the test images of each seed are resampled (the same rows for both arms) and the
    per-seed differences averaged. ``pairs``: per seed ``(y, p_a, p_b)``."""
    fn = METRICS[metric]
    return paired_bootstrap([(pa, pb, y) for y, pa, pb in pairs], reps, seed,
                            metric=lambda p, y: fn(y, p))


# ----------------------------------------------------------------------------- one seed's data
@dataclass(frozen=True)
class SeedData:
    """What the arms of one (noise, seed) share."""

    noise: str
    seed: int
    root: Path  # bench_noise's dataset folder: synth/, out/, run/
    names: np.ndarray  # (N,) kept train file names, in the fit's row order
    released: np.ndarray  # (N,) their released split (what ``apply`` addresses)
    y: np.ndarray  # (N, 25) the train labels the model saw
    truth: np.ndarray  # (N, 25) the planted-truth train labels
    rankings: dict[str, np.ndarray]  # ranking name -> (N,) score, higher = review first
    test_truth: dict[str, list[int]]  # planted-truth labels of planted test errors by name

    @property
    def wrong(self) -> np.ndarray:
        """(N,) bool: the train rows whose labels differ from the truth."""
        return (self.y != self.truth).any(axis=1)


def best_cleanlab(fits_dir: Path, noise: str, tuning_seed: int) -> tuple[str, dict]:
    """The cleanlab aggregator with the highest detection AUPRC on the tuning seed's fit, and
    every aggregator's AUPRC there."""
    fits = load_fits(fits_dir, noise, [tuning_seed])
    if not fits:
        raise BddoiaError(f"{fits_dir}/fits/{noise}-{tuning_seed}.pkl not found; run "
                          f"bench_noise.py fit --noise {noise} --seeds {tuning_seed} first")
    f = fits[0]
    a = audit_of(f)
    tr, pos = a["scored"]["train"], truth_of(f)["error"]
    ap = {name: average_precision(cleanlab_scores(tr.y, tr.scores.p, agg), pos)
          for name, agg in CLEANLAB_AGGREGATORS.items()}
    return max(ap, key=ap.get), ap


def seed_data(fits_dir: Path, noise: str, seed: int, cleanlab_name: str) -> SeedData:
    """Rankings and truth of one fit (rankings on the fit's in-sample train evidence)."""
    import pandas as pd

    f = load_fits(fits_dir, noise, [seed])
    if not f:
        raise BddoiaError(f"{fits_dir}/fits/{noise}-{seed}.pkl not found; run "
                          f"bench_noise.py fit --noise {noise} --seeds {seed} first")
    fit = f[0]
    root = Path(fit["manifest"]).parent.parent
    a = audit_of(fit)
    tr = a["scored"]["train"]
    names, y = fit["train"]["names"], fit["train"]["y"]
    sp = pd.read_parquet(root / "out" / "splits" / "train.parquet",
                         columns=["file_name", "original_split"])
    released_of = dict(zip(sp["file_name"].astype(str), sp["original_split"].astype(str),
                           strict=True))
    rankings = {
        "fused": np.asarray(a["fused"]["train"].score, np.float64),
        "cleanlab_best": cleanlab_scores(tr.y, tr.scores.p, CLEANLAB_AGGREGATORS[cleanlab_name]),
        "random": np.random.default_rng(seed).random(len(names)),
    }
    test_truth = {str(fn): list(r["clean"]) for (_s, fn), r in fit["planted"].items()
                  if r.get("clean") is not None}
    return SeedData(noise=noise, seed=seed, root=root, names=names,
                    released=np.array([released_of[str(n)] for n in names], dtype=object),
                    y=np.asarray(y, np.int8), truth=true_labels(names, y, fit["planted"]),
                    rankings=rankings, test_truth=test_truth)


def arm_corrections(sd: SeedData, arm: str, share: float | None) -> tuple[list[dict], int, int]:
    """(correction rows, images looked at, images fixed) of one arm."""
    if arm == NONE:
        looked = np.zeros(0, np.int64)
    elif arm == ORACLE:
        looked = np.arange(len(sd.names))
    else:
        looked = top_k(sd.rankings[arm], share)
    rows = reviewer_corrections(looked, sd.names, sd.released, sd.y, sd.truth)
    return rows, len(looked), int(sd.wrong[looked].sum())


# ----------------------------------------------------------------------------- I/O stages
def write_corrections(path: Path, rows: list[dict]) -> Path:
    """The corrections table ``apply`` reads (Parquet, written atomically)."""
    import pandas as pd

    from bddoia_tools.tables import write_parquet

    df = pd.DataFrame(rows, columns=list(CORRECTION_COLUMNS))
    df["value"] = df["value"].astype("int64")
    write_parquet(path, df)
    return path


def split_members(splits_dir: Path) -> dict[str, set[str]]:
    import pandas as pd

    return {s: set(pd.read_parquet(splits_dir / f"{s}.parquet", columns=["file_name"])
                   ["file_name"].astype(str)) for s in SPLITS}


def kept_members(manifest: Path) -> dict[str, set[str]]:
    """The file names ``clean`` kept, per released split."""
    import pandas as pd

    m = pd.read_parquet(manifest, columns=["split", "file_name", "keep"])
    m = m[m["keep"].astype(bool)]
    return {s: set(m.loc[m["split"] == s, "file_name"].astype(str)) for s in SPLITS}


def matched_splits(before: Path, manifest: Path, dest: Path) -> Path:
    """The uncorrected run's split tables (``before``) with each row's labels taken from the
    corrected copy's ``clean`` manifest (matched by released split and file name); written
    atomically into ``dest``. The assignment stays the uncorrected run's, so every arm trains,
    validates and tests on the same images."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    m = pd.read_parquet(manifest, columns=["split", "file_name", "keep", "actions", "reasons"])
    m = m[m["keep"].astype(bool)]
    labels = {(str(s), str(f)): (list(a), list(r)) for s, f, a, r in
              zip(m["split"], m["file_name"], m["actions"], m["reasons"], strict=True)}
    dest.mkdir(parents=True, exist_ok=True)
    for s in SPLITS:
        t = pq.read_table(before / f"{s}.parquet")
        keys = zip(t.column("original_split").to_pylist(), t.column("file_name").to_pylist(),
                   strict=True)
        new = [labels[(str(rs), str(f))] for rs, f in keys]
        for col, k in (("actions", 0), ("reasons", 1)):
            i = t.schema.get_field_index(col)
            t = t.set_column(i, t.schema.field(col), pa.array([v[k] for v in new],
                                                              type=t.schema.field(col).type))
        tmp = dest / f".{s}.parquet.tmp"
        pq.write_table(t, tmp)
        os.replace(tmp, dest / f"{s}.parquet")
    return dest


def train_labels(splits: Path, names: np.ndarray) -> np.ndarray:
    """(N, 25) train labels of ``splits`` in the order of ``names``."""
    import pandas as pd

    t = pd.read_parquet(splits / "train.parquet", columns=["file_name", "actions", "reasons"])
    of = {str(f): list(a) + list(r) for f, a, r in
          zip(t["file_name"], t["actions"], t["reasons"], strict=True)}
    return np.array([of[str(n)] for n in names], dtype=np.int8)


def corrected_splits(sd: SeedData, rows: list[dict], arm_dir: Path,
                     cache: Path) -> tuple[Path, dict[str, int]]:
    """corrections -> ``apply`` -> ``clean`` -> ``splits`` on the corrected copy.

    ``clean`` must keep exactly the images the uncorrected run kept (:func:`check_membership`,
    else :class:`MembershipError`). ``splits --mode resplit`` re-stratifies on the corrected
    labels and moves images between splits, so the arms train on the uncorrected run's
    assignment with the corrected labels (:func:`matched_splits`); how many images the
    re-split moved is returned. The train labels must be the uncorrected ones with exactly the
    corrections applied.

    Returns:
        (matched splits folder, images the toolkit's re-split moved, per split).
    """
    from bddoia_tools.apply import apply_corrections
    from bddoia_tools.clean import CleanConfig, clean
    from bddoia_tools.cli.demo import DemoConfig
    from bddoia_tools.splits import run_splits

    corr = write_corrections(arm_dir / "corrections.parquet", rows)
    apply_corrections(sd.root / "synth", corr, arm_dir / "dataset", force=True)
    size = DemoConfig(out=arm_dir).synth_size
    clean(CleanConfig(root=arm_dir / "dataset", expected_size=size, workers=1,
                      cache_dir=cache / "clean"), arm_dir / "out", force=True,
          show_progress=False)
    manifest = arm_dir / "out" / "manifest.parquet"
    check_membership(kept_members(sd.root / "out" / "manifest.parquet"), kept_members(manifest))
    run_splits(arm_dir / "out", force=True)
    before = split_members(sd.root / "out" / "splits")
    resplit = split_members(arm_dir / "out" / "splits")
    moved = {s: len(before[s] - resplit[s]) for s in SPLITS}
    splits = matched_splits(sd.root / "out" / "splits", manifest, arm_dir / "splits_matched")
    check_membership(before, split_members(splits))
    expected = sd.y.copy()
    pos = {str(n): i for i, n in enumerate(sd.names)}
    codes = list(DEFAULT_LABEL_MAP.codes)
    for r in rows:
        expected[pos[r["file_name"]], codes.index(r["label"])] = r["value"]
    got = train_labels(splits, sd.names)
    if not np.array_equal(got, expected):
        bad = int((got != expected).any(axis=1).sum())
        raise MembershipError(f"{bad} train images carry other labels than the uncorrected ones "
                              "with the corrections applied")
    return splits, moved


def retrain_config(sd: SeedData, splits: Path, out: Path, cache: Path):
    """The retraining of every arm of a seed: a plain fine-tune (no SP, no RW) on the arm's
    labels from the seed's 12-epoch phase-1 checkpoint with the demo's phase-2 schedule
    (:class:`bddoia_tools.cli.demo.DemoConfig`'s epochs, lr and batch; the phase's lr step),
    the fit's seed and one torch thread (the same float summation order in every arm)."""
    from bddoia_tools.cli.demo import DemoConfig
    from bddoia_tools.pipelines.train import TrainConfig

    demo = DemoConfig(out=out)
    return TrainConfig(splits_dir=str(splits), out=str(out), phase=2,
                       init=str(sd.root / "run" / "best.pt"), epochs=demo.epochs_phase2,
                       lr=demo.lr_phase2, patience=demo.epochs_phase2,
                       batch_size=demo.batch_size, seed=sd.seed,
                       boxes=str(sd.root / "synth" / "boxes.parquet"),
                       cache_dir=str(cache / "features"), torch_threads=1,
                       early_stop="val_auc", force=True)


def test_truth_labels(sd: SeedData, names: list[str], y: np.ndarray) -> np.ndarray:
    """The clean (planted-truth) labels of the test rows."""
    out = np.asarray(y, np.int8).copy()
    for i, f in enumerate(names):
        c = sd.test_truth.get(str(f))
        if c is not None:
            out[i] = c
    return out


def run_arm(sd: SeedData, arm: str, share: float | None, work: Path, cache: Path) -> dict:
    """One arm end to end: corrections, corrected copy, retraining, test on clean labels."""
    from bddoia_tools.pipelines import predict as P
    from bddoia_tools.pipelines.train import train

    arm_dir = work / f"{sd.noise}-{sd.seed}" / arm_name(arm, share)
    arm_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows, looked, fixed = arm_corrections(sd, arm, share)
    splits, moved = corrected_splits(sd, rows, arm_dir, cache)
    t_data = time.perf_counter() - t0
    summary = train(retrain_config(sd, splits, arm_dir / "run", cache))
    model, cfg = P.load_model(summary.best_checkpoint)
    pred = P.predict_loaded(model, cfg, splits, "test", cache_dir=cache / "features",
                            boxes=sd.root / "synth" / "boxes.parquet")
    y = test_truth_labels(sd, pred.file_name, pred.y)
    for name, arr in (("test_p.npy", pred.p.astype(np.float64)), ("test_y.npy", y)):
        tmp = arm_dir / f".{name}.tmp.npy"
        np.save(tmp, arr)
        os.replace(tmp, arm_dir / name)
    return {"noise": sd.noise, "seed": sd.seed, "arm": arm, "share": share,
            "looked": looked, "fixed": fixed, "wrong_train": int(sd.wrong.sum()),
            "n_train": len(sd.names), "corrections": len(rows), "resplit_moved": moved,
            "best_epoch": summary.best_epoch, "seconds_data": round(t_data, 1),
            "seconds_train": round(time.perf_counter() - t0 - t_data, 1),
            "n_test": len(y), "test_noisy_rows": int((y != pred.y).any(axis=1).sum()),
            **test_metrics(y, pred.p), "dir": str(arm_dir)}


def arm_name(arm: str, share: float | None) -> str:
    return arm if share is None else f"{arm}@{share:g}"


# ----------------------------------------------------------------------------- driver
def jobs(noises: list[str], seeds: list[int], shares: list[float]) -> list[tuple]:
    """``(noise, seed, arm, share)`` in run order: per noise the bounds of every seed first
    (whether noise costs accuracy at all), then each share from the largest, every ranking of
    every seed (partial results stay balanced over seeds and rankings)."""
    out = []
    for noise in noises:
        out += [(noise, s, arm, None) for arm in (NONE, ORACLE) for s in seeds]
        out += [(noise, s, arm, sh) for sh in sorted(shares, reverse=True) for s in seeds
                for arm in RANKINGS]
    return out


def job_key(noise: str, seed: int, arm: str, share: float | None) -> str:
    return f"{noise}-{seed}/{arm_name(arm, share)}"


def read_results(path: Path) -> dict[str, dict]:
    if not path.is_file():
        return {}
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return {job_key(r["noise"], r["seed"], r["arm"], r["share"]): r for r in rows}


def write_results(path: Path, results: dict[str, dict]) -> None:
    """All finished trainings, one JSON line each (rewritten atomically after every one)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in results.values()))
    os.replace(tmp, path)


def run_all(args) -> dict[str, dict]:
    work, fits = Path(args.work), Path(args.fits)
    work.mkdir(parents=True, exist_ok=True)
    res_path = work / RESULTS_FILE
    results = read_results(res_path)
    if results and not args.reuse:
        raise BddoiaError(f"{res_path} holds {len(results)} finished trainings; pass --reuse to "
                          "skip them, or choose another --work")
    noises, seeds = args.noise.split(","), [int(s) for s in args.seeds.split(",")]
    shares = [float(s) for s in args.shares.split(",")]
    todo = [j for j in jobs(noises, seeds, shares) if job_key(*j) not in results]
    print(f"{len(todo)} trainings to run ({len(results)} already in {res_path})", flush=True)
    data: dict[tuple, SeedData] = {}
    chosen: dict[str, str] = {}
    t_start = time.perf_counter()
    for done, (noise, seed, arm, share) in enumerate(todo, start=1):
        if noise not in chosen:
            chosen[noise], ap = best_cleanlab(fits, noise, args.tuning_seed)
            print(f"{noise}: cleanlab's best aggregator on tuning seed {args.tuning_seed}: "
                  f"{chosen[noise]} (AUPRC " + ", ".join(f"{k} {v:.3f}" for k, v in ap.items())
                  + ")", flush=True)
        if (noise, seed) not in data:
            data[(noise, seed)] = seed_data(fits, noise, seed, chosen[noise])
        r = run_arm(data[(noise, seed)], arm, share, work, work / "cache")
        r["cleanlab_best"] = chosen[noise]
        results[job_key(noise, seed, arm, share)] = r
        write_results(res_path, results)
        eta = (time.perf_counter() - t_start) / done * (len(todo) - done)
        print(f"[{done}/{len(todo)}] {job_key(noise, seed, arm, share)}: looked at {r['looked']}, "
              f"fixed {r['fixed']} of {r['wrong_train']} wrong; test action F1all "
              f"{r['action_F1all']:.3f}, label F1 {r['mean_label_F1']:.3f}, AUROC "
              f"{r['mean_label_AUROC']:.3f}; {r['seconds_data'] + r['seconds_train']:.0f} s; "
              f"ETA {eta / 60:.0f} min", flush=True)
    return results


def _arrays(r: dict) -> tuple[np.ndarray, np.ndarray]:
    d = Path(r["dir"])
    return np.load(d / "test_y.npy"), np.load(d / "test_p.npy")


def comparisons(shares: list[float]) -> list[tuple[str, str]]:
    """(arm, baseline) pairs reported with a paired interval."""
    out = [(ORACLE, NONE)]
    for sh in sorted(shares):
        out += [(arm_name(r, sh), NONE) for r in RANKINGS]
        out += [(arm_name("fused", sh), arm_name("random", sh)),
                (arm_name("cleanlab_best", sh), arm_name("random", sh)),
                (arm_name("fused", sh), arm_name("cleanlab_best", sh))]
    return out


def report(results: dict[str, dict], noises: list[str], seeds: list[int], shares: list[float],
           reps: int) -> tuple[str, dict]:
    """The tables (markdown) and the same numbers as a dict."""
    lines: list[str] = []
    summary: dict = {}
    arms = [NONE, ORACLE] + [arm_name(r, sh) for sh in sorted(shares) for r in RANKINGS]
    for noise in noises:
        by = {a: [results[f"{noise}-{s}/{a}"] for s in seeds if f"{noise}-{s}/{a}" in results]
              for a in arms}
        if not by[NONE]:
            continue
        cl = by[NONE][0].get("cleanlab_best", "?")
        lines += [f"\n### {noise} noise, seeds {seeds} (cleanlab_best = {cl})\n",
                  "| arm | seeds | looked at | fixed | action F1all | mean label F1 | "
                  "mean label AUROC |", "|---|---|---|---|---|---|---|"]
        summary[noise] = {"cleanlab_best": cl, "arms": {}, "diffs": {}}
        for a in arms:
            rs = by[a]
            if not rs:
                continue
            row = {"seeds": [r["seed"] for r in rs],
                   "looked": float(np.mean([r["looked"] for r in rs])),
                   "fixed": float(np.mean([r["fixed"] for r in rs]))}
            cells = []
            for m in METRICS:
                v = np.array([r[m] for r in rs])
                sd = float(v.std(ddof=1)) if len(v) > 1 else 0.0
                row[m] = (float(v.mean()), sd)
                cells.append(f"{v.mean():.3f} ± {sd:.3f}")
            summary[noise]["arms"][a] = row
            lines.append(f"| {a} | {len(rs)} | {row['looked']:.0f} | {row['fixed']:.1f} | "
                         + " | ".join(cells) + " |")
        lines += ["", "Paired differences (mean over seeds [95 % bootstrap CI], test images "
                  "resampled within seed, pooled over seeds; the interval leaves out how much "
                  "a retraining moves when a few train labels change):", "",
                  "| arm − baseline | seeds | action F1all | mean label F1 | mean label AUROC |",
                  "|---|---|---|---|---|"]
        for a, b in comparisons(shares):
            common = [s for s in seeds if f"{noise}-{s}/{a}" in results
                      and f"{noise}-{s}/{b}" in results]
            if not common:
                continue
            pairs = []
            for s in common:
                ya, pa = _arrays(results[f"{noise}-{s}/{a}"])
                yb, pb = _arrays(results[f"{noise}-{s}/{b}"])
                if not np.array_equal(ya, yb):
                    raise MembershipError(f"{noise} seed {s}: {a} and {b} were tested on other "
                                          "labels")
                pairs.append((ya, pa, pb))
            cells, d = [], {}
            for m in METRICS:
                pt, lo, hi = paired_diff(pairs, m, reps=reps if m != "mean_label_AUROC"
                                         else max(1, reps // 5))
                d[m] = (pt, lo, hi)
                cells.append(f"{pt:+.3f} [{lo:+.3f}, {hi:+.3f}]")
            summary[noise]["diffs"][f"{a} - {b}"] = {"seeds": common, **d}
            lines.append(f"| {a} − {b} | {len(common)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n", summary


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--fits", required=True, help="bench_noise.py fit's --work (read only)")
    ap.add_argument("--work", required=True, help="corrected copies, runs and results")
    ap.add_argument("--seeds", default="0,1,2", help="reported seeds (comma-separated)")
    ap.add_argument("--noise", default=",".join(NOISES), help="noise generators")
    ap.add_argument("--shares", default=",".join(f"{s:g}" for s in DEFAULT_SHARES),
                    help="shares of train the reviewer looks at")
    ap.add_argument("--tuning-seed", type=int, default=TUNING_SEED,
                    help="the fit on which cleanlab's best aggregator is chosen")
    ap.add_argument("--reuse", action="store_true", help="skip the finished trainings")
    ap.add_argument("--report-only", action="store_true",
                    help="print the tables of the finished trainings; train nothing")
    ap.add_argument("--boot", type=int, default=1000, help="bootstrap replicates")
    ap.add_argument("--json", default=None, help="also write the summary here")
    args = ap.parse_args(argv)
    print("command: python benchmarks/bench_curation.py " + " ".join(argv or sys.argv[1:]),
          flush=True)
    noises, seeds = args.noise.split(","), [int(s) for s in args.seeds.split(",")]
    shares = [float(s) for s in args.shares.split(",")]
    try:
        if args.report_only:
            results = read_results(Path(args.work) / RESULTS_FILE)
        else:
            results = run_all(args)
        text, summary = report(results, noises, seeds, shares, args.boot)
    except BddoiaError as exc:
        sys.exit(f"Error: {exc}")
    print(text, flush=True)
    if args.json:
        out = Path(args.json)
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_text(json.dumps(summary, indent=1))
        os.replace(tmp, out)


if __name__ == "__main__":
    main()
