"""Training, phase 1 and phase 2 (docs/MODEL.md), on one process or under ``torchrun``.

Phase 1: the EDL (or BCE) model from scratch, optional conventional AG, Adam lr 1e-3, wd 1e-4,
lr x0.1 every 10 epochs, early stopping on validation loss or AUC.
Phase 2: from the best phase-1 weights (``init``), lr 1e-5, wd 1e-6, decay every 5 epochs, with
any of SP (``separate_selectors``), RW (``reweight`` table) and AG (``augment_table``).

Outputs in ``out``: ``config.json`` (the resolved config), ``metrics.parquet`` (one row per
epoch), ``best.pt`` and ``last.pt`` (atomic), and for an evidential head ``dynamics.npz`` (the
Beta parameters of every train row in each epoch's training pass,
:mod:`bddoia_tools.pipelines.run_dynamics`), all re-written after each epoch. ``resume``
continues from ``last.pt`` with identical results to an uninterrupted run.

``last.pt`` is the commit point of an epoch: it carries every metrics row so far. The dynamics
are written just before it, ``best.pt`` and ``metrics.parquet`` after it; all three are
re-derived from it on ``--resume`` (the dynamics cut to its epochs), so a run killed between any
two writes resumes with every epoch exactly once. The folder's marker ``.bddoia-train.json``
(:mod:`bddoia_tools.outputs`) says ``"complete": false`` until the run ends; readers of its
checkpoints refuse them until then.

:func:`_train` runs the steps: build the model, build the sources, build the optimiser, resume,
then per epoch run the training steps, validate, score, re-audit (``--audit-every``,
:mod:`bddoia_tools.pipelines.reaudit`) and save the epoch.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bddoia_tools.errors import CheckpointError, ConfigError, OutputExistsError
from bddoia_tools.labels import N_LABELS, load_label_map
from bddoia_tools.locking import LOCK_NAME, output_lock
from bddoia_tools.model.config import ModelConfig, label_route
from bddoia_tools.model.registry import create_model
from bddoia_tools.outputs import begin_outputs, commit_outputs, file_sha256, marker_path
from bddoia_tools.parallel import (
    ThreadPlan,
    available_cpus,
    others_load,
    plan_threads,
    set_opencv_threads,
)
from bddoia_tools.pipelines import metrics as M
from bddoia_tools.pipelines.distributed import (
    Dist,
    all_sum,
    all_sum_arrays,
    any_flag,
    barrier,
    init_distributed,
)
from bddoia_tools.pipelines.reaudit import fold_refit, reaudit
from bddoia_tools.pipelines.run_dynamics import (
    DYNAMICS_FILE,
    EpochRecorder,
    RunDynamics,
    load_run_dynamics,
    save_run_dynamics,
)
from bddoia_tools.pipelines.train_config import (  # noqa: F401 (re-exported: the config of train())
    ARCH_FIELDS,
    MONITORS,
    PHASE_DEFAULTS,
    RESUME_FREE,
    TrainConfig,
    load_config_file,
    read_phase2_table,
    tuple_or,
)
from bddoia_tools.progress import format_duration, printed, progress
from bddoia_tools.tables import (
    hash_files,
    provenance,
    sweep_stale_temps,
    write_json_atomic,
    write_parquet,
)

log = logging.getLogger("bddoia.train")


def log_epoch(row: dict, epochs: int, epoch_seconds: list[float]) -> str:
    """Log (INFO) and return the one plain line a person reads per epoch, with or without a TTY.

    ``epoch 3/30 (phase 1): train_loss 0.4123 val_loss 0.3988 val_auc 0.8123 action F1all 0.712
    explanation F1all 0.455 * | 12.3s, ETA 5m22s`` -- ``*`` marks a new best; the ETA assumes every
    remaining epoch runs (early stopping can end sooner) at the mean epoch time so far.
    """
    done = int(row["epoch"]) + 1
    eta = float(np.mean(epoch_seconds)) * max(epochs - done, 0) if epoch_seconds else 0.0
    line = (f"epoch {done}/{epochs} (phase {row['phase']}): train_loss {row['train_loss']:.4f} "
            f"val_loss {row['val_loss']:.4f} val_auc {row['val_auc']:.4f} "
            f"action F1all {row['val_action_F1all']:.3f} "
            f"explanation F1all {row['val_reason_F1all']:.3f}{' *' if row.get('best') else ''}"
            f" | {epoch_seconds[-1] if epoch_seconds else 0.0:.1f}s, ETA {format_duration(eta)}")
    log.info(line)
    return line


@dataclass
class RunSummary:
    """What a run did; also written as ``out/summary.json``."""

    out: str
    best_checkpoint: str
    last_checkpoint: str
    epochs_completed: int
    best_epoch: int
    monitor: str
    best_score: float
    stopped_early: bool
    seconds: float
    train_images_per_s: float
    cached_features: bool
    train_images: int
    val: dict = field(default_factory=dict)  # validation metrics at the best epoch


# ----------------------------------------------------------------------------- CPU use
def _note(msg: str) -> None:
    """A line for the person waiting (stderr, rank 0 only)."""
    if int(os.environ.get("RANK", "0")) == 0:
        printed(msg)


def configure_threads(cfg: TrainConfig) -> ThreadPlan:
    """Size torch's and OpenCV's pools and the decode workers from the CPUs this process has
    (affinity, cgroup quota, its share under ``torchrun``) and the load beside it; the user's
    ``torch_threads`` / ``threads`` win when given (oversubscribed intra-op threads spin on a
    shared CPU)."""
    import torch

    local = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    plan = plan_threads(torch_threads=cfg.torch_threads, decode_workers=cfg.threads,
                        cpus=max(1, available_cpus() // local))
    torch.set_num_threads(plan.torch_threads)
    # only possible before torch's first parallel work in this process
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(plan.interop_threads)
    set_opencv_threads(plan.opencv_threads)
    return plan


def replan_threads(cfg: TrainConfig, plan: ThreadPlan, world: int = 1) -> ThreadPlan | None:
    """Before an epoch: torch's intra-op threads for the load *now*, when the user left them to
    us (``--torch-threads 0``) on a CPU run of one process; the new plan, or None if unchanged.

    The plan made at start goes stale when other work starts or stops beside a long run, and
    intra-op threads that wait on a core another process holds spin at every barrier.
    Re-planning costs a 0.1 s load sample.
    """
    import torch

    if cfg.torch_threads or not str(cfg.device).startswith("cpu") or world > 1:
        return None
    new = plan_threads(torch_threads=0, decode_workers=plan.decode_workers, cpus=plan.cpus,
                       others=others_load(0.1))
    if new.torch_threads == torch.get_num_threads():
        return None
    torch.set_num_threads(new.torch_threads)
    return new


def _fmt_s(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else (f"{s / 60:.0f} min" if s < 7200 else f"{s / 3600:.1f} h")


def estimate_line(cfg: TrainConfig, s_per_batch: float, batches: int, measured: int) -> str:
    """The time a run will take, from the first batches, and what makes it finish sooner."""
    per_epoch = s_per_batch * batches
    total = per_epoch * cfg.epochs
    msg = (f"estimate: {_fmt_s(per_epoch)} per epoch of training steps x {cfg.epochs} epochs "
           f"= {_fmt_s(total)} (measured on {measured} batches; validation extra)")
    if total > 3600 and cfg.device == "cpu":
        w, h = cfg.image_size
        small = (320, 184)
        ratio = (w * h) / (small[0] * small[1])
        hint = f" --image-size {small[0]}x{small[1]} (~{ratio:.0f}x fewer pixels)" if ratio > 1.5 else ""
        msg += (f"; on this CPU that is long: to finish sooner use{hint} --epochs "
                f"{max(1, int(3600 // max(per_epoch, 1e-9)))} or --device cuda")
    return msg


# ----------------------------------------------------------------------------- helpers
def _rng_state() -> dict:
    import torch

    return {"torch": torch.get_rng_state()}


def _set_rng_state(state: dict | None) -> None:
    import torch

    if state and "torch" in state:
        torch.set_rng_state(state["torch"])


def _val_auc(y: np.ndarray, p: np.ndarray) -> float:
    """Mean AUROC of ``p`` over labels with both classes present in ``y``."""
    vals = [M.roc_auc(y[:, j], p[:, j]) for j in range(y.shape[1])
            if 0 < y[:, j].sum() < len(y)]
    return float(np.mean(vals)) if vals else float("nan")


def _prepare_out(out: Path, cfg: TrainConfig) -> None:
    if cfg.resume:
        return  # _load_last checked what there is to resume
    if out.exists() and any(p.name != LOCK_NAME for p in out.iterdir()) and not cfg.force:
        raise OutputExistsError(f"{out} exists and is not empty; pass --force to overwrite it, "
                                "--resume to continue it, or choose another --out")
    # the folder itself is made by output_lock, which removes it again if the run fails early
    for name in TRAIN_FILES[1:]:
        (out / name).unlink(missing_ok=True)


def _load_last(cfg: TrainConfig) -> dict:
    """``last.pt`` of the run ``--resume`` continues, checked against ``cfg`` before anything
    is built or cached.

    Raises:
        CheckpointError: no ``last.pt``; one of another layout (re-run); other options.
    """
    from bddoia_tools.model.checkpoint import load_checkpoint

    path = Path(cfg.out) / "last.pt"
    if not path.is_file():
        raise CheckpointError(f"{path} not found; nothing to resume (drop --resume)")
    last = load_checkpoint(path, require_complete_output=False)
    saved, mine = last["train_config"], cfg.to_dict()
    lacking = sorted(set(mine) - set(saved))
    if lacking or "metrics_rows" not in last["extra"]:
        raise CheckpointError(f"{path}: written by another version of bddoia (it lacks "
                              f"{', '.join(lacking) or 'the metrics rows'}); it cannot be "
                              "resumed: re-run the training without --resume (--force)")
    diff = [f"{k}: {saved[k]!r} vs {mine[k]!r}" for k in sorted(mine)
            if k not in RESUME_FREE and saved[k] != mine[k]]
    if diff:
        raise CheckpointError(f"{path}: the run was made with other options: " + "; ".join(diff)
                              + ". Resume with the same options (only "
                              + ", ".join(sorted(RESUME_FREE - {"resume", "force"}))
                              + " may change)")
    return last


def _repair_after_resume(out: Path, last: dict, rows: list[dict]) -> None:
    """Make ``best.pt`` and ``metrics.parquet`` agree with ``last.pt`` (the commit point).

    A run killed after writing ``last.pt`` of an improving epoch may not have written that
    epoch's ``best.pt``: the weights are ``last.pt``'s own, so it is written from them.
    (``metrics.parquet`` is rewritten from the rows ``last.pt`` carries by the caller.)"""
    from bddoia_tools.model.checkpoint import best_from_last, load_checkpoint

    ex = last["extra"]
    if int(ex.get("best_epoch", -1)) == int(last["epoch"]):
        best = out / "best.pt"
        have = load_checkpoint(best, require_complete_output=False)["epoch"] \
            if best.is_file() else None
        if have != last["epoch"]:
            best_from_last(last, best)


# ----------------------------------------------------------------------------- train
def fold_run(train_config: dict) -> str:
    """One whole fold model of an out-of-fold audit with a trainable backbone (the
    ``train_run`` of :func:`bddoia_tools.pipelines.audit.run_audit`): a ``bddoia train`` run of the audited
    recipe on the other folds; returns its best checkpoint."""
    return train(TrainConfig.from_mapping(train_config, "fold run")).best_checkpoint


def train(config: TrainConfig, *, on_epoch=None, on_start=None) -> RunSummary:
    """Train one run (see the module docstring), holding ``out``'s lock on rank 0.

    Args:
        config: the run's options; ``resolved()`` is applied here.
        on_epoch: optional callback ``fn(epoch, row)`` after each completed epoch (tests use it
            to simulate an interruption).
        on_start: optional callback ``fn(model)`` with the weights the first step starts from
            (after ``init`` and resume are loaded); ``bddoia ablate`` fingerprints them.

    Raises:
        ConfigError, ManifestError, CheckpointError, OutputExistsError, LockError: with what to
        fix.
    """
    from bddoia_tools.model.checkpoint import load_checkpoint  # lazy: torch

    init_ckpt = load_checkpoint(config.init) if config.init else None  # the one load of --init
    config.resolved(init_ckpt["model_config"] if init_ckpt else None)  # fail before touching out
    if int(os.environ.get("RANK", "0")) != 0:
        return _train(config, on_epoch, init_ckpt, on_start)
    out = Path(config.out)
    _prepare_out(out, config)
    with output_lock(out, "train"):
        sweep_stale_temps(out)  # temps of a killed earlier run (never a live one's)
        begin_outputs(out, "train", TRAIN_FILES)
        try:
            summary = _train(config, on_epoch, init_ckpt, on_start)
        except BaseException:
            if not any((out / f).exists() for f in TRAIN_FILES):  # failed before any output:
                marker_path(out, "train").unlink(missing_ok=True)  # the folder goes too
            raise
        commit_outputs(out, "train", [f for f in TRAIN_FILES if (out / f).is_file()])
        return summary


#: What ``bddoia train`` writes into ``out`` (its owned files; ``audit/`` of --audit-every aside).
TRAIN_FILES = ("config.json", "metrics.parquet", "best.pt", "last.pt", "summary.json",
               DYNAMICS_FILE)

#: Set to an epoch number, a run SIGKILLs itself after that epoch's first training step (the
#: interruption tests kill it at a known point instead of racing a timer).
KILL_AT_EPOCH_ENV = "BDDOIA_TEST_KILL_AT_EPOCH"


def _plain(row: dict) -> dict:
    """A metrics row of plain Python values (what ``weights_only`` loading accepts)."""
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in row.items()}


@dataclass
class _Run:
    """What the steps of one run share: its settings, data, model and optimiser."""

    cfg: TrainConfig
    dist: Dist
    device: str
    plan: ThreadPlan
    label_map: Any
    train_d: Any  # pipelines.data.SplitData
    val_d: Any
    mcfg: ModelConfig
    model: Any  # model.network.OIANet
    proposals: dict  # {"kind", "boxes", "train", "val", "cache_root"}: pipelines.features
    store_t: Any = None  # pipelines.data.ImageStore of train
    src_t: Any = None  # the train source of this epoch (rebuilt after each --audit-every)
    src_v: Any = None
    entry_rows: np.ndarray | None = None  # (len(src_t),) split row of a base entry, -1 for AG
    base_src: Any = None  # every train row once, unweighted (--audit-every)
    fold_refit: Any = None
    net: Any = None  # the model, or its DDP wrapper
    opt: Any = None
    sched: Any = None
    objective: Any = None  # the head's settings (model.heads.Objective)
    amp: Any = None  # the training steps' precision (pipelines.precision.MixedPrecision)
    kl_offset: int = 0  # phase 2 continues the KL annealing of its --init run

    @property
    def out(self) -> Path:
        return Path(self.cfg.out)


@dataclass
class _Progress:
    """Where a run stands after its committed epochs (what ``last.pt`` carries)."""

    rows: list[dict] = field(default_factory=list)
    start_epoch: int = 0
    best_score: float | None = None
    best_epoch: int = -1
    bad: int = 0
    tables: tuple = (None, None)  # the RW and AG tables the next epoch trains with
    # (epochs, N, 25) float32 Beta parameters of the train rows per epoch; None without evidence
    dyn_alpha: np.ndarray | None = None
    dyn_beta: np.ndarray | None = None


def _train(config: TrainConfig, on_epoch, init_ckpt: dict | None, on_start=None) -> RunSummary:
    t_start = time.perf_counter()
    cfg = config.resolved(init_ckpt["model_config"] if init_ckpt else None)
    last = _load_last(cfg) if cfg.resume else None  # before anything is built or cached
    plan = configure_threads(cfg)
    _note(f"threads: {plan.describe()}")
    run = _build_model(cfg, init_ckpt, plan, init_distributed(cfg.device))
    prog = _Progress(tables=(cfg.reweight, cfg.augment_table))
    if last is not None:
        ex = last["extra"]
        prog.tables = (ex.get("reweight", prog.tables[0]), ex.get("augment_table", prog.tables[1]))
    _build_sources(run, init_ckpt, prog.tables)
    _build_optimiser(run, init_ckpt)
    _start_dynamics(run, prog)
    if last is not None:
        _resume(run, last, prog)
    if on_start is not None:
        on_start(run.model)
    meta = provenance("train", cfg.to_dict(), hash_files([run.train_d.path, run.val_d.path]))
    saved_cfg = {**cfg.to_dict(), "proposals_resolved": run.proposals["kind"],
                 "boxes_resolved": str(run.proposals["boxes"]) if run.proposals["boxes"] else None}
    if run.dist.main:
        if last is not None and prog.rows:  # the rows last.pt committed, exactly once
            write_parquet(run.out / "metrics.parquet", pd.DataFrame(prog.rows), meta)
        write_json_atomic(run.out / "config.json", saved_cfg)
    kill_at = int(os.environ.get(KILL_AT_EPOCH_ENV, "-1"))
    stopped = False
    img_s, epoch_s = [], []  # images/s and wall seconds of each epoch of this process
    for epoch in range(prog.start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        if epoch > prog.start_epoch and (changed := replan_threads(cfg, run.plan, run.dist.world)):
            _note(f"threads: {changed.describe()} (the load changed; was {run.plan.torch_threads})")
            run.plan = changed
        tot, cnt = _run_epoch(run, prog, epoch, probe=epoch == prog.start_epoch,
                              kill=epoch == kill_at)
        train_s = time.perf_counter() - t0
        lr_used = run.opt.param_groups[0]["lr"]
        run.sched.step()
        val, row = _validate(run, epoch)
        row.update(lr=lr_used, train_loss=tot / max(cnt, 1.0), train_seconds=train_s,
                   train_images_per_s=cnt / max(train_s, 1e-9))
        img_s.append(row["train_images_per_s"])
        improved = _score_epoch(run, prog, row, epoch)
        if cfg.audit_every and (epoch + 1) % cfg.audit_every == 0 and epoch + 1 < cfg.epochs:
            _audit_and_rebuild(run, prog, val, epoch)
            row["train_images_next"] = len(run.src_t)
        if run.dist.main:
            _save_epoch(run, prog, row, epoch, improved, saved_cfg, meta)
        barrier(run.dist)
        epoch_s.append(time.perf_counter() - t0)
        if run.dist.main:
            log_epoch(row, cfg.epochs, epoch_s)
        if on_epoch is not None:
            on_epoch(epoch, row)
        if any_flag(run.dist, prog.bad >= cfg.patience):
            stopped = True
            break
    return _finish(run, prog, stopped, time.perf_counter() - t_start, img_s)


def _build_model(cfg: TrainConfig, init_ckpt: dict | None, plan: ThreadPlan, dist: Dist) -> _Run:
    """The splits, the model (seeded; from ``init`` when given) on its device, and the label
    map; waits until rank 0 has prepared and locked ``out``."""
    import torch

    from bddoia_tools.pipelines.data import load_split
    from bddoia_tools.pipelines.precision import MixedPrecision

    device = cfg.device
    if device.startswith("cuda") and dist.world > 1:
        device = f"cuda:{dist.local_rank}"
    label_map = load_label_map(cfg.label_map)
    if init_ckpt is not None:
        from bddoia_tools.model.checkpoint import check_label_map

        check_label_map(init_ckpt, label_map)
    barrier(dist)  # rank 0 has prepared and locked ``out``

    train_d = load_split(cfg.splits_dir, "train")
    val_d = load_split(cfg.splits_dir, "val")
    if len(train_d) == 0 or len(val_d) == 0:
        raise ConfigError(f"{cfg.splits_dir}: train and val splits must not be empty")
    det_weights = cfg.detector_weights
    if init_ckpt is not None and det_weights is None:
        det_weights = init_ckpt["model_config"].get("detector_weights")
    det_sha = None
    if cfg.model != "tiny" and det_weights is not None and Path(det_weights).is_file():
        det_sha = file_sha256(det_weights)
    mcfg = ModelConfig(
        **{f: tuple_or(getattr(cfg, k)) for k, f in ARCH_FIELDS.items()},
        separate_selectors=cfg.separate_selectors, route=label_route(label_map),
        detector_weights=str(Path(det_weights).resolve()) if det_weights else None,
        detector_sha256=det_sha,
    )
    torch.manual_seed(cfg.seed)
    model = create_model(mcfg)
    if init_ckpt is not None:
        from bddoia_tools.model.checkpoint import init_weights_from

        init_weights_from(model, init_ckpt, sp_perturb=cfg.sp_perturb, seed=cfg.seed)
    model.to(device)
    return _Run(cfg, dist, device, plan, label_map, train_d, val_d, mcfg, model,
                {"det_weights": det_weights}, amp=MixedPrecision(cfg.amp, device))


def _build_sources(run: _Run, init_ckpt: dict | None, tables: tuple) -> None:
    """The proposals, the decoded-image caches, and the train/val sources (features from the
    cache for a frozen extractor); under DDP rank 0 fills each cache and the others read it."""
    from bddoia_tools.pipelines.data import ImageItems, ImageStore, base_entries
    from bddoia_tools.pipelines.features import make_proposals, resolve_proposal_kind
    from bddoia_tools.pipelines.predict import default_cache_dir

    cfg, model, dist = run.cfg, run.model, run.dist
    kind, boxes_p = resolve_proposal_kind(cfg.proposals, cfg.boxes, run.proposals["det_weights"],
                                          run.train_d.root)
    cache_root = Path(cfg.cache_dir) if cfg.cache_dir else default_cache_dir(cfg.splits_dir)
    run.proposals.update(
        kind=kind, boxes=boxes_p, cache_root=cache_root,
        train=make_proposals(model, run.train_d, kind, boxes_p, cache_root=cache_root,
                             device=run.device),
        val=make_proposals(model, run.val_d, kind, boxes_p, cache_root=cache_root,
                           device=run.device))
    run.store_t = ImageStore(run.train_d, run.mcfg.image_size)
    store_v = ImageStore(run.val_d, run.mcfg.image_size)
    # A trainable extractor (or random AG) reads pixels every epoch: decode them once into the
    # decoded-image cache; a frozen one reads the feature cache and never needs them again.
    feats_t = cfg.use_cache and model.extractor.frozen and not cfg.augment
    feats_v = cfg.use_cache and model.extractor.frozen
    if cfg.use_cache and cfg.image_cache:
        from bddoia_tools.pipelines.image_cache import attach_image_cache

        for store, feats, what in ((run.store_t, feats_t, "train"), (store_v, feats_v, "val")):
            if feats:
                continue
            for turn in ([0] if dist.world == 1 else [0, 1]):  # rank 0 fills, the others read
                if (turn == 0) == dist.main:
                    st = attach_image_cache(store, cache_root, workers=run.plan.decode_workers,
                                            desc=f"decode {what} images")
                    if st["decoded"]:
                        _note(f"image cache: decoded {st['decoded']} {what} images once in "
                              f"{st['seconds']:.1f} s ({st['reused']} already cached)")
                barrier(dist)
    items_t = _train_items(run, *tables)
    items_v = ImageItems(store_v, run.proposals["val"], base_entries(run.val_d),
                         label_map=run.label_map, threads=run.plan.decode_workers)
    run.src_t, run.src_v = _sources(run, [(items_t, "train features"),
                                          (items_v, "val features")])
    run.entry_rows = _entry_rows(items_t)
    if cfg.audit_every:
        base_items = ImageItems(run.store_t, run.proposals["train"], base_entries(run.train_d),
                                label_map=run.label_map)
        (run.base_src,) = _sources(run, [(base_items, "train features")])
        if dist.main:
            run.fold_refit = fold_refit(cfg, init_ckpt, model, run.mcfg, run.train_d,
                                         run.base_src)


def _train_items(run: _Run, rw_path, ag_path):
    """The train items: every row (weighted by the RW table) plus the AG table's variants."""
    from bddoia_tools.pipelines.data import (
        ImageItems,
        augmentation_entries,
        base_entries,
        reweight_vector,
    )

    weights = None
    if rw_path:
        weights = reweight_vector(run.train_d, read_phase2_table(rw_path, "reweighting table"),
                                  str(rw_path))
    entries = base_entries(run.train_d, weights)
    if ag_path:
        entries += augmentation_entries(run.train_d,
                                        read_phase2_table(ag_path, "augmentation table"),
                                        str(ag_path), weights)
    return ImageItems(run.store_t, run.proposals["train"], entries, label_map=run.label_map,
                      augment=run.cfg.augment, seed=run.cfg.seed,
                      threads=run.plan.decode_workers)


