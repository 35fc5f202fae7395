"""``bddoia train``'s configuration: :class:`TrainConfig` (phase defaults, the architecture from
``--init`` or :class:`bddoia_tools.model.config.ModelConfig`), ``--config`` files and the phase-2 tables."""

from __future__ import annotations

import json
import types
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

import pandas as pd

from bddoia_tools.errors import CheckpointError, ConfigError
from bddoia_tools.model.config import ModelConfig
from bddoia_tools.model.heads import get_head
from bddoia_tools.model.options import EDL_LOSSES, REDUCTIONS
from bddoia_tools.parsing import parse_wxh
from bddoia_tools.tables import read_table

#: Defaults that depend on the phase (docs/MODEL.md).
PHASE_DEFAULTS = {
    1: {"lr": 1e-3, "weight_decay": 1e-4, "lr_step": 10},
    2: {"lr": 1e-5, "weight_decay": 1e-6, "lr_step": 5},
}
#: Architecture options of TrainConfig, each named as its ModelConfig field (``bddoia_tools.model`` is
#: ``ModelConfig.name``): taken from ``init`` in phase 2 when not given, else ModelConfig's default.
ARCH_FIELDS: dict[str, str] = {
    "model": "name", "head": "head", "evidence": "evidence", "image_size": "image_size",
    "hidden": "hidden", "width": "width", "top_k": "top_k", "max_proposals": "max_proposals",
    "dropout": "dropout", "freeze_backbone": "freeze_backbone", "grid": "grid",
}
MONITORS = ("val_loss", "val_auc")
AUDIT_SCORES = ("auto", "in_sample", "out_of_fold")
_DERIVED_KEYS = ("proposals_resolved", "boxes_resolved")
#: Options a resumed run may change: how long it trains and how it uses this machine (threads
#: and device may change float summation orders, not what is trained).
RESUME_FREE = frozenset({"resume", "force", "epochs", "patience", "threads", "torch_threads",
                         "device", "eval_batch_size", "image_cache"})


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``None`` means "the phase default" or "from ``init``" (see resolved())."""

    splits_dir: str
    out: str
    phase: int = 1
    # architecture (None: from --init, else ModelConfig's default; see ARCH_FIELDS)
    model: str | None = None
    head: str | None = None
    evidence: str | None = None
    image_size: tuple[int, int] | None = None  # (W, H)
    hidden: int | None = None
    width: int | None = None
    top_k: int | None = None
    max_proposals: int | None = None
    dropout: float | None = None
    freeze_backbone: bool | None = None
    grid: tuple[int, int] | None = None
    separate_selectors: bool = False  # SP
    # objective
    loss: str = "digamma"  # EDL loss: digamma | log | mse
    kl_anneal_epochs: int = 10  # KL weight kl_scale * min(1, epoch / 10)
    kl_scale: float = 1.0  # the KL term's weight once annealed (docs/MODEL.md, Heads and losses)
    # EDL: weight of a BCE on the evidence logit ln e+ - ln e- (docs/MODEL.md, Heads and losses):
    # its gradient does not vanish where a label's true evidence is ~0, so rare positives keep
    # teaching; 2 was chosen on val (5 seeds, of 1/2/4) with exp evidence; 0 = the paper's
    # objective
    logit_bce: float = 2.0
    # both heads (docs/MODEL.md): group_mean = mean over actions + mean over explanations (the
    # OIA head's); sum = over the 25 labels (the paper's EDL objective)
    loss_reduction: str = "group_mean"
    # positive examples of the actions weigh [1, 1, 2, 2] (OIA's BCE pos_weight: left/right are
    # rare), explanations 1; False: all 1 (with loss_reduction=sum, the paper's EDL form)
    pos_weight: bool = True
    # the positive weight of each action (F, S, L, R) when pos_weight is on; explanations 1
    action_pos_weight: tuple[float, ...] = (1.0, 1.0, 2.0, 2.0)
    # SP: each per-action selector/head copy starts at phase 1 + sp_perturb * std * N(0, 1) per
    # tensor (seeded by the run's seed), so the copies can diverge; 0 = exact copies
    sp_perturb: float = 0.05
    # optimisation
    epochs: int = 50
    batch_size: int = 4  # paper; the global batch across processes
    lr: float | None = None  # phase 1: 1e-3, phase 2: 1e-5
    weight_decay: float | None = None  # phase 1: 1e-4, phase 2: 1e-6
    lr_step: int | None = None  # epochs between x lr_gamma; phase 1: 10, phase 2: 5
    lr_gamma: float = 0.1
    # val_loss (min), val_auc (max), or auto: val_auc for the EDL head, whose loss includes the
    # KL term annealed by min(1, epoch/10), so its value grows over the first epochs and an
    # early stop on it picks epoch 0; val_loss for BCE.
    early_stop: str = "auto"
    patience: int = 10  # epochs without improvement before stopping
    # data
    augment: bool = False  # conventional AG (brightness, contrast, colour, noise)
    reweight: str | None = None  # RW table (split, file_name, weight, rule)
    augment_table: str | None = None  # phase-2 AG table (split, file_name, transform, params)
    init: str | None = None  # checkpoint to start from (phase 2: the best phase-1 weights)
    audit_every: int = 0  # phase 2: re-compute the RW and AG tables every N epochs (0 = never)
    # how --audit-every scores train: out_of_fold (fold models, crossfit.FoldRefit, with the
    # folds of the --reweight table's audit), in_sample (the model being trained), or auto:
    # out_of_fold when that audit was (bddoia audit --folds), else in_sample
    audit_scores: str = "auto"
    proposals: str = "auto"  # auto | table | detector | grid
    boxes: str | None = None  # boxes Parquet (e.g. synth's boxes.parquet)
    detector_weights: str | None = None  # local torchvision state_dict (oia-r50)
    cache_dir: str | None = None  # feature cache; default <splits_dir>/../feature_cache
    use_cache: bool = True  # read frozen features from the cache
    label_map: str | None = None
    # run
    seed: int = 0
    device: str = "cpu"
    # mixed precision in the training steps (pipelines/precision.py): float16 autocast with
    # loss scaling on CUDA, bfloat16 autocast on the CPU; weights and checkpoints stay float32.
    # Not free on --resume: it changes what is trained (rounding of every step)
    amp: bool = False
    # 0 = choose from the CPUs this process has and the load beside it (bddoia_tools.parallel)
    threads: int = 0  # image-decoding threads
    torch_threads: int = 0  # torch intra-op threads
    image_cache: bool = True  # decode each image once (pipelines/image_cache.py); same results
    eval_batch_size: int = 64
    resume: bool = False
    force: bool = False

    @classmethod
    def from_mapping(cls, data: dict, source: str = "config") -> TrainConfig:
        """Build from a dict (e.g. a ``--config`` JSON file); unknown keys fail."""
        known = {f.name: f for f in fields(cls)}
        # what a run resolved (RUN/config.json has these), so a run's config can be reused
        data = {k: v for k, v in data.items() if k not in _DERIVED_KEYS}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError(f"{source}: unknown keys {unknown}; known keys: {sorted(known)}")
        d = dict(data)
        for k in ("image_size", "grid"):
            if d.get(k) is not None:
                d[k] = _pair(d[k], k, source)
        if isinstance(d.get("action_pos_weight"), list):
            d["action_pos_weight"] = tuple(d["action_pos_weight"])
        hints = get_type_hints(cls)
        for k, v in d.items():
            if not _conforms(v, hints[k]):
                raise ConfigError(f"{source}: {k}={_short(v)} must be {_describe(hints[k])}")
        if d.get("action_pos_weight") is not None:
            d["action_pos_weight"] = tuple(float(v) for v in d["action_pos_weight"])
        try:
            return cls(**d)
        except TypeError as exc:
            raise ConfigError(f"{source}: {exc}") from exc

    def resolved(self, init_model_config: dict | None = None) -> TrainConfig:
        """Fill phase defaults and the architecture (from ``init`` when given); validate."""
        if self.phase not in PHASE_DEFAULTS:
            raise ConfigError(f"phase must be 1 or 2, got {self.phase}")
        if self.phase == 2 and self.init is None:
            raise ConfigError("phase 2 starts from phase-1 weights: pass --init CKPT")
        upd: dict[str, Any] = {}
        for k, v in PHASE_DEFAULTS[self.phase].items():
            if getattr(self, k) is None:
                upd[k] = v
        diffs = []
        defaults = ModelConfig()
        for k, field_name in ARCH_FIELDS.items():
            mine = getattr(self, k)
            default = getattr(defaults, field_name)
            theirs = None
            if init_model_config is not None:
                theirs = init_model_config.get(field_name)
                if isinstance(theirs, list):
                    theirs = tuple(theirs)
            if mine is None:
                upd[k] = theirs if theirs is not None else default
            elif theirs is not None and k not in ("dropout",) and tuple_or(mine) != theirs:
                diffs.append(f"{k}: {theirs!r} in --init, {mine!r} given")
        if diffs:
            raise ConfigError("--init checkpoint has another architecture: " + "; ".join(diffs)
                              + ". Leave these options out to use the checkpoint's")
        cfg = replace(self, **upd)
        if cfg.early_stop == "auto":
            cfg = replace(cfg, early_stop=get_head(cfg.head).early_stop)
        cfg._validate()
        return cfg

    def _validate(self) -> None:
        if self.loss not in EDL_LOSSES:
            raise ConfigError(f"loss {self.loss!r} unknown; choose one of {EDL_LOSSES}")
        if self.loss_reduction not in REDUCTIONS:
            raise ConfigError(f"loss_reduction {self.loss_reduction!r} unknown; choose one of "
                              f"{REDUCTIONS}")
        apw = tuple(self.action_pos_weight)
        if len(apw) != 4 or not all(float(v) > 0 for v in apw):
            raise ConfigError(f"action_pos_weight needs 4 values > 0 (F, S, L, R), got {apw}")
        if not self.kl_scale >= 0:
            raise ConfigError(f"kl_scale must be >= 0, got {self.kl_scale}")
        if not self.logit_bce >= 0:
            raise ConfigError(f"logit_bce must be >= 0, got {self.logit_bce}")
        if self.logit_bce and self.evidence == "relu" and get_head(self.head).evidential:
            raise ConfigError("logit_bce needs a finite log evidence: ReLU evidence is 0 on a "
                              "half-line; use --evidence softplus or exp, or logit_bce 0")
        if not self.sp_perturb >= 0:
            raise ConfigError(f"sp_perturb must be >= 0, got {self.sp_perturb}")
        if self.early_stop not in MONITORS:
            raise ConfigError(f"early_stop {self.early_stop!r} unknown; choose one of {MONITORS}")
        for k in ("epochs", "batch_size", "patience", "lr_step", "eval_batch_size"):
            if int(getattr(self, k)) < 1:
                raise ConfigError(f"{k} must be >= 1, got {getattr(self, k)}")
        if self.audit_scores not in AUDIT_SCORES:
            raise ConfigError(f"audit_scores {self.audit_scores!r} unknown; choose one of "
                              f"{AUDIT_SCORES}")
        if self.audit_every < 0:
            raise ConfigError(f"audit_every must be >= 0, got {self.audit_every}")
        if self.audit_every and (self.phase != 2 or not get_head(self.head).evidential):
            raise ConfigError("--audit-every re-audits an evidential model in phase 2: use it "
                              "with --phase 2 and the edl head")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ConfigError("lr must be > 0 and weight_decay >= 0")
        if self.device != "cpu":  # e.g. from a --config file; the CLI option is checked too
            from bddoia_tools.model.devices import check_device

            try:
                check_device(self.device)
            except ConfigError as exc:
                raise ConfigError(f"device {exc}") from None

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("image_size", "grid"):
            if d[k] is not None:
                d[k] = list(d[k])
        d["action_pos_weight"] = [float(v) for v in self.action_pos_weight]
        return d


def read_phase2_table(path: str | Path, what: str) -> pd.DataFrame:
    """A phase-2 table: one Parquet file, or a folder of partitions as ``bddoia audit`` writes
    them (``reweighting/part-<i>-of-<n>.parquet``), concatenated."""
    p = Path(path)
    if p.is_dir():
        parts = sorted(p.glob("*.parquet"))
        if not parts:
            raise ConfigError(f"{p}: no Parquet files in this {what} folder")
        return pd.concat([read_table(f, what) for f in parts], ignore_index=True)
    return read_table(p, what)


def _conforms(v: Any, tp: Any) -> bool:
    """Whether a config value ``v`` (as JSON gives it) fits the field type ``tp``: an int is a
    float too, a bool is neither."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        return any(_conforms(v, a) for a in get_args(tp))
    if tp is type(None):
        return v is None
    if tp is bool:
        return isinstance(v, bool)
    if tp is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if tp is float:
        return isinstance(v, int | float) and not isinstance(v, bool)
    if tp is str:
        return isinstance(v, str)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(v, tuple | list):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_conforms(x, args[0]) for x in v)
        return len(v) == len(args) and all(_conforms(x, a) for x, a in zip(v, args, strict=True))
    return True


