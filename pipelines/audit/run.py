"""The I/O edge of the audit: read splits, manifest and clean report, run the model, write tables."""

from __future__ import annotations

import logging
import re
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bddoia_tools.atomic import new_temp_dir
from bddoia_tools.audit_parts import (  # noqa: F401 (re-exported)
    _SHARD_MARKER,
    ESTIMATE_KEY,
    AuditCompleteness,
    audit_completeness,
    shard_command,
)
from bddoia_tools.errors import CheckpointError, ConfigError, ManifestError, OutputExistsError
from bddoia_tools.labels import DEFAULT_LABEL_MAP, N_ACTIONS, label_matrix
from bddoia_tools.locking import output_lock
from bddoia_tools.outputs import begin_outputs, check_out, commit_outputs
from bddoia_tools.pipelines import crossfit as CF
from bddoia_tools.pipelines.audit.ambiguity import duplicate_conflicts, inconsistent_label_flags
from bddoia_tools.pipelines.audit.assemble import AuditTables, audit_scored, pred_to_scored
from bddoia_tools.pipelines.audit.augment import VariantScorer
from bddoia_tools.pipelines.audit.config import AuditConfig
from bddoia_tools.pipelines.audit.external import NO_SEARCH_NOTICE, read_predictions, unused_notice
from bddoia_tools.pipelines.audit.schema import SCHEMAS, TABLES
from bddoia_tools.pipelines.audit.scorer import (
    CheckpointModel,
    Predictor,
    default_scorer_factory,
    model_predictor,
)
from bddoia_tools.pipelines.audit.scores import ScoredSplit, score_split
from bddoia_tools.pipelines.dynamics import Dynamics, training_dynamics
from bddoia_tools.pipelines.run_dynamics import load_run_dynamics
from bddoia_tools.rules import Rule, as_rules, learn_rules, read_report_rules
from bddoia_tools.schema import AUDIT_DB_FILE, CLEAN_REPORT_FILE, MANIFEST_FILE, SPLITS
from bddoia_tools.sharding import shard_mask
from bddoia_tools.tables import (
    hash_files,
    provenance,
    read_table,
    sweep_stale_temps,
    write_json_atomic,
    write_parquet,
)


def part_name(shard: tuple[int, int]) -> str:
    return f"part-{shard[0]}-of-{shard[1]}.parquet"


# ------------------------------------------------------------------ completeness
# shard markers and AuditCompleteness live in bddoia_tools/audit_parts.py (read by the
# database build and the report without the audit's heavy imports)


def shard_files(shard: tuple[int, int]) -> list[str]:
    """The files one shard writes, relative to AUDIT/."""
    part = part_name(shard)
    return [f"{t}/{part}" for t in TABLES] + [f"config/{part.replace('.parquet', '.json')}"]


# ----------------------------------------------------------------------------- the edge: run_audit

@dataclass(frozen=True)
class AuditResult:
    """What :func:`run_audit` wrote and a few counts for the summary line."""

    out: Path
    files: dict[str, Path]
    rows: dict[str, int]
    thresholds: dict[str, float]
    notices: tuple[str, ...]
    seconds: float
    estimated_label_errors: dict[str, int] = field(default_factory=dict)  # per split


def labels_of(df: Any, split: str) -> np.ndarray:
    """``(N, 25)`` labels of split-table rows."""
    return label_matrix(df["actions"], df["reasons"], f"{split} split table")


def _split_tables(splits_dir: Path, names: Sequence[str]) -> dict[str, Any]:
    if not splits_dir.is_dir():
        raise ManifestError(f"{splits_dir}: splits folder not found; run `bddoia splits OUT` first")
    out = {}
    for s in names:
        out[s] = read_table(splits_dir / f"{s}.parquet", f"{s} split table",
                            columns=("split", "file_name", "actions", "reasons"))
        if not len(out[s]):
            others = ",".join(n for n in names if n != s)
            raise ManifestError(f"{splits_dir / f'{s}.parquet'}: the {s} split is empty; audit "
                                + (f"the others (--splits {others})" if s != "val" else
                                   "fits its thresholds on val: re-split with a larger val ratio, "
                                   "or fix --u-threshold and --h-threshold and leave val out of "
                                   "--splits"))
    return out


def _default_manifest(splits_dir: Path) -> Path:
    return splits_dir.parent / MANIFEST_FILE


# Every top-level name an audit (any shard) writes: never foreign to another shard of it.
AUDIT_NAMES = frozenset((*TABLES, "config", AUDIT_DB_FILE, f"{AUDIT_DB_FILE}.wal"))


