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

Bar (issue 13): on the noisy set "all" beats the control on action F1all with the CI's lower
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


def clean_test_splits(splits: Path, synth: Path) -> tuple[Path, int]:
    """``splits``' sibling ``splits_clean_test/``: train and val as they are, test with every
    planted label error of ``synth/truth.json`` undone (matched by file name, since ``bddoia
    splits`` re-splits records). Returns the folder and the number of test images changed."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from bddoia_tools.labels import N_ACTIONS

    truth = json.loads((synth / "truth.json").read_text())
    clean = {e["file_name"]: e["clean"] for e in truth.get("label_noise", [])}
    dest = splits.parent / "splits_clean_test"
    dest.mkdir(exist_ok=True)
    for name in ("train.parquet", "val.parquet"):
        (dest / name).write_bytes((splits / name).read_bytes())
    t = pq.read_table(splits / "test.parquet")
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
    pq.write_table(t, dest / "test.parquet")
    return dest, changed


def rescore_clean_test(ablate_out: Path, splits: Path, synth: Path, n_boot: int = 2000) -> str:
    """The ablation's table and CI again, every run's best checkpoint scored on clean test
    labels (:func:`clean_test_splits`); returns the printed text."""
    import pandas as pd

    from pipelines.ablate import PHASE1, AblateConfig, _evaluate, format_tables, summarise

    dest, changed = clean_test_splits(splits, synth)
    cfg = AblateConfig(splits_dir=dest, out=ablate_out)
    rows, images = [], []
    for sd in sorted(ablate_out.glob("seed*")):
        seed = int(sd.name[4:])
        for run in sorted(p for p in sd.iterdir() if (p / "summary.json").is_file()):
            best = json.loads((run / "summary.json").read_text())["best_checkpoint"]
            metrics, img = _evaluate(cfg, best)
            variant = PHASE1 if run.name == "phase1" else run.name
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
    from bddoia_tools.synth import load_truth
    from pipelines.train import read_phase2_table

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
    from pipelines import audit as A
    from pipelines.ablate import AblateConfig, _phase1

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
                                  augment=False, folds=a.folds, rules=rules, force=True))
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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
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
    ap.add_argument("--ablate-dir", type=Path, default=None,
                    help="--rescore-clean-test: the ablation folder (default WORK/noisy/ablate)")
    ap.add_argument("--data-seed", type=int, default=0, help="synth seed of the data sets (another "
                    "seed gives another data set, e.g. to tune a setting away from the one "
                    "reported; use another --work)")
    a = ap.parse_args()
    from pipelines.ablate import AblateConfig, run_ablation

    if a.rescore_clean_test:
        splits = prepare(a.work, "noisy", a.n, a.size, a.data_seed)
        print(rescore_clean_test(a.ablate_dir or a.work / "noisy" / "ablate", splits,
                                 a.work / "noisy" / "synth"))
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
        from pipelines.ablate import summarise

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