#: (singular, plural) of the JSON values a config field type takes, for a config error.
_NOUNS = {int: ("an integer", "integers"), float: ("a number", "numbers"),
          str: ("a string", "strings")}


def _describe(tp: Any) -> str:
    """``str | None`` -> "a string or null", ``tuple[float, ...]`` -> "a list of numbers"."""
    if get_origin(tp) in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(tp))
    if get_origin(tp) is tuple:
        args = get_args(tp)
        many = _NOUNS.get(args[0], (None, str(args[0])))[1]
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {many}"
        return f"a list of {len(args)} {many}"
    if tp is type(None):
        return "null"
    if tp is bool:
        return "true or false"
    return _NOUNS.get(tp, (str(tp),))[0]


def _short(v: Any) -> str:
    v = list(v) if isinstance(v, tuple) else v
    r = json.dumps(v) if isinstance(v, str | int | float | bool | list | type(None)) else repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def tuple_or(v):
    return tuple(v) if isinstance(v, list | tuple) else v


def _pair(v, name: str, source: str) -> tuple[int, int]:
    if isinstance(v, str):
        return parse_wxh(v.replace(",", "x"), f"{source}: {name}")
    try:
        a, b = (int(x) for x in v)
    except (TypeError, ValueError):
        raise ConfigError(f"{source}: {name} must be two integers like 1280x736, got {v!r}") from None
    return a, b


