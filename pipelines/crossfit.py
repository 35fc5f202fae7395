"""Cross-fitting: score every train image with a model that never saw its label.

Two parts:

- :func:`assign_folds` (pure): K folds over the train images, group-aware (images that share a
  source video or a duplicate group land in one fold, so no fold model sees a near copy of a
  held-out image), balanced, deterministic for a seed, every image in exactly one fold.
- Fold training. With a frozen extractor (``oia-r50``, ``tiny --freeze-backbone``) the features
  are cached, so :func:`crossfit_features` retrains only what sits on top of them (global/local
  nets, selectors, heads) K times in memory: seconds. With a trainable backbone
  :func:`crossfit_runs` trains K whole models through :func:`bddoia_tools.pipelines.train.train` (K times the
  cost of the main run, printed up front by :func:`estimate_seconds`, with progress per fold).

Every fold records which rows (file names) it trained on; :func:`check_out_of_fold` asserts that
no fold model trained on a row it scores. Training dynamics (per-epoch Beta parameters of each
fold's training rows) can be recorded on the way (:mod:`bddoia_tools.pipelines.dynamics` turns them into
confidence, variability and AUM).
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bddoia_tools.atomic import new_temp_dir
from bddoia_tools.errors import ConfigError, OutputError, ResourceError, describe_os_error
from bddoia_tools.labels import N_LABELS
from bddoia_tools.model.registry import create_model
from bddoia_tools.parallel import plan_threads, pool_context
from bddoia_tools.pipelines.features import CachedArrays, CachedSource
from bddoia_tools.pipelines.folds import (  # noqa: F401 (re-exported)
    assign_folds,
    audit_folds,
    audit_root_of,
    check_out_of_fold,
    group_keys,
)
from bddoia_tools.pipelines.run_dynamics import load_run_dynamics
from bddoia_tools.pipelines.train_config import TrainConfig

log = logging.getLogger(__name__)

#: The training defaults, for the keys a saved ``train_config`` may leave out.
_TRAIN_DEFAULTS = {f.name: f.default for f in fields(TrainConfig) if f.default is not MISSING}


# ----------------------------------------------------------------------------- fold training


@dataclass(frozen=True)
class FitConfig:
    """How one fold model is trained on cached features (the main run's settings by default)."""

    epochs: int  # the main run's best epoch + 1: as long as the model that is audited trained
    batch_size: int = 4
    lr: float = 1e-3
    weight_decay: float = 1e-4
    lr_step: int = 10
    lr_gamma: float = 0.1
    loss: str = "digamma"
    kl_anneal_epochs: int = 10
    kl_scale: float = 1.0
    logit_bce: float = 2.0  # the BCE on the evidence logit: TrainConfig.logit_bce's default
    kl_offset: int = 0  # phase 2 continues the KL annealing of its init run
    # the main run's objective (TrainConfig.loss_reduction / pos_weight): a fold model is the
    # audited model trained on less data, so it optimises the same loss
    loss_reduction: str = "group_mean"
    pos_weight: bool = True
    action_pos_weight: tuple[float, ...] = (1.0, 1.0, 2.0, 2.0)
    seed: int = 0
    device: str = "cpu"

    @classmethod
    def from_train_config(cls, tc: dict, epochs: int, device: str = "cpu") -> FitConfig:
        """The fold settings of a checkpoint's saved ``train_config`` (resolved values); a key it
        lacks takes :class:`~bddoia_tools.pipelines.train_config.TrainConfig`'s default."""
        tc = {**_TRAIN_DEFAULTS, **tc}
        return cls(epochs=max(1, int(epochs)), batch_size=int(tc["batch_size"]),
                   lr=float(tc["lr"] or 1e-3), weight_decay=float(tc["weight_decay"] or 0.0),
                   lr_step=int(tc["lr_step"] or 10), lr_gamma=float(tc["lr_gamma"]),
                   loss=str(tc["loss"]), kl_anneal_epochs=int(tc["kl_anneal_epochs"]),
                   kl_scale=float(tc["kl_scale"]), logit_bce=float(tc["logit_bce"]),
                   loss_reduction=str(tc["loss_reduction"]), pos_weight=bool(tc["pos_weight"]),
                   action_pos_weight=tuple(float(v) for v in tc["action_pos_weight"]),
                   seed=int(tc["seed"]), device=device)


@dataclass
class FitResult:
    """A model trained on ``rows`` of a source, and what it saw."""

    model: Any
    trained_rows: np.ndarray  # sorted unique source rows that entered a training batch
    epoch_alpha: np.ndarray | None = None  # (E, R, 25) float32 Beta α of record rows per epoch
    epoch_beta: np.ndarray | None = None
    seconds: float = 0.0


def fit_on_features(model, source, rows: np.ndarray, cfg: FitConfig, *,
                    record_rows: np.ndarray | None = None,
                    on_epoch: Callable[[int, float], None] | None = None) -> FitResult:
    """Train the trainable part of ``bddoia_tools.model`` on the source rows ``rows`` (the loop of
    :func:`bddoia_tools.pipelines.train.train`: Adam, StepLR, the model's objective, item order from
    :func:`bddoia_tools.pipelines.data.epoch_order`), optionally recording the Beta parameters of
    ``record_rows`` after every epoch.

    Args:
        model: an ``OIANet`` (its frozen extractor is not used: the source holds features).
        source: a :class:`bddoia_tools.pipelines.features.CachedSource` (or anything with ``batch(idx)``).
        rows: the source rows to train on.
        cfg: the optimisation settings.
        record_rows: rows whose (α, β) are recorded after each epoch (training dynamics).
        on_epoch: ``fn(epoch, seconds)`` after each epoch (progress, time estimates).
    """
    import torch

    from bddoia_tools.pipelines.data import epoch_order
    from bddoia_tools.pipelines.features import forward_batch

    t0 = time.perf_counter()
    rows = np.asarray(rows, dtype=np.int64)
    model.to(cfg.device)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    seen = np.zeros(0, np.int64)
    rec_a: list[np.ndarray] = []
    rec_b: list[np.ndarray] = []
    settings = model.head_kind.objective_type.of(cfg)  # the run's objective (FitConfig's names)
    for epoch in range(cfg.epochs):
        te = time.perf_counter()
        model.train()
        order = rows[epoch_order(len(rows), seed=cfg.seed, epoch=epoch, shuffle=True)]
        for s in range(0, len(order), cfg.batch_size):
            idx = order[s : s + cfg.batch_size]
            b = source.batch(idx)
            out = forward_batch(model, b, cfg.device)
            loss, _ = model.objective(out["raw"], b["y"].to(cfg.device), epoch + cfg.kl_offset,
                                      settings, sample_weight=b["weight"].to(cfg.device))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if epoch == 0:
            seen = np.unique(order)
        sched.step()
        if record_rows is not None:
            a, bb = evidence_of(model, source, record_rows, device=cfg.device)
            rec_a.append(a.astype(np.float32))
            rec_b.append(bb.astype(np.float32))
        if on_epoch is not None:
            on_epoch(epoch, time.perf_counter() - te)
    model.eval()
    return FitResult(model, seen,
                     np.stack(rec_a) if rec_a else None, np.stack(rec_b) if rec_b else None,
                     time.perf_counter() - t0)


def evidence_of(model, source, rows: np.ndarray, *, device: str = "cpu",
                batch_size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """``(alpha, beta)`` float64 ``(len(rows), 25)`` of the EDL ``bddoia_tools.model`` on source rows."""
    import torch

    from bddoia_tools.pipelines.features import forward_batch

    model.eval()
    rows = np.asarray(rows, dtype=np.int64)
    a_out, b_out = [], []
    with torch.no_grad():
        for s in range(0, len(rows), batch_size):
            out = forward_batch(model, source.batch(rows[s : s + batch_size]), device)
            alpha, beta, _ = model.outputs(out["raw"])
            if alpha is None:
                raise ConfigError("cross-fitting scores evidence: it needs an EDL model")
            a_out.append(alpha.double().cpu().numpy())
            b_out.append(beta.double().cpu().numpy())
    if not a_out:
        return np.zeros((0, 25)), np.zeros((0, 25))
    return np.concatenate(a_out), np.concatenate(b_out)


@dataclass
class CrossFit:
    """Out-of-fold evidence for every row of a source, and what each fold model saw."""

    alpha: np.ndarray  # (N, 25) float64, row i from the model of fold[i]
    beta: np.ndarray
    fold: np.ndarray  # (N,) int16
    train_files: dict[int, tuple[str, ...]]  # fold -> file names its model trained on
    seconds: list[float] = field(default_factory=list)  # per fold
    # training dynamics: per (fold, epoch), the α/β of that fold's training rows
    dyn_alpha: np.ndarray | None = None  # (K * E, N, 25) float32, NaN where not a training row
    dyn_beta: np.ndarray | None = None


def estimate_seconds(seconds_per_epoch: float, epochs: int, k: int,
                     share: float | None = None) -> float:
    """Time for K fold models: each trains ``epochs`` on ``(k-1)/k`` of the rows."""
    share = (k - 1) / k if share is None else share
    return float(seconds_per_epoch * epochs * k * share)


def crossfit_features(make_model: Callable[[int], Any], source, folds: np.ndarray,
                      cfg: FitConfig, *, file_names: Sequence[str],
                      record_dynamics: bool = False,
                      report: Callable[[str], None] | None = None,
                      workers: int | None = None, work_dir: str | Path | None = None) -> CrossFit:
    """Train one model per fold on the cached features of the other folds and score the fold.

    The fold models are independent, so they train side by side in ``workers`` processes
    (:func:`train_folds`), each with one torch thread; the result does not depend on
    ``workers``.

    Args:
        make_model: ``fn(fold) -> OIANet``, a fresh model (the checkpoint's frozen extractor and a
            re-initialised trainable part).
        source: the train split's cached features (rows in ``file_names`` order).
        folds: ``(N,)`` from :func:`assign_folds`.
        cfg: training settings (:meth:`FitConfig.from_train_config`).
        file_names: ``(N,)`` names of the rows (recorded per fold).
        record_dynamics: also record the per-epoch α/β of each fold's training rows.
        report: receives progress lines (an up-front estimate, one line per fold).
        workers: processes (None: :func:`fold_workers` chooses; 1: in this process).
        work_dir: where the workers' copy of the features goes: a toolkit temp folder made
            inside it (``.folds.<pid>.<random>.bddoia-tmp``, removed at the end, swept by the
            next run of a command that sweeps ``work_dir``); default the system's temp folder.
    """
    folds = np.asarray(folds)
    n = len(folds)
    k = int(folds.max()) + 1 if n else 0
    alpha = np.full((n, 25), np.nan)
    beta = np.full((n, 25), np.nan)
    names = [str(f) for f in file_names]
    dyn_a = np.full((k * cfg.epochs, n, 25), np.nan, np.float32) if record_dynamics else None
    dyn_b = np.full((k * cfg.epochs, n, 25), np.nan, np.float32) if record_dynamics else None
    jobs = [FoldJob.start(f, make_model(f), np.nonzero(folds != f)[0],
                          np.nonzero(folds == f)[0], cfg, record=record_dynamics)
            for f in range(k)]
    results = train_folds(jobs, source, workers=workers, report=report, work_dir=work_dir)
    trained: dict[int, np.ndarray] = {}
    files: dict[int, tuple[str, ...]] = {}
    for job, res in zip(jobs, results, strict=True):
        f = job.fold
        trained[f] = res.trained_rows
        files[f] = tuple(names[i] for i in res.trained_rows)
        alpha[job.held], beta[job.held] = res.held_alpha, res.held_beta
        if record_dynamics:
            sl = slice(f * cfg.epochs, (f + 1) * cfg.epochs)
            dyn_a[sl][:, job.rows] = res.epoch_alpha
            dyn_b[sl][:, job.rows] = res.epoch_beta
    check_out_of_fold(folds, trained)
    return CrossFit(alpha, beta, folds, files, [r.seconds for r in results], dyn_a, dyn_b)


# ----------------------------------------------------------------------------- fold jobs


class _FeaturesOnly:
    """The extractor of a fold model rebuilt in a worker: only its dimensions (the features come
    from the cache, so it never runs). A plain ``nn.Module`` subclass is made lazily (torch)."""

    def __new__(cls, channels: int, box_dim: int, grid: tuple[int, int]):
        from torch import nn

        class FeaturesOnly(nn.Module):
            frozen = True

            def forward(self, images, boxes):  # pragma: no cover - never called
                raise RuntimeError("a fold model reads cached features, not images")

        m = FeaturesOnly()
        m.channels, m.box_dim, m.grid = int(channels), int(box_dim), tuple(grid)
        return m


def _trainable_state(model) -> dict:
    """CPU copies of everything of ``bddoia_tools.model`` but its extractor (what fold training changes)."""
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()
            if not k.startswith("extractor.")}


@dataclass
class FoldJob:
    """One fold model to train: its start (architecture + weights of the trainable part), the
    rows it trains on, the rows it scores, and the settings. Picklable (workers get it)."""

    fold: int
    model_config: Any  # model.config.ModelConfig
    dims: tuple  # (channels, box_dim, grid) of the extractor
    state: dict  # start weights of the trainable part (_trainable_state)
    rows: np.ndarray  # source rows to train on
    held: np.ndarray  # source rows to score after training (may be empty)
    cfg: FitConfig
    record: bool = False  # record the per-epoch α/β of ``rows``

    @classmethod
    def start(cls, fold: int, model, rows, held, cfg: FitConfig, *, record: bool = False,
              state: dict | None = None) -> FoldJob:
        """A job from a model (its architecture and, unless ``state`` is given, its weights)."""
        ext = model.extractor
        return cls(int(fold), model.cfg, (ext.channels, ext.box_dim, tuple(ext.grid)),
                   _trainable_state(model) if state is None else state,
                   np.asarray(rows, np.int64), np.asarray(held, np.int64), cfg, record)

    def build(self):
        """The fold model with its start weights and a features-only extractor."""
        from bddoia_tools.model.network import OIANet

        m = OIANet(self.model_config, _FeaturesOnly(*self.dims))
        missing, unexpected = m.load_state_dict(self.state, strict=False)
        if unexpected or [k for k in missing if not k.startswith("extractor.")]:
            raise RuntimeError(f"fold {self.fold}: start weights do not fit the model "
                               f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        return m


@dataclass
class FoldOutcome:
    """What a trained fold model gives back (to the parent process)."""

    fold: int
    state: dict  # its trainable part after training
    trained_rows: np.ndarray
    held_alpha: np.ndarray  # (len(held), 25) float64
    held_beta: np.ndarray
    epoch_alpha: np.ndarray | None
    epoch_beta: np.ndarray | None
    seconds: float


def run_fold_job(job: FoldJob, source,
                 on_epoch: Callable[[int, float], None] | None = None) -> FoldOutcome:
    """Train one fold model with one torch thread and score its held-out rows (``on_epoch``:
    see :func:`fit_on_features`).

    The dropout draws start from a generator state of ``(seed, fold)``, so a fold's model is
    the same whichever process trains it and whatever ran before.
    """
    import torch

    with one_torch_thread():
        torch.manual_seed(int(job.cfg.seed) * 1009 + 17 * int(job.fold) + 1)
        model = job.build().to(job.cfg.device)
        res = fit_on_features(model, source, job.rows, job.cfg,
                              record_rows=job.rows if job.record else None, on_epoch=on_epoch)
        if len(job.held):
            a, b = evidence_of(res.model, source, job.held, device=job.cfg.device)
        else:
            a = b = np.zeros((0, N_LABELS))
        return FoldOutcome(job.fold, _trainable_state(res.model), res.trained_rows, a, b,
                           res.epoch_alpha, res.epoch_beta, res.seconds)


@contextlib.contextmanager
def one_torch_thread():
    """Run the block with one torch intra-op thread (then restore the count): a fold model's
    training and scores do not then depend on the CPUs or on the process (summation order)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


#: Below this many (row, epoch) training visits over all folds, worker processes cost more to
#: start (a torch import each, ~2-4 s) than they save: the folds train in this process.
MIN_PARALLEL_VISITS = 50_000


def fold_workers(k: int, device: str = "cpu", visits: int | None = None) -> int:
    """Processes for ``k`` fold models: the CPUs free now (one torch thread each), at most k;
    1 (this process) on a GPU or for less than :data:`MIN_PARALLEL_VISITS` row-epochs."""
    if not str(device).startswith("cpu") or (visits is not None
                                             and visits < MIN_PARALLEL_VISITS):
        return 1
    return max(1, min(int(k), plan_threads().share))


#: The features a worker process reads (set by its initializer).
_WORKER: dict[str, Any] = {}


class ArraySource:
    """The fold workers' copy of a source: its batches' arrays written once as ``.npy`` files,
    read back memory-mapped (shared through the page cache, not copied) as the same
    :class:`bddoia_tools.pipelines.features.CachedSource` the parent trains on."""

    KEYS = ("global_map", "box_feats", "boxes", "mask", "y", "weight")

    @classmethod
    def write(cls, source, n: int, folder: str | Path, chunk: int = 1024) -> None:
        """Write rows ``0..n-1`` of ``source`` (its ``batch`` output) as ``.npy`` files."""
        folder = Path(folder)
        out: dict[str, np.ndarray] = {}
        for s in range(0, n, chunk):
            b = source.batch(np.arange(s, min(n, s + chunk)))
            for key in cls.KEYS:
                v = b[key].numpy()
                if key not in out:
                    out[key] = np.lib.format.open_memmap(folder / f"{key}.npy", mode="w+",
                                                         dtype=v.dtype, shape=(n, *v.shape[1:]))
                out[key][s : s + len(v)] = v
        for arr in out.values():
            arr.flush()

    @classmethod
    def read(cls, folder: str | Path):
        """The :class:`~bddoia_tools.pipelines.features.CachedSource` of the files :meth:`write` made."""
        a = {k: np.load(Path(folder) / f"{k}.npy", mmap_mode="r") for k in cls.KEYS}
        return CachedSource(CachedArrays(a["global_map"], a["box_feats"], a["boxes"], a["mask"]),
                            a["y"], a["weight"])


def _worker_init(folder: str) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["source"] = ArraySource.read(folder)


def _worker_run(job: FoldJob) -> FoldOutcome:
    return run_fold_job(job, _WORKER["source"])


def train_folds(jobs: Sequence[FoldJob], source, *, workers: int | None = None,
                report: Callable[[str], None] | None = None,
                work_dir: str | Path | None = None) -> list[FoldOutcome]:
    """Run fold jobs on ``source``, in this process (``workers`` 1) or side by side in worker
    processes that read the features from memory-mapped files written once into a temp folder
    (removed at the end). Returns the outcomes in the order of ``jobs``; the same whatever
    ``workers`` (:func:`run_fold_job`)."""
    k = len(jobs)
    if not k:
        return []
    device = jobs[0].cfg.device
    epochs = jobs[0].cfg.epochs
    visits = sum(len(j.rows) * j.cfg.epochs for j in jobs)
    workers = (fold_workers(k, device, visits) if workers is None
               else max(1, min(int(workers), k)))
    t_start = time.perf_counter()
    done: dict[int, FoldOutcome] = {}

    def finished(i: int, res: FoldOutcome) -> None:
        done[i] = res
        if report:
            n_done = len(done)
            left = (time.perf_counter() - t_start) / n_done * (k - n_done)
            job = jobs[i]
            report(f"fold {job.fold + 1}/{k}: trained on {len(job.rows)}, scored {len(job.held)} "
                   f"({res.seconds:.1f} s, about {left:.0f} s left)")

    if workers == 1:
        def first_epoch(epoch: int, seconds: float) -> None:
            if report and epoch == 0:
                est = estimate_seconds(seconds, epochs, k, share=1.0)
                report(f"cross-fitting {k} folds x {epochs} epochs on cached features: about "
                       f"{est:.0f} s")

        for i, job in enumerate(jobs):
            finished(i, run_fold_job(job, source, on_epoch=first_epoch if i == 0 else None))
        return [done[i] for i in range(k)]

    if report:
        report(f"cross-fitting {k} folds x {epochs} epochs on cached features in {workers} "
               "processes (one torch thread each)")
    if work_dir is not None:
        tmp = new_temp_dir(Path(work_dir) / "folds")  # an OutputError names it if it cannot
    else:
        try:
            tmp = Path(tempfile.mkdtemp(prefix="bddoia-folds-"))
        except OSError as exc:
            raise OutputError(describe_os_error(exc, tempfile.gettempdir())) from exc
    try:
        try:
            ArraySource.write(source, len(source), tmp)
        except OSError as exc:  # e.g. a full disk: say where, and that nothing is left
            raise OutputError(describe_os_error(exc, tmp) + " (the fold workers' copy of the "
                              "features; it was removed)") from exc
        with ProcessPoolExecutor(workers, mp_context=pool_context(), initializer=_worker_init,
                                 initargs=(str(tmp),)) as pool:
            futures = {pool.submit(_worker_run, job): i for i, job in enumerate(jobs)}
            try:
                for fut in as_completed(futures):
                    finished(futures[fut], fut.result())
            except BrokenProcessPool as exc:
                raise ResourceError(f"a fold-training worker process died ({workers} ran side "
                                    "by side; out of memory, or killed): free memory and run "
                                    "again") from exc
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return [done[i] for i in range(k)]


# ----------------------------------------------------------------------------- a checkpoint's folds


def checkpoint_fit_config(cfg: dict, device: str = "cpu") -> FitConfig:
    """Fold settings of a loaded checkpoint (``bddoia_tools.pipelines.predict.load_model``'s config): its
    run's optimiser settings, trained for as many epochs as the checkpoint was (best epoch + 1).

    Raises:
        ConfigError: a phase-2 checkpoint (its folds would start from phase-1 weights that saw
            every label) or a BCE head (no evidence).
    """
    tc = cfg["train"]
    if int(tc.get("phase", 1)) != 1:
        raise ConfigError(f"{cfg.get('path')}: --folds cross-fits a phase-1 model, and this is a "
                          "phase-2 checkpoint (its --init weights saw every train label); audit "
                          "the phase-1 best.pt with --folds")
    if cfg["model"].head != "edl":
        raise ConfigError(f"{cfg.get('path')}: --folds needs an evidential (EDL) checkpoint")
    return FitConfig.from_train_config(tc, epochs=int(cfg.get("epoch", 0)) + 1, device=device)


def fold_model_factory(model, cfg: dict) -> Callable[[int], Any]:
    """``fn(fold) -> model``: the checkpoint's architecture with its (frozen) extractor weights
    and the trainable part initialised as ``bddoia train`` does (``torch.manual_seed(seed)``)."""
    import torch

    ext_state = {k: v.detach().clone() for k, v in model.extractor.state_dict().items()}
    seed = int(cfg["train"].get("seed", 0))

    def make(fold: int):
        torch.manual_seed(seed)
        m = create_model(cfg["model"])
        m.extractor.load_state_dict(ext_state)
        return m

    return make


#: ``train_run(train_config_dict) -> best checkpoint path``: one ``bddoia train`` run (the app
#: layer passes one built on :func:`bddoia_tools.pipelines.train.train`; pipelines.train imports the audit for
#: ``--audit-every``, so the audit cannot import it).
TrainRun = Callable[[dict], str]


def crossfit_checkpoint_runs(checkpoint, cfg: dict, splits_dir, train_df, folds: np.ndarray,
                             work, train_run: TrainRun, *, cache_dir=None, device: str = "cpu",
                             batch_size: int = 64,
                             report: Callable[[str], None] | None = None) -> CrossFit:
    """Whole-model cross-fitting for a trainable backbone: one ``bddoia train`` run per fold on
    the other folds' rows (val unchanged), then the fold's rows scored by that run's best.pt.

    Costs K trainings of ``(K − 1)/K`` of the data; the estimate from the main run's
    ``metrics.parquet`` is reported first, then a line per fold. The training dynamics each
    fold run recorded (``RUN/dynamics.npz``: its training rows' per-epoch α/β) are kept, as
    :func:`crossfit_features` keeps its fold models'.
    """
    from bddoia_tools.pipelines.predict import load_model, predict_loaded

    splits_dir, work = Path(splits_dir), Path(work)
    fit = checkpoint_fit_config(cfg, device)
    folds = np.asarray(folds)
    k = int(folds.max()) + 1
    metrics = Path(checkpoint).parent / "metrics.parquet"
    if report:
        if metrics.is_file():
            import pandas as pd

            m = pd.read_parquet(metrics)
            per_epoch = float(m["train_seconds"].iloc[: fit.epochs].mean())
            report(f"cross-fitting trains {k} whole models ({fit.epochs} epochs each, the "
                   f"backbone is not frozen): about {estimate_seconds(per_epoch, fit.epochs, k):.0f}"
                   " s from the main run's epoch times")
        else:
            report(f"cross-fitting trains {k} whole models ({fit.epochs} epochs each, the "
                   "backbone is not frozen): K times the main run's training")
    n = len(train_df)
    alpha = np.full((n, 25), np.nan)
    beta = np.full((n, 25), np.nan)
    names = [str(f) for f in train_df["file_name"]]
    trained: dict[int, np.ndarray] = {}
    files: dict[int, tuple[str, ...]] = {}
    secs = []
    dyn_a: list[np.ndarray] = []  # per fold run: (epochs, n, 25), NaN off its training rows
    dyn_b: list[np.ndarray] = []
    src_train = splits_dir / "train.parquet"
    schema = pq.read_schema(src_train)
    full_train = pq.read_table(src_train).to_pandas()
    pos = {f: i for i, f in enumerate(names)}
    for f in range(k):
        t0 = time.perf_counter()
        d = work / f"fold-{f}"
        (d / "splits").mkdir(parents=True, exist_ok=True)
        held_names = {names[i] for i in np.nonzero(folds == f)[0]}
        keep = full_train[~full_train["file_name"].astype(str).isin(held_names)]
        tbl = pa.Table.from_pandas(keep, schema=schema, preserve_index=False)
        pq.write_table(tbl.replace_schema_metadata(schema.metadata), d / "splits" / "train.parquet")
        val = pq.read_table(splits_dir / "val.parquet")
        pq.write_table(val, d / "splits" / "val.parquet")
        tc = {**cfg["train"], "splits_dir": str(d / "splits"),
              "out": str(d / "run"), "epochs": fit.epochs, "force": True, "resume": False,
              "cache_dir": str(cache_dir) if cache_dir else cfg["train"].get("cache_dir"),
              "device": device}
        best = train_run(tc)
        used = pq.read_table(d / "splits" / "train.parquet", columns=["file_name"])
        used_names = [str(x) for x in used.column("file_name").to_pylist()]
        trained[f] = np.array(sorted(pos[x] for x in used_names if x in pos), np.int64)
        files[f] = tuple(sorted(used_names))
        run_dyn = load_run_dynamics(d / "run")
        if run_dyn is not None:
            a = np.full((run_dyn.epochs, n, N_LABELS), np.nan, np.float32)
            b = np.full_like(a, np.nan)
            cols = [(j, pos[fn]) for j, (s, fn) in enumerate(run_dyn.keys)
                    if s == "train" and fn in pos]
            if cols:
                src, dst = (np.array(c, np.int64) for c in zip(*cols, strict=True))
                a[:, dst], b[:, dst] = run_dyn.alpha[:, src], run_dyn.beta[:, src]
            dyn_a.append(a)
            dyn_b.append(b)
        held = np.nonzero(folds == f)[0]
        fm, fcfg = load_model(best, device)
        pred = predict_loaded(fm, fcfg, splits_dir, "train", cache_dir=cache_dir,
                              batch_size=batch_size, device=device,
                              rows=train_df.iloc[held].reset_index(drop=True))
        alpha[held], beta[held] = pred.alpha, pred.beta
        secs.append(time.perf_counter() - t0)
        if report:
            report(f"fold {f + 1}/{k}: trained on {len(used_names)}, scored {len(held)} "
                   f"({secs[-1]:.0f} s, about {np.mean(secs) * (k - f - 1):.0f} s left)")
    check_out_of_fold(folds, trained)
    if len(dyn_a) == k:  # every fold run recorded them
        return CrossFit(alpha, beta, folds, files, secs, np.concatenate(dyn_a),
                        np.concatenate(dyn_b))
    return CrossFit(alpha, beta, folds, files, secs)


# ----------------------------------------------------------------------------- phase 2's re-audit


class FoldRefit:
    """Out-of-fold train scores for ``bddoia train --audit-every`` (phase 2).

    The model being trained has seen every train label, so its own scores of train are
    in-sample. When the run's RW table came from an out-of-fold audit (``bddoia audit --folds``),
    each periodic re-audit scores train image i with the model of i's fold instead. Fold model f
    is trained on cached features of the other folds only, with the recipe of the current model
    minus the held-out labels: the phase-1 run's settings for its best epoch + 1 epochs (as the
    audit's fold models; trained once and kept), then, at each round, a copy of it fine-tuned
    with the phase-2 run's optimiser settings for as many epochs as the current model has had
    in phase 2 (plain fine-tuning: no SP, RW or AG). Each round depends only on the number of
    phase-2 epochs, so a resumed run re-audits exactly as an uninterrupted one.

    Args:
        make_model: ``fn(fold) -> OIANet`` with the run's frozen extractor (phase 1's head).
        source: the train split's cached features, rows in the split table's order.
        folds: ``(N,)`` fold per row (:func:`audit_folds`).
        phase1: the phase-1 settings (:meth:`FitConfig.from_train_config` of ``--init``).
        phase2: the phase-2 settings; ``epochs`` is replaced by :meth:`fit`'s argument.
        workers: processes that train the folds side by side (None: :func:`fold_workers`).
        work_dir: see :func:`crossfit_features` (the run folder: a killed run's copy is swept).
    """

    def __init__(self, make_model: Callable[[int], Any], source, folds: np.ndarray,
                 phase1: FitConfig, phase2: FitConfig, *, workers: int | None = None,
                 work_dir: str | Path | None = None):
        self.source, self.folds = source, np.asarray(folds)
        self.workers = workers  # fold-training processes (None: fold_workers)
        self.work_dir = work_dir  # where the workers' copy of the features goes
        self.k = int(self.folds.max()) + 1
        self.phase1, self.phase2 = phase1, phase2
        self.make_model = make_model
        self.start: dict[int, dict] = {}  # fold -> phase-1 fold model state (trained once)
        self.models: dict[int, Any] = {}
        self.trained: dict[int, np.ndarray] = {}
        self.seconds = 0.0

    def fit(self, phase2_epochs: int) -> None:
        """Fold models with the phase-1 recipe + ``phase2_epochs`` phase-2 epochs, each on the
        rows of the other folds (checked by :func:`check_out_of_fold`); the folds train side by
        side (:func:`train_folds`)."""
        t0 = time.perf_counter()
        rows = {f: np.nonzero(self.folds != f)[0] for f in range(self.k)}
        none = np.zeros(0, np.int64)
        todo = [FoldJob.start(f, self.make_model(f), rows[f], none, self.phase1)
                for f in range(self.k) if f not in self.start]
        for res in train_folds(todo, self.source, workers=self.workers,
                               work_dir=self.work_dir):
            self.start[res.fold] = res.state
            self.trained[res.fold] = res.trained_rows
        if phase2_epochs > 0:
            p2 = replace(self.phase2, epochs=int(phase2_epochs))
            jobs = [FoldJob.start(f, self.make_model(f), rows[f], none, p2, state=self.start[f])
                    for f in range(self.k)]
            states = {}
            for res in train_folds(jobs, self.source, workers=self.workers,
                                   work_dir=self.work_dir):
                states[res.fold] = res.state
                self.trained[res.fold] = np.union1d(self.trained[res.fold], res.trained_rows)
        else:
            states = self.start
        for f in range(self.k):
            m = self.make_model(f)
            m.load_state_dict({**m.state_dict(), **states[f]})
            self.models[f] = m.eval()
        check_out_of_fold(self.folds, self.trained)
        self.seconds = time.perf_counter() - t0

    def scores(self, device: str = "cpu") -> tuple[np.ndarray, np.ndarray]:
        """``(alpha, beta)`` ``(N, 25)``: row i from the model of ``folds[i]``."""
        n = len(self.folds)
        alpha, beta = np.full((n, 25), np.nan), np.full((n, 25), np.nan)
        with one_torch_thread():  # as the fold jobs score (run_fold_job)
            for f, m in self.models.items():
                held = np.nonzero(self.folds == f)[0]
                alpha[held], beta[held] = evidence_of(m, self.source, held, device=device)
        return alpha, beta