def _entry_rows(items) -> np.ndarray:
    """``(len(items),)`` the split row of each base entry, -1 for a fixed AG variant (the
    dynamics record each row's own training pass, not its augmented copies')."""
    return np.array([e.row if e.transform is None else -1 for e in items.entries], np.int64)


def _sources(run: _Run, items_list: list) -> list:
    """Sources for each items (rank 0 fills the cache first; the others then read it)."""
    from bddoia_tools.pipelines.features import make_source

    made: list = []
    for turn in ([0] if run.dist.world == 1 else [0, 1]):
        if (turn == 0) == run.dist.main:
            made = [make_source(run.model, it, use_cache=run.cfg.use_cache,
                                cache_root=run.proposals["cache_root"],
                                proposals_source=it.props.source, device=run.device,
                                desc=desc)[0] for it, desc in items_list]
        barrier(run.dist)
    return made


def _build_optimiser(run: _Run, init_ckpt: dict | None) -> None:
    """Adam and its StepLR schedule, the head's objective settings, the DDP wrapper."""
    import torch

    cfg, model = run.cfg, run.model
    run.objective = model.head_kind.objective_type.of(cfg)
    params = [p for p in model.parameters() if p.requires_grad]
    # fused: one kernel per step for all parameters (the update is the same Adam)
    run.opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    run.sched = torch.optim.lr_scheduler.StepLR(run.opt, step_size=cfg.lr_step,
                                                gamma=cfg.lr_gamma)
    run.net = model
    if run.dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        run.net = DistributedDataParallel(model, device_ids=[run.dist.local_rank]
                                          if run.device.startswith("cuda") else None)
    if cfg.phase == 2 and init_ckpt is not None:
        run.kl_offset = int(init_ckpt["epoch"]) + 1