def _check_outputs(out: Path, shard: tuple[int, int], force: bool) -> None:
    """Refuse to clobber this shard's parts; refuse (or with --force remove) other layouts.

    A folder holding files no bddoia command wrote is refused without ``force`` (with it they
    are left alone), as by every other command.
    """
    check_out(out, command="audit", force=force, own=AUDIT_NAMES)
    name = part_name(shard)
    for t in TABLES:
        d = out / t
        if not d.is_dir():
            continue
        if (d / name).exists() and not force:
            raise OutputExistsError(f"{d / name} exists; pass --force to overwrite it or "
                                    "choose another --out")
        for other in sorted(d.glob("part-*-of-*.parquet")):
            m = re.fullmatch(r"part-(\d+)-of-(\d+)\.parquet", other.name)
            if m and int(m.group(2)) != shard[1]:
                if not force:
                    raise OutputExistsError(
                        f"{other} belongs to a {m.group(2)}-way sharded audit, this run writes "
                        f"{shard[1]} shard(s); pass --force to replace it or choose another --out")
                other.unlink()
    if force:  # the markers of a replaced layout go with its parts
        for m in sorted(out.glob(".bddoia-audit-part-*-of-*.json")):
            mm = _SHARD_MARKER.fullmatch(m.name)
            if mm and int(mm.group(3)) != shard[1]:
                m.unlink()


def _cross_fitted(config: AuditConfig, ckpt: CheckpointModel, train: ScoredSplit,
                  notices: list[str], say: Callable[[str], None] | None,
                  train_run: CF.TrainRun | None) -> ScoredSplit:
    """The train rows scored out of fold (``--folds K``), with their training dynamics.

    The folds and fold models cover the whole train split, whatever the shard (so the shards'
    union equals the unsharded audit); the shard then keeps its rows.
    """
    from bddoia_tools.pipelines import predict as P  # lazy: torch

    log = logging.getLogger("bddoia.audit")
    model, cfg = ckpt.get()
    fit = CF.checkpoint_fit_config(cfg, config.device)
    full = read_table(config.splits_dir / "train.parquet", "train split table")
    names = [str(f) for f in full["file_name"]]
    if "group_id" in full.columns and full["group_id"].notna().all():
        groups = [str(g) for g in full["group_id"]]
    else:
        cols = [full[c].tolist() for c in ("source_video_id", "dup_group") if c in full.columns]
        groups = CF.group_keys(names, *cols)
    folds = CF.assign_folds(groups, config.folds, seed=fit.seed)
    cache = config.cache_dir or P.default_cache_dir(config.splits_dir)

    def report(line: str) -> None:
        if say is not None:  # the CLI's status line (stderr and the log file): once
            say(line)
        else:
            log.info(line)

    if model.extractor.frozen:
        data, _, source = P.split_source(model, cfg, config.splits_dir, "train", cache_dir=cache,
                                         device=config.device, rows=full)
        # the workers' copy of the features: a temp folder in OUT (swept if this run is killed)
        cf = CF.crossfit_features(CF.fold_model_factory(model, cfg), source, folds, fit,
                                  file_names=names, record_dynamics=True, report=report,
                                  work_dir=config.out)
        y = data.y
    else:
        if train_run is None:
            raise ConfigError(f"{config.checkpoint}: its backbone is trained, so --folds trains "
                              "whole fold models and needs a trainer (run_audit(..., train_run=); "
                              "`bddoia audit` passes one)")
        # the fold runs live in a toolkit temp folder (swept if this run is killed)
        tmp = new_temp_dir(config.out / "folds")
        try:
            cf = CF.crossfit_checkpoint_runs(config.checkpoint, cfg, config.splits_dir, full,
                                             folds, tmp, train_run, cache_dir=cache,
                                             device=config.device,
                                             batch_size=config.batch_size, report=report)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        y = labels_of(full, "train")
    pos = {f: i for i, f in enumerate(names)}
    rows = np.array([pos[str(f)] for f in train.file_name], dtype=np.int64)
    oof = score_split("train", train.file_name, train.y, cf.alpha[rows], cf.beta[rows])
    dyn = None
    if cf.dyn_alpha is not None:
        d = training_dynamics(cf.dyn_alpha, cf.dyn_beta, y)
        dyn = Dynamics(*(getattr(d, f)[rows] for f in ("confidence", "variability",
                                                        "correctness", "aum",
                                                        "expected_entropy", "n_records")))
    notices.append(f"train scored out of fold: {config.folds} group-aware folds, fold models "
                   f"trained {fit.epochs} epochs each ({sum(cf.seconds):.1f}s); val/test: the "
                   "checkpoint itself")
    return replace(oof, fold=folds[rows].astype(np.int16), dynamics=dyn)


