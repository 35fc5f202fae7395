"""Does phase 2 help? ``bddoia ablate`` on synthetic data with annotator label noise and clean.

    python benchmarks/bench_phase2.py --work /tmp/bench_p2

For each dataset (``noisy``: ``synth --no-defects --noise annotator --noise-rate 0.08``;
``clean``: ``synth --no-defects``; both ``--n N --size 160x90``) it cleans and splits the data,
then runs the ablation (phase 1 per seed; each phase-2 variant and the matched control from the
same weights; everything chosen on val; test once) and prints its table, the paired bootstrap
CI of each variant minus the control, and from the synth truth:

- the mean RW weight of the planted mislabeled train images, per seed (the audit's
  ``reweighting`` table joined with ``bddoia_tools.synth.load_truth``): < 1 means RW does not
  push on the label errors;
- for SP runs, how far the per-action selector/head copies moved apart (``sp_spread_*``).

``--rw-only`` runs only phase 1 and its audit per seed on the noisy set (minutes, not the
whole ablation) and prints the RW weights of the planted errors, per planted kind and rule;
``--folds K`` audits out of fold (``bddoia audit --folds K``) and ``--mislabeled`` /
``--weight-mislabeled`` set the audit's RW options.

On the noisy set the test labels carry the same noise as train and val, so a model that stops
fitting the noise is not rewarded on them. After the noisy ablation the script therefore scores
every run's best checkpoint a second time against the *clean* test labels of ``truth.json``
(every planted test error undone; a sibling ``splits_clean_test/`` folder, same images and
features): the same table and CI, with the labels a user cannot see. Nothing is chosen on it:
best epochs, thresholds and lr stay chosen on the (noisy) val split. ``--rescore-clean-test``
does only this, on the ablation already in ``WORK/noisy/ablate`` (or ``--ablate-dir``).

``--oracle`` (after a noisy ablation, on ``WORK/noisy/ablate`` or ``--ablate-dir``) measures the
benchmark's headroom (:func:`oracle`): from each seed's phase 1, the control's fine-tune with
the planted train errors at weight 0 (RW with a perfect detector) and on the corrected train
labels, plus phase 1 itself on the corrected labels; each against the control on both test
labelings. If the perfect detector does not clear the bar, no RW table can.
``--flag-precision`` (same folder, ``--audit-name``) asks whether flipping the labels RW's flag
contradicts would do better: their precision against the planted truth (nothing is trained).

Bar: on the noisy set "all" beats the control on action F1all with the CI's lower
bound > 0; on the clean set the CI includes or exceeds 0. The script says PASS/MISS for both
test labelings of the noisy set; it never tunes on test.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

DATASETS = {"noisy": ["--noise", "annotator", "--noise-rate", "0.08"], "clean": []}


def _bddoia(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "bddoia_tools", *args], check=True,
                   stdout=subprocess.DEVNULL)


def prepare(work: Path, name: str, n: int, size: str, seed: int) -> Path:
    """synth -> clean -> splits under ``work/name`` (kept when it exists)."""
    root = work / name
    splits = root / "clean" / "splits"
    if (splits / "test.parquet").is_file():
        return splits
    _bddoia("synth", str(root / "synth"), "--n", str(n), "--seed", str(seed), "--size", size,
            "--no-defects", *DATASETS[name], "--force")
    _bddoia("clean", str(root / "synth"), "--out", str(root / "clean"), "--expected-size", "any",
            "--force")
    _bddoia("splits", str(root / "clean"))
    return splits


def planted_clean_labels(synth: Path) -> dict[str, list[int]]:
    """The true 25 labels of every image with a planted label error (``load_truth``'s
    ``clean``), by file name."""
    from bddoia_tools.synth import load_truth

    t = load_truth(synth)
    return {str(f): list(c) for f, c in zip(t["file_name"], t["clean"], strict=True)
            if c is not None}


def _relabel(splits: Path, clean: dict[str, list[int]], split: str,
             dest: Path) -> tuple[Path, int]:
    """A copy of ``splits`` in ``dest`` whose ``split`` labels are ``clean``'s where it lists
    the image (matched by file name, since ``bddoia splits`` re-splits records); the other
    splits are copied as they are. Returns the folder and the number of ``split`` images
    changed."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from bddoia_tools.labels import N_ACTIONS

    dest.mkdir(exist_ok=True)
    for name in ("train", "val", "test"):
        if name != split:
            (dest / f"{name}.parquet").write_bytes((splits / f"{name}.parquet").read_bytes())
    t = pq.read_table(splits / f"{split}.parquet")
    names = t.column("file_name").to_pylist()
    acts, reas = t.column("actions").to_pylist(), t.column("reasons").to_pylist()
    changed = 0
    for k, f in enumerate(names):
        if f in clean:
            new_a, new_r = clean[f][:N_ACTIONS], clean[f][N_ACTIONS:]
            changed += (list(acts[k]) != new_a) or (list(reas[k]) != new_r)
            acts[k], reas[k] = new_a, new_r
    t = t.set_column(t.schema.get_field_index("actions"), t.schema.field("actions"),
                     pa.array(acts, type=t.schema.field("actions").type))
    t = t.set_column(t.schema.get_field_index("reasons"), t.schema.field("reasons"),
                     pa.array(reas, type=t.schema.field("reasons").type))
    pq.write_table(t, dest / f"{split}.parquet")
    return dest, changed