def _start_dynamics(run: _Run, prog: _Progress) -> None:
    """Room for the per-epoch Beta parameters of every train row (an evidential head only)."""
    if run.model.head_kind.evidential:
        shape = (run.cfg.epochs, len(run.train_d), N_LABELS)
        prog.dyn_alpha = np.empty(shape, np.float32)  # filled epoch by epoch
        prog.dyn_beta = np.empty(shape, np.float32)


def _dynamics_keys(run: _Run) -> list[tuple[str, str]]:
    return [(run.train_d.split, f) for f in run.train_d.file_names]


def _resume(run: _Run, last: dict, prog: _Progress) -> None:
    """Continue from ``last.pt`` (the commit point): weights, optimiser, schedule, RNG, the
    early-stopping state, the metrics rows and the dynamics of its epochs."""
    from bddoia_tools.model.checkpoint import load_weights

    path = run.out / "last.pt"
    load_weights(run.model, last["state_dict"], source=str(path))
    run.opt.load_state_dict(last["optimizer"])
    run.sched.load_state_dict(last["scheduler"])
    _set_rng_state(last["rng"])
    ex = last["extra"]
    run.amp.load_state_dict(ex.get("amp_scaler"))
    prog.start_epoch = int(last["epoch"]) + 1
    prog.best_score, prog.best_epoch = ex.get("best_score"), int(ex["best_epoch"])
    prog.bad = int(ex["bad"])
    prog.rows = [dict(r) for r in ex["metrics_rows"] if int(r["epoch"]) <= last["epoch"]]
    if prog.dyn_alpha is not None and prog.start_epoch:
        dyn = load_run_dynamics(run.out)
        n = prog.start_epoch
        redo = "re-run the training without --resume (--force)"
        if dyn is None or dyn.epochs < n:
            raise CheckpointError(f"{run.out / DYNAMICS_FILE}: the training dynamics of the "
                                  f"{n} committed epochs are missing; {redo}")
        if dyn.keys != _dynamics_keys(run):
            raise CheckpointError(f"{run.out / DYNAMICS_FILE}: recorded for other train rows "
                                  f"than {run.train_d.path} holds now; {redo}")
        prog.dyn_alpha[:n], prog.dyn_beta[:n] = dyn.alpha[:n], dyn.beta[:n]
    if run.dist.main:
        _repair_after_resume(run.out, last, prog.rows)