def run_audit(
    config: AuditConfig,
    *,
    predictor: Predictor | None = None,
    scorer_factory: Callable[[str, Any, Any], VariantScorer] | None = None,
    progress: Callable | None = None,
    say: Callable[[str], None] | None = None,
    train_run: CF.TrainRun | None = None,
) -> AuditResult:
    """Audit a checkpoint on the splits and write the six tables (Parquet parts).

    The database over them (``bddoia_tools.reports.db.build_database``) is built by the composer that calls
    this (``bddoia audit``, the demo), which keeps pipelines below reports.

    The output folder is locked while the audit runs (one lock per shard, so the shards of one
    audit may write into one folder at once, but a second run of the same shard is refused).

    Args:
        config: the resolved configuration.
        predictor: returns predictions for a split table (default: ``bddoia_tools.pipelines.predict.predict``
            on the checkpoint; tests pass synthetic ones).
        scorer_factory: ``(split, split_table, predictions) -> VariantScorer`` for the search
            (default: the checkpoint's model through ``bddoia_tools.pipelines.predict.predict_images`` and
            ``bddoia_tools.pipelines.data.apply_transform``).
        progress: optional progress wrapper.
        say: receives progress lines for people (cross-fitting's estimate and one line per fold).
        train_run: trains one whole fold model (``--folds`` with a trainable backbone; see
            :data:`bddoia_tools.pipelines.crossfit.TrainRun`).

    Raises:
        BddoiaError subclasses for unusable inputs (missing splits, a BCE checkpoint, existing
        outputs without ``force``).
    """
    i, n = config.shard
    with output_lock(config.out, "audit", name=f".bddoia-audit-{i}-of-{n}.lock"):
        return _run_audit(config, predictor=predictor, scorer_factory=scorer_factory,
                          progress=progress, say=say, train_run=train_run)


def _check_config(config: AuditConfig, predictor: Predictor | None) -> None:
    """Refuse configurations that cannot run (before anything is read)."""
    config.rules.validate()
    if config.predictions is None and not (config.checkpoint and config.checkpoint.is_file()) \
            and predictor is None:
        raise CheckpointError(f"{config.checkpoint}: checkpoint not found")
    if config.folds and config.predictions is not None:
        raise ConfigError(f"--folds {config.folds} with --predictions: cross-fitting retrains the "
                          "model, and a predictions file has none; cross-fit where you trained it "
                          "and bring out-of-fold predictions, or leave --folds out")
    if config.folds and (config.folds < 2 or "train" not in config.splits):
        raise ConfigError(f"--folds {config.folds}: cross-fitting needs at least 2 folds and the "
                          "train split among --splits (leave --folds out to score in-sample)")
    bad = [s for s in config.splits if s not in SPLITS]
    if bad or not config.splits:
        raise ConfigError(f"--splits {','.join(config.splits)}: choose from {', '.join(SPLITS)}")


def _read_manifest(config: AuditConfig, notices: list[str]) -> tuple[Path, Any]:
    """``(manifest path, manifest DataFrame or None)``."""
    manifest_path = config.manifest or _default_manifest(config.splits_dir)
    manifest = None
    if manifest_path.is_file():
        manifest = read_table(manifest_path, "manifest",
                              columns=("split", "file_name", "dup_group", "keep", "actions",
                                       "reasons"))
    elif config.manifest is not None:
        raise ManifestError(f"{manifest_path}: manifest not found; pass the `bddoia clean` "
                            "output's manifest.parquet to --manifest")
    else:
        notices.append(f"{manifest_path}: no manifest; duplicate conflicts and clean flags skipped")
    return manifest_path, manifest