def clean_test_splits(splits: Path, clean: dict[str, list[int]]) -> tuple[Path, int]:
    """``splits``' sibling ``splits_clean_test/``: train and val as they are, test with every
    planted label error undone (``clean``: :func:`planted_clean_labels`)."""
    return _relabel(splits, clean, "test", splits.parent / "splits_clean_test")


def ablation_seeds(ablate_out: Path, inside: str = ".") -> list[int]:
    """The seeds of an ablation folder (``seedS/``) that hold ``inside`` (a run or audit
    folder; default: any), in numeric order."""
    return sorted(int(p.name[4:]) for p in ablate_out.glob("seed*")
                  if p.name[4:].isdigit() and (p / inside).is_dir())


#: The oracle runs of ``--oracle`` (what phase 2 could gain if the label errors were known).
ORACLES = {
    "oracle_rw": "RW oracle: planted errors weight 0",
    "oracle_labels": "fine-tune on clean train labels",
}
#: ``--oracle``'s reference: phase 1 itself trained on clean train labels (what the noise costs).
PHASE1_CLEAN = "oracle_phase1_clean"


def oracle(ablate_out: Path, splits: Path, synth: Path, n_boot: int = 2000) -> str:
    """Headroom of the noisy benchmark: from each seed's phase-1 weights of the ablation in
    ``ablate_out``, with its phase-2 lr and epochs, train

    - ``oracle_rw``: the control's fine-tune with a reweighting table that gives every planted
      mislabeled train image weight 0 and the others the same weight (mean 1), i.e. RW with a
      perfect label-error detector;
    - ``oracle_labels``: the control's fine-tune on train labels with every planted error
      undone (the labels a curator who fixed all of them would train on);
    - ``oracle_phase1_clean``: phase 1 itself (same seed, epochs and lr) on those clean labels,
      compared with the noisy phase 1: what the label noise costs the model at all;

    then score both, and the ablation's control and "all" runs, on the noisy and on the clean
    test labels, and print each minus the control (paired bootstrap CI over test images, the
    seeds paired). Best epochs are chosen on the noisy val split, as in the ablation. If these
    upper bounds do not clear the bar, no label-error detector can make RW clear it here.
    """
    import dataclasses

    import numpy as np
    import pandas as pd

    from bddoia_tools.pipelines.ablate import (
        PHASE1,
        AblateConfig,
        _evaluate,
        _phase1,
        _train_cfg,
        paired_bootstrap,
    )
    from bddoia_tools.pipelines.train import train
    from bddoia_tools.tables import write_parquet

    conf = json.loads((ablate_out / "config.json").read_text())
    lr = float(conf["lr_phase2_used"])
    # the copies below sit beside ``splits``, so they share its default feature/image cache
    cfg = dataclasses.replace(AblateConfig.from_dict(conf), splits_dir=splits)
    clean = planted_clean_labels(synth)
    train_clean, n_train = _relabel(splits, clean, "train", splits.parent / "splits_clean_train")
    test_clean, n_test = clean_test_splits(splits, clean)
    tr = pd.read_parquet(splits / "train.parquet", columns=["file_name"])
    is_bad = tr["file_name"].astype(str).isin(set(clean)).to_numpy()
    w = np.where(is_bad, 0.0, len(tr) / max(1, int((~is_bad).sum())))
    rw = pd.DataFrame({"split": "train", "file_name": tr["file_name"].astype(str),
                       "weight": w.astype(np.float32),
                       "rule": np.where(is_bad, "oracle_mislabeled", "oracle_clean"),
                       "evidence": "synth truth.json"})
    scores: dict[str, dict[str, dict[int, np.ndarray]]] = {"noisy": {}, "clean": {}}
    seeds = ablation_seeds(ablate_out)
    for seed in seeds:
        sd = ablate_out / f"seed{seed}"
        init = json.loads((sd / "phase1" / "summary.json").read_text())["best_checkpoint"]
        rw_path = sd / "oracle_rw_table.parquet"
        write_parquet(rw_path, rw)
        runs = {PHASE1: init}
        t0 = time.perf_counter()
        s1 = _phase1(dataclasses.replace(cfg, splits_dir=train_clean), seed, sd / PHASE1_CLEAN)
        runs[PHASE1_CLEAN] = s1.best_checkpoint
        print(f"  seed {seed}: {PHASE1_CLEAN} best epoch {s1.best_epoch} "
              f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
        for name in ("control", "all"):
            if (sd / name / "summary.json").is_file():
                runs[name] = json.loads((sd / name / "summary.json").read_text())["best_checkpoint"]
        for name in ORACLES:
            t0 = time.perf_counter()
            c = cfg if name == "oracle_rw" else dataclasses.replace(cfg, splits_dir=train_clean)
            extra = {"reweight": str(rw_path)} if name == "oracle_rw" else {}
            s = train(_train_cfg(c, seed, sd / name, phase=2, init=init, epochs=cfg.epochs_phase2,
                                 lr=lr, lr_step=cfg.epochs_phase2, patience=cfg.epochs_phase2,
                                 **extra))
            runs[name] = s.best_checkpoint
            print(f"  seed {seed}: {name} best epoch {s.best_epoch} "
                  f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
        for labels, d in (("noisy", splits), ("clean", test_clean)):
            for name, ckpt in runs.items():
                _, img = _evaluate(dataclasses.replace(cfg, splits_dir=d), ckpt)
                img = img.sort_values("file_name", kind="stable")
                scores[labels].setdefault(name, {})[seed] = img["action_f1"].to_numpy(float)
    lines = [f"Oracle headroom ({len(seeds)} seeds; phase-2 lr {lr:g}, {cfg.epochs_phase2} epochs "
             f"from each seed's phase 1; {int(is_bad.sum())} planted train errors, "
             f"{n_train} train and {n_test} test images relabelled): action F1all, mean over "
             "seeds, and minus the control with a paired bootstrap 95 % CI"]
    for labels in ("noisy", "clean"):
        sc = scores[labels]
        lines.append(f"  {labels} test labels:")
        ctrl = np.stack([sc["control"][s] for s in seeds])
        for name in ("control", "all", *ORACLES):
            if name not in sc:
                continue
            v = np.stack([sc[name][s] for s in seeds])
            row = f"    {name:14s} {v.mean():.3f}"
            if name != "control":
                d, lo, hi = paired_bootstrap(v, ctrl, n_boot)
                row += f"   {d:+.3f} [{lo:+.3f}, {hi:+.3f}]"
                row += "   " + ORACLES.get(name, "AG+SP+RW, the audit's tables")
            lines.append(row)
        p1 = np.stack([sc[PHASE1][s] for s in seeds])
        p1c = np.stack([sc[PHASE1_CLEAN][s] for s in seeds])
        d, lo, hi = paired_bootstrap(p1c, p1, n_boot)
        lines.append(f"    {'phase 1':14s} {p1.mean():.3f}   (noisy train labels)")
        lines.append(f"    {'phase 1 clean':14s} {p1c.mean():.3f}   {d:+.3f} [{lo:+.3f}, {hi:+.3f}]"
                     "   phase 1 on clean train labels minus phase 1 (what the noise costs)")
    return "\n".join(lines)


def flag_precision(ablate_out: Path, synth: Path, audit_name: str = "audit",
                   levels: tuple[float, ...] = (0.9, 0.95, 0.98)) -> str:
    """Would relabelling by the audit fix the noise? Per seed and level, the train action
    labels RW's flag reads as confidently contradicted (:func:`confident_contradiction` at
    ``level``, the rule behind ``mislabeled_down``), how many of them the planted truth says
    are wrong, and the net change in wrong action labels if each flagged one were flipped to
    the model's side (errors fixed minus correct labels made wrong). Reads each seed's audit
    (``ablate_out/seedS/audit_name``); trains nothing."""
    import numpy as np

    from bddoia_tools.api import load_audit
    from bddoia_tools.labels import LABEL_CODES
    from bddoia_tools.pipelines.audit.reweight import confident_contradiction
    from bddoia_tools.pipelines.audit.schema import SCOPES

    seeds = ablation_seeds(ablate_out, audit_name)
    if not seeds:
        sys.exit(f"Error: no {ablate_out}/seed*/{audit_name}: run the noisy ablation (or "
                 "--rw-only, with --folds K for audit_foldsK) first, or pass --ablate-dir")
    clean = planted_clean_labels(synth)
    scope = list(SCOPES["actions"])
    per_seed = {}  # seed -> (y, alpha, beta, wrong): each audit read once, for every level
    for seed in seeds:
        ls = load_audit(ablate_out / f"seed{seed}" / audit_name).label_scores
        ls = ls[ls["split"] == "train"]
        files = list(dict.fromkeys(ls["file_name"].astype(str)))
        y, al, be = (ls.pivot(index="file_name", columns="label", values=c)
                     .loc[files, list(LABEL_CODES)].to_numpy() for c in ("y", "alpha", "beta"))
        y = y.astype(int)
        truth = np.array([clean.get(f, y[i].tolist()) for i, f in enumerate(files)])
        per_seed[seed] = (y, al, be, (truth != y)[:, scope])
    lines = [f"RW's confident-contradiction flag on train action labels ({audit_name}), "
             "against the planted truth; 'net' = wrong action labels after flipping every "
             "flagged one, minus before"]
    for level in levels:
        for seed, (y, al, be, wrong) in per_seed.items():
            hit = confident_contradiction(y, al, be, scope, level)[:, scope]
            fixed, broken = int((hit & wrong).sum()), int((hit & ~wrong).sum())
            lines.append(f"  level {level:g} seed {seed}: {int(hit.sum())} flagged, {fixed} of "
                         f"them wrong (precision {fixed / max(1, int(hit.sum())):.2f}; "
                         f"{int(wrong.sum())} wrong action labels in train, recall "
                         f"{fixed / max(1, int(wrong.sum())):.2f}); net {broken - fixed:+d}")
    return "\n".join(lines)


def rescore_clean_test(ablate_out: Path, splits: Path, synth: Path, n_boot: int = 2000) -> str:
    """The ablation's table and CI again, every run's best checkpoint scored on clean test
    labels (:func:`clean_test_splits`); returns the printed text."""
    from dataclasses import replace

    import pandas as pd

    from bddoia_tools.pipelines.ablate import (
        PHASE1,
        VARIANTS,
        AblateConfig,
        _evaluate,
        format_tables,
        summarise,
    )

    dest, changed = clean_test_splits(splits, planted_clean_labels(synth))
    cfg = replace(AblateConfig.from_dict(json.loads((ablate_out / "config.json").read_text())),
                  splits_dir=dest)
    rows, images = [], []
    for sd in sorted(ablate_out.glob("seed*")):
        seed = int(sd.name[4:])
        # the ablation's own runs (not lr_search_* or --oracle runs beside them)
        for run in sorted(p for p in sd.iterdir() if (p.name == PHASE1 or p.name in VARIANTS)
                          and (p / "summary.json").is_file()):
            best = json.loads((run / "summary.json").read_text())["best_checkpoint"]
            metrics, img = _evaluate(cfg, best)
            variant = run.name
            rows.append({"variant": variant, "seed": seed, **metrics})
            images.append(img.assign(variant=variant, seed=seed))
    summary = summarise(pd.DataFrame(rows), pd.concat(images, ignore_index=True), n_boot)
    n_test = len(images[0]) if images else 0
    text = (f"Scored again on clean test labels ({changed} of {n_test} test images had a planted "
            f"label error, undone here; checkpoints, epochs and thresholds as chosen on noisy "
            f"val):\n" + format_tables(summary))
    s = summary.set_index("variant")
    if "all" in s.index:
        lo, hi = s.loc["all", "ci_lo_action_F1all"], s.loc["all", "ci_hi_action_F1all"]
        text += (f"\n\nbar (noisy, clean test labels, all - control, action F1all: CI lower "
                 f"bound > 0): {'PASS' if lo > 0 else 'MISS'} "
                 f"({s.loc['all', 'delta_action_F1all']:+.3f} [{lo:+.3f}, {hi:+.3f}])")
    return text


def mislabeled_weights(ablate_out: Path, synth: Path, seeds: int,
                       audit_name: str = "audit") -> list[dict]:
    """Mean RW weight of the planted mislabeled train images (and of the others), per seed,
    with the rule counts of the planted ones and their mean weight per planted kind."""
    from bddoia_tools.pipelines.train import read_phase2_table
    from bddoia_tools.synth import load_truth

    truth = load_truth(synth)
    tr = truth[truth["split"] == "train"]
    kind_of = dict(zip(tr["file_name"].astype(str), tr["kind"].astype(str), strict=True))
    rows = []
    for s in range(seeds):
        p = ablate_out / f"seed{s}" / audit_name / "reweighting"
        if not p.exists():
            continue
        rw = read_phase2_table(p, "reweighting table")
        is_bad = rw["file_name"].astype(str).isin(set(kind_of))
        rules = rw[is_bad]["rule"].value_counts().to_dict()
        bad = rw[is_bad].assign(kind=rw.loc[is_bad, "file_name"].astype(str).map(kind_of))
        rows.append({"seed": s, "n_mislabeled": int(is_bad.sum()),
                     "mean_weight_mislabeled": float(rw.loc[is_bad, "weight"].mean()),
                     "mean_weight_other": float(rw.loc[~is_bad, "weight"].mean()),
                     "rules_mislabeled": {str(k): int(v) for k, v in rules.items()},
                     "rules_all": {str(k): int(v) for k, v in rw["rule"].value_counts().items()},
                     "by_kind": {str(k): [len(g), round(float(g["weight"].mean()), 3),
                                          {str(r): int(c) for r, c in
                                           g["rule"].value_counts().items()}]
                                 for k, g in bad.groupby("kind")}})
    return rows


def rw_only(a, splits: Path, out: Path) -> None:
    """Phase 1 and its audit per seed (no phase 2): the RW weights of the planted errors."""
    from bddoia_tools.pipelines import audit as A
    from bddoia_tools.pipelines.ablate import AblateConfig, _phase1
    from bddoia_tools.pipelines.train import fold_run

    cfg = AblateConfig(splits_dir=splits, out=out, seeds=a.seeds, image_size=(160, 96),
                       hidden=a.hidden, freeze_backbone=not a.trainable,
                       boxes=a.work / "noisy" / "synth" / "boxes.parquet", epochs_phase1=a.epochs,
                       lr_phase1=a.lr, force=True)
    rules = A.AuditRules(mislabeled=a.mislabeled, weight_mislabeled=a.weight_mislabeled,
                         mislabeled_mass=a.mislabeled_mass)
    audit_name = f"audit_folds{a.folds}" if a.folds else "audit"
    for seed in range(a.seeds):
        t0 = time.perf_counter()
        p1 = out / f"seed{seed}" / "phase1"
        s1 = _phase1(cfg, seed, p1) if not (p1 / "summary.json").is_file() or not a.reuse \
            else json.loads((p1 / "summary.json").read_text())
        best = s1["best_checkpoint"] if isinstance(s1, dict) else s1.best_checkpoint
        A.run_audit(A.AuditConfig(checkpoint=Path(best), splits_dir=splits,
                                  out=out / f"seed{seed}" / audit_name, splits=("train", "val"),
                                  augment=False, folds=a.folds, rules=rules, force=True),
                    train_run=fold_run)  # --trainable --folds: whole fold models
        print(f"  seed {seed}: phase 1 + audit {time.perf_counter() - t0:.0f} s",
              file=sys.stderr, flush=True)
    print(f"RW of the planted mislabeled train images (phase 1 {a.epochs} epochs, audit folds "
          f"{a.folds or 'none (in-sample)'}, mislabeled {a.mislabeled} "
          f"{a.weight_mislabeled:g}, mislabeled_mass {a.mislabeled_mass:g}):")
    ws = []
    for r in mislabeled_weights(out, a.work / "noisy" / "synth", a.seeds, audit_name):
        ws.append(r["mean_weight_mislabeled"])
        print(f"  seed {r['seed']}: {r['n_mislabeled']} images, mean weight "
              f"{r['mean_weight_mislabeled']:.3f} (others {r['mean_weight_other']:.3f}); rules "
              f"{r['rules_mislabeled']}; all train images: {r['rules_all']}\n    by planted kind [n, mean weight, rules]: "
              f"{r['by_kind']}")
    print(f"  mean over seeds {sum(ws) / max(len(ws), 1):.3f}; every seed < 1: "
          f"{'PASS' if ws and max(ws) < 1 else 'MISS'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/bddoia-bench-phase2"))
    ap.add_argument("--datasets", default="noisy,clean")
    ap.add_argument("--n", type=int, default=1500)
    ap.add_argument("--size", default="160x90", help="synth image size")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--variants", default="all")
    ap.add_argument("--epochs", type=int, default=20, help="phase-1 epochs")
    ap.add_argument("--epochs-phase2", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--lr-phase2", default="1e-4,5e-4", help="several: chosen on val by the control")
    ap.add_argument("--hidden", type=int, default=128)
    ap.add_argument("--augment-max", type=int, default=150)
    ap.add_argument("--trainable", action="store_true",
                    help="train the tiny CNN too (default: frozen, cached features)")
    ap.add_argument("--rw-only", action="store_true",
                    help="noisy set only: phase 1 + audit per seed, the planted errors' RW weights")
    ap.add_argument("--folds", type=int, default=0, help="audit train images out of fold (K "
                    "fold models) for RW and AG (the ablation), or for --rw-only")
    ap.add_argument("--mislabeled", default="down", choices=("down", "exclude"))
    ap.add_argument("--weight-mislabeled", type=float, default=0.25)
    ap.add_argument("--mislabeled-mass", type=float, default=0.9)
    ap.add_argument("--reuse", action="store_true", help="--rw-only: keep finished phase-1 runs")
    ap.add_argument("--out-name", default=None, help="--rw-only: folder under WORK/noisy")
    ap.add_argument("--rescore-clean-test", action="store_true",
                    help="only score the noisy ablation's checkpoints again on clean test labels")
    ap.add_argument("--oracle", action="store_true",
                    help="after a noisy ablation: phase 2 with a perfect label-error detector "
                    "(planted errors weight 0) and on clean train labels, from the same phase 1, "
                    "against the control (the benchmark's headroom)")
    ap.add_argument("--flag-precision", action="store_true",
                    help="after a noisy ablation: how many of the train action labels RW's "
                    "flag reads as confidently contradicted are wrong (would relabelling help?)")
    ap.add_argument("--audit-name", default="audit", help="--flag-precision: the audit folder "
                    "of each seed (audit_folds3 for an --rw-only --folds 3 run)")
    ap.add_argument("--ablate-dir", type=Path, default=None,
                    help="--rescore-clean-test: the ablation folder (default WORK/noisy/ablate)")
    ap.add_argument("--data-seed", type=int, default=0, help="synth seed of the data sets (another "
                    "seed gives another data set, e.g. to tune a setting away from the one "
                    "reported; use another --work)")
    a = ap.parse_args()
    from bddoia_tools.pipelines.ablate import AblateConfig, run_ablation

    if a.rescore_clean_test:
        splits = prepare(a.work, "noisy", a.n, a.size, a.data_seed)
        print(rescore_clean_test(a.ablate_dir or a.work / "noisy" / "ablate", splits,
                                 a.work / "noisy" / "synth"))
        return
    if a.oracle:
        splits = prepare(a.work, "noisy", a.n, a.size, a.data_seed)
        print(oracle(a.ablate_dir or a.work / "noisy" / "ablate", splits,
                     a.work / "noisy" / "synth"))
        return
    if a.flag_precision:
        print(flag_precision(a.ablate_dir or a.work / "noisy" / "ablate",
                             a.work / "noisy" / "synth", a.audit_name))
        return
    if a.rw_only:
        splits = prepare(a.work, "noisy", a.n, a.size, a.data_seed)
        rw_only(a, splits, a.work / "noisy" / (a.out_name or "rw_only"))
        return

    report = {}
    t_all = time.perf_counter()
    for name in a.datasets.split(","):
        t0 = time.perf_counter()
        splits = prepare(a.work, name, a.n, a.size, a.data_seed)
        out = a.work / name / "ablate"
        cfg = AblateConfig(
            splits_dir=splits, out=out, seeds=a.seeds, variants=tuple(a.variants.split(",")),
            image_size=(160, 96), hidden=a.hidden, freeze_backbone=not a.trainable,
            boxes=a.work / name / "synth" / "boxes.parquet", epochs_phase1=a.epochs,
            lr_phase1=a.lr, epochs_phase2=a.epochs_phase2,
            lr_phase2=tuple(float(v) for v in a.lr_phase2.split(",")),
            augment_max=a.augment_max, audit_folds=a.folds, mislabeled_mass=a.mislabeled_mass,
            force=True)
        res = run_ablation(cfg, log=lambda m: print("  " + m, file=sys.stderr, flush=True))
        rw = mislabeled_weights(out, a.work / name / "synth", a.seeds) if name == "noisy" else []
        summ = res.table
        sp_cols = [c for c in ("sp_spread_start", "sp_spread_end") if c in summ.columns]
        print(f"\n== {name}: synth --n {a.n} --size {a.size} --no-defects "
              f"{' '.join(DATASETS[name])}; {time.perf_counter() - t0:.0f} s")
        print(res.text)
        if sp_cols:
            print("\nSP copies, mean relative L2 distance between the 4 selector/head copies:")
            print(summ.dropna(subset=sp_cols)[["variant", "seed", *sp_cols]].to_string(index=False))
        if rw:
            print("\nRW weight of the planted mislabeled train images (audit of each seed):")
            for r in rw:
                print(f"  seed {r['seed']}: {r['n_mislabeled']} images, mean weight "
                      f"{r['mean_weight_mislabeled']:.3f} (others {r['mean_weight_other']:.3f}); "
                      f"rules {r['rules_mislabeled']}")
        from bddoia_tools.pipelines.ablate import summarise

        s = summarise(res.table, res.images, cfg.n_bootstrap).set_index("variant")
        if "all" in s.index:
            lo = s.loc["all", "ci_lo_action_F1all"]
            hi = s.loc["all", "ci_hi_action_F1all"]
            ok = lo > 0 if name == "noisy" else hi >= 0
            bar = "CI lower bound > 0" if name == "noisy" else "CI includes or exceeds 0"
            print(f"\nbar ({name}, all - control, action F1all: {bar}): "
                  f"{'PASS' if ok else 'MISS'} ({s.loc['all', 'delta_action_F1all']:+.3f} "
                  f"[{lo:+.3f}, {hi:+.3f}])")
        if name == "noisy":
            print("\n" + rescore_clean_test(out, splits, a.work / name / "synth",
                                            cfg.n_bootstrap))
        report[name] = {"seconds": time.perf_counter() - t0, "rw_mislabeled": rw,
                        "text": res.text}
    print(f"\ntotal {time.perf_counter() - t_all:.0f} s")
    (a.work / "bench_phase2.json").write_text(json.dumps(report, indent=2, default=str))


if __name__ == "__main__":
    main()