def _run_epoch(run: _Run, prog: _Progress, epoch: int, *, probe: bool,
               kill: bool = False) -> tuple[float, float]:
    """One epoch's training steps; records each train row's Beta parameters from its forward
    pass. Returns the weighted loss sum and the item count over all processes."""
    from bddoia_tools.pipelines.data import epoch_order
    from bddoia_tools.pipelines.features import forward_batch

    cfg, dist, device, model = run.cfg, run.dist, run.device, run.model
    run.net.train()
    run.src_t.set_epoch(epoch)
    order = epoch_order(len(run.src_t), seed=cfg.seed, epoch=epoch, shuffle=True,
                        rank=dist.rank, world=dist.world)
    per_rank = max(1, cfg.batch_size // dist.world)
    rec = EpochRecorder(len(run.train_d)) if prog.dyn_alpha is not None else None
    tot, cnt = 0.0, 0
    steps = range(0, len(order), per_rank)
    # batch 0 warms up; batches 1..n_probe are timed for the estimate (first epoch only)
    n_probe = min(3, len(steps) - 1) if probe else 0
    t_probe = 0.0
    for k, s in enumerate(progress(steps, total=len(steps), desc=f"epoch {epoch}",
                                   unit="batch")):
        if n_probe and k == 1:
            t_probe = time.perf_counter()
        idx = order[s : s + per_rank]
        b = run.src_t.batch(idx)
        outp = run.amp.forward(forward_batch, run.net, b, device)  # "raw" in float32
        loss, per = model.objective(outp["raw"], b["y"].to(device), epoch + run.kl_offset,
                                    run.objective, sample_weight=b["weight"].to(device))
        run.opt.zero_grad(set_to_none=True)
        run.amp.backward_step(loss, run.opt)
        tot += float((per.detach() * b["weight"].to(device)).sum())
        cnt += len(per)
        if rec is not None:
            _record(rec, model, outp["raw"], run.entry_rows[idx])
        if kill and k == 0:
            os.kill(os.getpid(), signal.SIGKILL)
        if n_probe and k == n_probe:
            _note(estimate_line(cfg, (time.perf_counter() - t_probe) / n_probe, len(steps),
                                n_probe))
    tot, cnt = all_sum(dist, [tot, float(cnt)])
    if rec is not None:
        if dist.world > 1:
            rec.alpha, rec.beta, rec.count = all_sum_arrays([rec.alpha, rec.beta, rec.count])
        prog.dyn_alpha[epoch], prog.dyn_beta[epoch] = rec.means()
    return tot, cnt


def _record(rec: EpochRecorder, model, raw, rows: np.ndarray) -> None:
    """Add a batch's Beta parameters (from the training pass's ``raw``) to ``rec``."""
    import torch

    keep = rows >= 0  # base entries: each row's own pass
    if not keep.any():
        return
    with torch.no_grad():
        alpha, beta, _ = model.outputs(raw.detach())
    rec.add(rows[keep], alpha.double().cpu().numpy()[keep], beta.double().cpu().numpy()[keep])


def _validate(run: _Run, epoch: int) -> tuple[dict, dict]:
    """The model on the val split: ``(its outputs, the epoch's metrics row so far)``."""
    from bddoia_tools.pipelines.predict import infer

    cfg, model, val_d = run.cfg, run.model, run.val_d
    kl_epoch = epoch + run.kl_offset
    val = infer(model, run.src_v, batch_size=cfg.eval_batch_size, device=run.device,
                epoch=kl_epoch, objective=run.objective)
    u = None if val["alpha"] is None else 2.0 / (val["alpha"] + val["beta"])
    tab = M.classification_table(val_d.y, val["p"], u, label_map=run.label_map)
    row = {
        "epoch": epoch, "phase": cfg.phase, "lr": None,
        "kl_weight": model.head_kind.kl_weight(kl_epoch, cfg.kl_anneal_epochs, cfg.kl_scale),
        "train_loss": None, "val_loss": val["loss"], "val_auc": _val_auc(val_d.y, val["p"]),
        "val_action_F1all": tab["action_F1all"], "val_reason_F1all": tab["reason_F1all"],
        "val_action_mF1": tab["action_mF1"], "val_reason_mF1": tab["reason_mF1"],
        "val_auroc_u_errors": tab["auroc_u_errors"],
        "train_seconds": None, "train_images_per_s": None,
        "torch_threads": run.plan.torch_threads,  # results depend on it (float summation order)
    }
    return val, row


def _score_epoch(run: _Run, prog: _Progress, row: dict, epoch: int) -> bool:
    """Early stopping's bookkeeping for ``row``; appends it, says whether it improved."""
    score = row[run.cfg.early_stop]
    best = prog.best_score
    higher = run.cfg.early_stop == "val_auc"
    improved = best is None or (score > best if higher else score < best)
    if improved:
        prog.best_score, prog.best_epoch, prog.bad = float(score), epoch, 0
    else:
        prog.bad += 1
    row["best"] = bool(improved)
    prog.rows.append(row)
    return improved


def _audit_and_rebuild(run: _Run, prog: _Progress, val: dict, epoch: int) -> None:
    """``--audit-every``: re-compute the RW and AG tables (rank 0) and train on them next."""
    from bddoia_tools.pipelines.predict import Predictions

    val_pred = Predictions.from_outputs(run.val_d, run.proposals["val"], val, run.mcfg)
    adir = run.out / "audit" / f"epoch{epoch:03d}"
    if run.dist.main:
        reaudit(run.model, run.mcfg, run.label_map, run.train_d, run.proposals["train"],
                 run.base_src, val_pred, adir, run.device, run.cfg.eval_batch_size,
                 run.fold_refit, epoch + 1)
    barrier(run.dist)
    prog.tables = (str(adir / "reweighting.parquet"),
                   str(adir / "augmentation_candidates.parquet"))
    items_t = _train_items(run, *prog.tables)
    (run.src_t,) = _sources(run, [(items_t, "train features")])
    run.entry_rows = _entry_rows(items_t)


def _save_epoch(run: _Run, prog: _Progress, row: dict, epoch: int, improved: bool,
                saved_cfg: dict, meta: dict) -> None:
    """Write the epoch (rank 0): the dynamics, then ``last.pt`` (the commit point, with every
    metrics row), then ``best.pt`` and ``metrics.parquet``, which ``--resume`` derives from
    ``last.pt`` again if a kill stops them; ``--resume`` keeps the dynamics of the epochs
    ``last.pt`` committed."""
    from bddoia_tools.model.checkpoint import save_checkpoint

    out = run.out
    if prog.dyn_alpha is not None:
        save_run_dynamics(out / DYNAMICS_FILE,
                          RunDynamics(_dynamics_keys(run), prog.dyn_alpha[:epoch + 1],
                                      prog.dyn_beta[:epoch + 1]))
    common = {"train_config": saved_cfg, "label_map": run.label_map, "epoch": epoch,
              "metrics": {k: v for k, v in row.items() if k != "best"}}
    save_checkpoint(out / "last.pt", run.model, **common, optimizer=run.opt.state_dict(),
                    scheduler=run.sched.state_dict(), rng=_rng_state(),
                    extra={"best_score": prog.best_score, "best_epoch": prog.best_epoch,
                           "bad": prog.bad, "reweight": prog.tables[0],
                           "augment_table": prog.tables[1], "amp_scaler": run.amp.state_dict(),
                           "metrics_rows": [_plain(r) for r in prog.rows]})
    if improved:
        save_checkpoint(out / "best.pt", run.model, **common)
    write_parquet(out / "metrics.parquet", pd.DataFrame(prog.rows), meta)


def _finish(run: _Run, prog: _Progress, stopped: bool, seconds: float,
            img_s: list[float]) -> RunSummary:
    """The run's summary (written as ``summary.json`` by rank 0)."""
    out, rows = run.out, prog.rows
    final = rows[-1]["epoch"] if rows else -1
    best_row = next((r for r in rows if r["epoch"] == prog.best_epoch), {})
    summary = RunSummary(
        out=str(out), best_checkpoint=str(out / "best.pt"), last_checkpoint=str(out / "last.pt"),
        epochs_completed=final + 1, best_epoch=prog.best_epoch, monitor=run.cfg.early_stop,
        best_score=float(prog.best_score) if prog.best_score is not None else float("nan"),
        stopped_early=stopped, seconds=seconds,
        train_images_per_s=float(np.mean(img_s)) if img_s else float("nan"),
        cached_features=bool(getattr(run.src_t, "cached", False)), train_images=len(run.src_t),
        val={k: v for k, v in best_row.items() if k.startswith("val_")},
    )
    if run.dist.main:
        write_json_atomic(out / "summary.json", asdict(summary))
    return summary