def _score_splits(config: AuditConfig, tables: Mapping[str, Any], load: Sequence[str],
                  predictor: Predictor, to_scored: Callable[[str, Any], ScoredSplit],
                  need_val: bool, step: Callable[[str], None]
                  ) -> tuple[dict[str, ScoredSplit], ScoredSplit | None, dict[str, Any],
                             dict[str, Any]]:
    """Run the predictor on each split's rows (this shard's; all of val when it fits the
    thresholds of a sharded audit), saying each split's start to ``step``. Returns
    ``(scored, val_full, row_tables, preds)``."""
    scored: dict[str, ScoredSplit] = {}
    val_full: ScoredSplit | None = None
    row_tables: dict[str, Any] = {}
    preds: dict[str, Any] = {}
    for split in load:
        df = tables[split]
        mask = shard_mask(split, df["file_name"].tolist(), config.shard)
        sub = df[mask].reset_index(drop=True)
        want_full = split == "val" and need_val and config.shard[1] > 1
        step(f"scoring {split}: {len(df if want_full else sub)} images")
        pred = predictor(split, df if want_full else sub)
        s = to_scored(split, pred)
        expect = (df if want_full else sub)["file_name"].astype(str).tolist()
        if [str(f) for f in s.file_name] != expect:
            raise CheckpointError(f"{split}: predictions are not in the order of the split "
                                  "table; the predictor must keep the table's row order")
        y_table = labels_of(df if want_full else sub, split)
        if not np.array_equal(y_table, s.y):
            raise CheckpointError(f"{split}: predicted rows carry other labels than the "
                                  "split table")
        if want_full:
            val_full = s
            s = s.take(mask)
        elif split == "val":
            val_full = s
        if split in config.splits:
            scored[split] = s
            row_tables[split] = sub
            preds[split] = pred
    return scored, val_full, row_tables, preds


def _main_run_dynamics(config: AuditConfig, train: ScoredSplit,
                       notices: list[str]) -> ScoredSplit:
    """The in-sample train rows with the training dynamics of the checkpoint's own run
    (``RUN/dynamics.npz`` beside it), where the run recorded them."""
    if config.checkpoint is None or not Path(config.checkpoint).is_file():
        return train
    dyn = load_run_dynamics(Path(config.checkpoint).parent)
    if dyn is None:
        notices.append(f"{Path(config.checkpoint).parent}: no training dynamics recorded; the "
                       "fused score goes without them")
        return train
    pos = {key: i for i, key in enumerate(dyn.keys)}
    rows = np.array([pos.get((train.split, str(f)), -1) for f in train.file_name], np.int64)
    a = np.full((dyn.epochs, train.n, train.y.shape[1]), np.nan)
    b = np.full_like(a, np.nan)
    ok = rows >= 0
    a[:, ok], b[:, ok] = dyn.alpha[:, rows[ok]], dyn.beta[:, rows[ok]]
    notices.append(f"training dynamics of the checkpoint's run: {dyn.epochs} epochs, "
                   f"{int(ok.sum())} of {train.n} train rows")
    return replace(train, dynamics=training_dynamics(a, b, train.y))


def _consistency_rules(report_rules: list[Rule], scored: Mapping[str, ScoredSplit],
                       tables: Mapping[str, Any], codes: Sequence[str],
                       notices: list[str]) -> list[Rule]:
    """The clean report's rules, with the rules learned from the audited train labels with
    the model's p as a check (so that label noise does not unlearn them)."""
    rules = list(report_rules)
    if "train" in scored:
        t = scored["train"]
        learned = as_rules(learn_rules(t.y[:, :N_ACTIONS], t.y[:, N_ACTIONS:],
                                       p=t.scores.p), codes)
        known = {(r.if_code, r.then_code) for r in rules}
        new = [r for r in learned if (r.if_code, r.then_code) not in known]
        if new:
            notices.append(f"rules learned from the train labels with the model as a check: "
                           f"{len(new)} beside the clean report's {len(rules)}")
        rules += new
    elif not rules and "train" in tables:
        y_train = labels_of(tables["train"], "train")
        rules = as_rules(learn_rules(y_train[:, :N_ACTIONS], y_train[:, N_ACTIONS:]), codes)
        if rules:
            notices.append(f"rules learned from the train split: {len(rules)}")
    return rules


def _write_tables(config: AuditConfig, result: AuditTables, load: Sequence[str],
                  manifest_path: Path, manifest: Any, label_map: Any,
                  notices: list[str]) -> tuple[dict[str, Path], dict[str, int]]:
    """Write every table's part and the config JSON, between the shard's begin/commit markers."""
    out = config.out
    inputs = [config.predictions or config.checkpoint]
    inputs += [config.splits_dir / f"{s}.parquet" for s in load]
    if manifest is not None:
        inputs.append(manifest_path)
    meta = provenance("audit", {**config.to_dict(), "label_map": label_map.to_dict()},
                      hash_files(inputs))
    files: dict[str, Path] = {}
    rows: dict[str, int] = {}
    written = [f"{name}/{part_name(config.shard)}" for name, _t in result.items()]
    written.append(f"config/{part_name(config.shard).replace('.parquet', '.json')}")
    # this shard reads as incomplete from its first part to its last
    for d in [out, *(out / rel.split("/")[0] for rel in written)]:
        sweep_stale_temps(d)  # temps of a killed earlier run of any shard
    begin_outputs(out, shard_command(config.shard), written)
    for name, tbl in result.items():
        path = out / name / part_name(config.shard)
        write_parquet(path, tbl, meta=meta, schema=SCHEMAS[name])
        files[name] = path
        rows[name] = tbl.num_rows
    # out resolved: it is the base a moved audit finds its inputs again from
    info = {"config": {**config.to_dict(), "out": str(config.out.resolve())}, "manifest": str(manifest_path.resolve())
            if manifest is not None else None, "splits_dir": str(config.splits_dir.resolve()),
            "rows": rows, "notices": notices, "label_map": label_map.to_dict(),
            ESTIMATE_KEY: dict(result.estimated_label_errors)}
    write_json_atomic(out / written[-1], info)
    commit_outputs(out, shard_command(config.shard), written)
    return files, rows