def load_config_file(path: str | Path) -> dict:
    """Read a ``--config`` file (JSON, or YAML when PyYAML is installed) into a dict."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config ({exc.strerror})") from exc
    if p.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise ConfigError(f"{p}: YAML configs need PyYAML; use a .json config") from None
        data = yaml.safe_load(text)
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{p}: not valid JSON at line {exc.lineno}: {exc.msg}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: a config must be a mapping of option names to values")
    return data


#: Options that name files: a resumed run's given value agrees when it names the same file.
_PATH_KEYS = ("splits_dir", "out", "init", "reweight", "augment_table", "boxes",
              "detector_weights", "cache_dir", "label_map")


def resume_config(run_dir: str | Path, given: dict[str, Any],
                  source: str = "options") -> TrainConfig:
    """The config that continues the stopped run in ``run_dir``: its own resolved config
    (``RUN/config.json``), so no original option is needed.

    Args:
        run_dir: the run folder (``--out`` of the stopped run).
        given: options given now, by TrainConfig name; those in :data:`RESUME_FREE` replace
            the run's, every other one must agree with it.
        source: where ``given`` came from, for messages.

    Raises:
        ConfigError: a given option disagrees with the run's (each named with both values).
        CheckpointError: no readable ``config.json`` of this version in ``run_dir``.
    """
    run = Path(run_dir)
    path = run / "config.json"
    redo = "re-run the training without --resume (--force)"
    if not path.is_file():
        raise CheckpointError(f"{path} not found: {run} is not a stopped `bddoia train` run "
                              "(nothing to resume); give the run's --out folder")
    try:
        saved = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: unreadable run config ({type(exc).__name__}); "
                              f"{redo}") from None
    if not isinstance(saved, dict):
        raise CheckpointError(f"{path}: not a run config; {redo}")
    saved = {k: v for k, v in saved.items() if k not in _DERIVED_KEYS}
    lacking = sorted({f.name for f in fields(TrainConfig)} - set(saved))
    if lacking:
        raise CheckpointError(f"{path}: written by another version of bddoia (it lacks "
                              f"{', '.join(lacking)}); {redo}")
    base = TrainConfig.from_mapping({**saved, "out": str(run), "resume": True,
                                     "force": False}, str(path))
    now = TrainConfig.from_mapping({**base.to_dict(), **given}, source)
    diff = [f"{k} {_short(getattr(base, k))} (given {_short(getattr(now, k))})"
            for k in sorted(given) if k not in RESUME_FREE
            and not _same_option(k, getattr(base, k), getattr(now, k))]
    if diff:
        raise ConfigError(f"{path}: the run was made with " + "; ".join(diff)
                          + ". Drop these options to resume with the run's own (only "
                          + ", ".join(sorted(RESUME_FREE - {"resume", "force"}))
                          + " may change)")
    return replace(base, **{k: getattr(now, k) for k in given if k in RESUME_FREE},
                   resume=True, force=False)


def _same_option(key: str, a: Any, b: Any) -> bool:
    if key in _PATH_KEYS and a is not None and b is not None:
        return Path(a).resolve() == Path(b).resolve()
    return a == b
