"""``bddoia train``: phase 1 or phase 2 training of the object-induced model."""

from __future__ import annotations

from pathlib import Path

import click

from bddoia_tools.cli import (
    check_device_option,
    echo_err,
    force_option,
    label_map_option,
    seed_option,
    wxh_callback,
)
from bddoia_tools.model.heads import list_heads
from bddoia_tools.model.options import EDL_LOSSES, EVIDENCE_FUNCTIONS, REDUCTIONS
from bddoia_tools.model.registry import list_models
from bddoia_tools.progress import result


def _four_floats(v: str | None) -> tuple[float, ...] | None:
    if v is None:
        return None
    try:
        out = tuple(float(x) for x in v.split(","))
    except ValueError:
        out = ()
    if len(out) != 4 or not all(x > 0 for x in out):
        raise click.BadParameter(f"{v!r}: give 4 numbers > 0 as F,S,L,R, e.g. 1,1,2,2")
    return out


@click.command()
@click.argument("splits_dir", type=click.Path(file_okay=False, path_type=Path), required=False)
@click.option("--out", "out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Run folder (checkpoints, metrics.parquet, config.json, dynamics.npz).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False, path_type=Path),
              help="JSON (or YAML) file of TrainConfig options; flags override it.")
@click.option("--model", type=click.Choice(list_models()), default=None,
              help="Registered model (default tiny; oia-r50 is the paper's).")
@click.option("--head", type=click.Choice(list_heads()), default=None,
              help="edl: evidential Beta per label (default); bce: the original OIA head.")
@click.option("--loss", type=click.Choice(EDL_LOSSES), default=None,
              help="EDL loss (default digamma).")
@click.option("--loss-reduction", type=click.Choice(REDUCTIONS), default=None,
              help="Both heads: group_mean (default; mean over actions + mean over "
                   "explanations, the OIA head's) or sum (the paper's EDL objective).")
@click.option("--pos-weight/--no-pos-weight", "pos_weight", default=None,
              help="Weigh positive actions [1, 1, 2, 2] (OIA's pos_weight) in both heads "
                   "(default on).")
@click.option("--action-pos-weight", callback=lambda ctx, param, v: _four_floats(v),
              default=None, metavar="F,S,L,R",
              help="With --pos-weight: the positive weight of each action (default 1,1,2,2).")
@click.option("--kl-scale", type=click.FloatRange(min=0), default=None,
              help="EDL: weight of the annealed KL term once fully on (default 1; "
                   "docs/MODEL.md, Heads and losses).")
@click.option("--logit-bce", type=click.FloatRange(min=0), default=None,
              help="EDL: weight of a BCE on the evidence logit ln e+ - ln e- (default 2; 0 = the "
                   "paper's objective; "
                   "docs/MODEL.md, Heads and losses).")
@click.option("--sp-perturb", type=click.FloatRange(min=0), default=None,
              help="SP: relative perturbation of each per-action copy at phase-2 start "
                   "(default 0.05; 0 = exact copies).")
@click.option("--evidence", type=click.Choice(EVIDENCE_FUNCTIONS), default=None,
              help="Evidence function of the EDL head (default exp).")
@click.option("--epochs", type=click.IntRange(min=1), default=None, help="Default 50.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None,
              help="Global batch size (paper: 4).")
@click.option("--image-size", callback=wxh_callback, default=None, help="WxH (paper: 1280x736).")
@click.option("--lr", type=float, default=None, help="Default 1e-3 (phase 1), 1e-5 (phase 2).")
@click.option("--weight-decay", type=float, default=None, help="Default 1e-4 / 1e-6.")
@click.option("--lr-step", type=click.IntRange(min=1), default=None,
              help="Epochs between lr x0.1 (default 10 / 5).")
@click.option("--early-stop", type=click.Choice(["auto", "val_loss", "val_auc"]), default=None,
              help="Metric for early stopping and best.pt; auto (default): val_auc for the EDL "
              "head (its annealed KL term makes val_loss grow early), val_loss for BCE.")
@click.option("--patience", type=click.IntRange(min=1), default=None, help="Default 10 epochs.")
@click.option("--augment/--no-augment", "augment", default=None,
              help="Conventional AG: brightness, contrast, colour, noise (p=0.5 each).")