def _run_audit(
    config: AuditConfig,
    *,
    predictor: Predictor | None,
    scorer_factory: Callable[[str, Any, Any], VariantScorer] | None,
    progress: Callable | None,
    say: Callable[[str], None] | None = None,
    train_run: CF.TrainRun | None = None,
) -> AuditResult:
    t0 = time.perf_counter()
    step = say or logging.getLogger("bddoia.audit").info  # a line as each step starts
    _check_config(config, predictor)
    _check_outputs(config.out, config.shard, config.force)
    need_val = config.rules.u_threshold is None or config.rules.h_threshold is None
    load = list(dict.fromkeys([*config.splits, *(["val"] if need_val else [])]))
    tables = _split_tables(config.splits_dir, load)
    notices: list[str] = []
    manifest_path, manifest = _read_manifest(config, notices)
    report_path = config.clean_report or manifest_path.parent / CLEAN_REPORT_FILE
    # loaded once, shared by the predictor and the scorer; none with --predictions
    ckpt = CheckpointModel(config) if config.predictions is None else None
    # the checkpoint's own label map (names and groups it was trained with); a synthetic
    # predictor (tests) or a predictions file has none, so the default one
    label_map = (ckpt.get()[1]["label_map"] if predictor is None and ckpt is not None
                 else DEFAULT_LABEL_MAP)
    codes = label_map.codes
    report_rules = read_report_rules(report_path, codes, notices)

    ext = None  # bring-your-own predictions: no checkpoint, no network (external.py)
    to_scored, audit_rules = pred_to_scored, config.rules
    if config.predictions is not None:
        ext = read_predictions(config.predictions, wanted={  # only these rows are kept
            (s, str(f)) for s, df in tables.items() for f in df["file_name"]})
        notices.extend(ext.notices)
        if note := unused_notice(ext, tables):
            notices.append(note)
        predictor, to_scored, audit_rules = ext.predictor, ext.to_scored, ext.rules(config.rules)
    else:
        predictor = predictor or model_predictor(config, ckpt)
    scored, val_full, row_tables, preds = _score_splits(config, tables, load, predictor,
                                                        to_scored, need_val, step)
    if config.folds and "train" in scored:
        scored["train"] = _cross_fitted(config, ckpt, scored["train"], notices, say, train_run)
    elif "train" in scored and predictor is not None and ckpt is not None:
        scored["train"] = _main_run_dynamics(config, scored["train"], notices)
    rules = _consistency_rules(report_rules, scored, tables, codes, notices)
    scorer = None
    if config.augment and "train" in scored and ext is not None:
        notices.append(NO_SEARCH_NOTICE)
    elif config.augment and "train" in scored:
        factory = scorer_factory or default_scorer_factory(config, ckpt)
        scorer = factory("train", row_tables["train"], preds["train"])
    step("fusing the evidence" + (" and searching augmentations of the uncertain train images"
                                  if scorer is not None else ""))
    result = audit_scored(
        scored, audit_rules, val=val_full, label_map=label_map,
        conflicts=duplicate_conflicts(manifest, codes),
        consistency_rules=rules, flagged_inconsistent=inconsistent_label_flags(manifest),
        scorer=scorer, augment_batch_size=config.augment_batch_size, progress=progress)
    if ext is not None:
        result = ext.finish(result)
    step(f"writing the tables to {config.out}")
    files, rows = _write_tables(config, result, load, manifest_path, manifest, label_map,
                                notices)
    thr = {r["name"]: r["value"] for r in result.thresholds.to_pylist()}
    return AuditResult(out=config.out, files=files, rows=rows, thresholds=thr,
                       notices=tuple(notices), seconds=time.perf_counter() - t0,
                       estimated_label_errors=dict(result.estimated_label_errors))