@click.option("--phase", type=click.Choice(["1", "2"]), default=None, help="Default 1.")
@click.option("--init", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Start from this checkpoint (phase 2: the best phase-1 weights).")
@click.option("--reweight", type=click.Path(path_type=Path), default=None,
              help="RW table (split, file_name, weight, rule), e.g. AUDIT/reweighting.")
@click.option("--augment-table", type=click.Path(path_type=Path), default=None,
              help="AG table (split, file_name, transform, params), e.g. "
                   "AUDIT/augmentation_candidates.")
@click.option("--audit-every", type=click.IntRange(min=0), default=None,
              help="Phase 2: re-compute the RW and AG tables with the current model every N "
                   "epochs (through the audit library); 0 = never.")
@click.option("--audit-scores", type=click.Choice(["auto", "in_sample", "out_of_fold"]),
              default=None,
              help="--audit-every: score train with fold models (out_of_fold; the folds of the "
                   "--reweight table's `bddoia audit --folds` run, frozen backbone) or with the "
                   "model being trained (in_sample); auto (default): out_of_fold when that audit "
                   "was.")
@click.option("--separate-selectors/--shared-selector", "separate_selectors", default=None,
              help="SP: one object selector per action.")
@click.option("--top-k", type=click.IntRange(min=1), default=None, help="Objects kept (10).")
@click.option("--freeze-backbone/--train-backbone", default=None,
              help="tiny: freeze the CNN so features come from the cache.")
@click.option("--boxes", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Proposals table (e.g. synth's boxes.parquet); default ROOT/boxes.parquet.")
@click.option("--proposals", type=click.Choice(["auto", "table", "detector", "grid"]),
              default=None, help="Where boxes come from (default auto).")
@click.option("--detector-weights", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="Local torchvision fasterrcnn_resnet50_fpn state_dict (oia-r50).")
@click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Feature cache (default SPLITS_DIR/../feature_cache).")
@click.option("--no-cache", is_flag=True, default=False,
              help="Never read the feature cache or the decoded-image cache.")
@click.option("--device", default=None, callback=check_device_option,
              help="cpu (default) or cuda.")
@click.option("--amp/--no-amp", "amp", default=None,
              help="Mixed precision in the training steps: float16 autocast with loss scaling "
                   "on CUDA, bfloat16 autocast on the CPU; weights and checkpoints stay float32 "
                   "(default off).")
@click.option("--threads", type=click.IntRange(min=0), default=None,
              help="Image-decoding threads (0 = the CPUs free for this run; default).")
@click.option("--torch-threads", type=click.IntRange(min=0), default=None,
              help="torch intra-op threads (0 = the CPUs free for this run, so a busy machine "
                   "gets fewer; default).")
@click.option("--resume", "resume", type=click.Path(file_okay=False, path_type=Path),
              default=None, metavar="RUN",
              help="Continue the stopped run RUN from its last.pt with its own config.json: no "
                   "other option is needed; options given must agree with the run's, except "
                   "--epochs, --patience, --device and the thread and cache options.")
@label_map_option
@seed_option(0)
@force_option
def train(splits_dir, out, config_file, no_cache, resume, force, seed, label_map, **opts):
    """Train the object-induced (evidential) model on SPLITS_DIR.

    \b
    Examples:
      bddoia train C/splits --out runs/edl --epochs 30 --image-size 256x144 --batch-size 32
      bddoia train C/splits --out runs/bce --head bce
      bddoia train C/splits --out runs/r50 --model oia-r50 --detector-weights frcnn.pt \\
          --device cuda --amp
      bddoia train C/splits --out runs/p2 --phase 2 --init runs/edl/best.pt \\
          --separate-selectors --reweight A/reweighting --augment-table A/augmentation_candidates
      bddoia train --resume runs/edl --epochs 40
    """
    from bddoia_tools.pipelines.train import TrainConfig, load_config_file
    from bddoia_tools.pipelines.train import train as run_train
    from bddoia_tools.pipelines.train_config import resume_config

    ctx = click.get_current_context()
    given = {name for name in ctx.params
             if ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE}
    base: dict = load_config_file(config_file) if config_file else {}
    for k, v in opts.items():
        if v is not None:
            base[k] = int(v) if k == "phase" else (str(v) if isinstance(v, Path) else v)
    if no_cache:
        base["use_cache"] = False
    if "seed" in given or ("seed" not in base and resume is None):
        base["seed"] = seed
    if label_map is not None:
        base["label_map"] = str(label_map)
    source = str(config_file or "options")
    if resume is not None:
        base.update({k: str(v) for k, v in (("splits_dir", splits_dir), ("out", out))
                     if v is not None})
        if force:
            base["force"] = True
        cfg = resume_config(resume, base, source)
    else:
        if splits_dir is None or out is None:
            raise click.UsageError("give SPLITS_DIR and --out (or --resume RUN to continue a "
                                   "stopped run)")
        base.update({"splits_dir": str(splits_dir), "out": str(out), "force": force})
        cfg = TrainConfig.from_mapping(base, source)
    if cfg.amp:
        from bddoia_tools.pipelines.precision import amp_note  # lazy: torch

        if note := amp_note(cfg.device):
            echo_err(note)
    s = run_train(cfg)
    echo_err(f"trained {s.epochs_completed} epochs on {s.train_images} images in {s.seconds:.1f} s "
             f"({s.train_images_per_s:.0f} images/s, "
             f"{'cached features' if s.cached_features else 'from images'}"
             f"{', mixed precision' if cfg.amp else ''})")
    echo_err(f"best epoch {s.best_epoch}: {s.monitor} {s.best_score:.4f}; "
             f"val action F1all {s.val.get('val_action_F1all', float('nan')):.3f}, "
             f"explanation F1all {s.val.get('val_reason_F1all', float('nan')):.3f}")
    result(s.best_checkpoint)
