"""Run a trained checkpoint: over a split (:func:`predict`) or over given images
(:func:`image_outputs`: the audit scores augmented variants with it, ``bddoia explain`` draws it).

Everything the model needs is read from the checkpoint (model config, label map, how proposals
were made), so no model flags are repeated.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bddoia_tools.labels import LabelMap
from bddoia_tools.model.heads import get_head
from bddoia_tools.pipelines.data import (
    ImageItems,
    ImageStore,
    SplitData,
    base_entries,
    load_split,
    resize,
    scale_boxes,
    to_tensor_array,
)
from bddoia_tools.pipelines.features import (
    forward_batch,
    make_proposals,
    make_source,
    resolve_proposal_kind,
)
from bddoia_tools.progress import progress
from bddoia_tools.schema import BOXES_FILE


@dataclass
class Predictions:
    """Model outputs for one split, in the row order of the split table."""

    split: str
    file_name: list[str]
    y: np.ndarray  # (N, 25) int8 ground truth
    p: np.ndarray  # (N, 25) float64 expected probability
    alpha: np.ndarray | None  # (N, 25) float64; None for the BCE head (no faked evidence)
    beta: np.ndarray | None
    selector_weights: np.ndarray  # (N, n_selectors, k) float32 softmax weights of kept boxes
    selected: np.ndarray  # (N, n_selectors, k) int64 indices into ``boxes``
    boxes: np.ndarray  # (N, P, 4) float32 candidate boxes, model-input pixels
    mask: np.ndarray  # (N, P) bool
    image_size: tuple[int, int]  # (W, H) of the model input
    head: str
    #: (N, D) float32 penultimate features of each row, for the audit's neighbours' view; None
    #: where they were not captured
    features: np.ndarray | None = None

    @classmethod
    def from_outputs(cls, data: SplitData, props, out: dict, model_config) -> Predictions:
        """The one constructor: :func:`infer`'s ``out`` over ``data``'s rows with proposals
        ``props`` (``boxes``, ``mask``) of a model with ``model_config`` (a ModelConfig)."""
        return cls(
            split=data.split, file_name=data.file_names, y=data.y.astype(np.int8), p=out["p"],
            alpha=out["alpha"], beta=out["beta"], selector_weights=out["selector_weights"],
            selected=out["selected"], boxes=props.boxes, mask=props.mask,
            image_size=tuple(model_config.image_size), head=model_config.head,
        )

    @property
    def u(self) -> np.ndarray | None:
        """``2 / S`` per label, or None for BCE."""
        return None if self.alpha is None else 2.0 / (self.alpha + self.beta)


def default_cache_dir(splits_dir: str | Path) -> Path:
    """Where features are cached unless told: beside the splits folder."""
    return Path(splits_dir).resolve().parent / "feature_cache"


def load_model(checkpoint: str | Path, device: str = "cpu", label_map: LabelMap | None = None):
    """``(model, config)`` of a checkpoint, in eval mode on ``device``.

    ``config`` is a dict: ``bddoia_tools.model`` (ModelConfig), ``train`` (the training config dict),
    ``label_map`` (LabelMap), ``checkpoint`` (the loaded dict, without tensors removed).
    """
    from bddoia_tools.model.checkpoint import load_checkpoint, restore_model

    ckpt = load_checkpoint(checkpoint)
    model, mcfg = restore_model(ckpt, label_map=label_map)
    lm = LabelMap.from_dict(ckpt["label_map"], source=str(checkpoint))
    return model.to(device).eval(), {"model": mcfg, "train": ckpt["train_config"],
                                     "label_map": lm, "epoch": ckpt["epoch"],
                                     "metrics": ckpt["metrics"], "path": str(checkpoint)}


def infer(model, source, *, batch_size: int = 64, device: str = "cpu", epoch: int | None = None,
          objective=None, desc: str | None = None) -> dict:
    """Run ``bddoia_tools.model`` over every item of a source (see pipelines/features.py), in order.

    Returns numpy ``raw``-derived ``alpha``, ``beta`` (None for BCE), ``p``, ``selector_weights``,
    ``selected`` and, when ``epoch`` is given, the mean objective ``loss`` at that epoch (with
    ``objective``, the settings of the model's head, ``Head.objective_type``; default its defaults).
    ``desc`` names a progress bar (plain lines off a terminal) over the batches; None shows none
    (training's validation pass has its own epoch line).
    """
    import torch

    model.eval()
    parts: dict[str, list] = {"alpha": [], "beta": [], "p": [], "w": [], "sel": []}
    total, count = 0.0, 0
    with torch.no_grad():
        starts = range(0, len(source), batch_size)
        for s in starts if desc is None else progress(starts, total=len(starts), desc=desc,
                                                       unit="batch"):
            b = source.batch(np.arange(s, min(s + batch_size, len(source))))
            out = forward_batch(model, b, device)
            alpha, beta, p = model.outputs(out["raw"])
            if epoch is not None:
                _, per = model.objective(out["raw"], b["y"].to(device), epoch, objective)
                total += float(per.sum())
                count += len(per)
            if alpha is not None:
                parts["alpha"].append(alpha.double().cpu().numpy())
                parts["beta"].append(beta.double().cpu().numpy())
            parts["p"].append(p.double().cpu().numpy())
            parts["w"].append(out["selector_weights"].float().cpu().numpy())
            parts["sel"].append(out["selected"].cpu().numpy())
    def cat(k):
        return np.concatenate(parts[k]) if parts[k] else None
    return {"alpha": cat("alpha"), "beta": cat("beta"), "p": cat("p"),
            "selector_weights": cat("w"), "selected": cat("sel"),
            "loss": total / count if count else float("nan")}


def split_source(model, cfg: dict, splits_dir: str | Path, split: str, *,
                 cache_dir: str | Path | None, boxes: str | Path | None = None,
                 device: str = "cpu", use_cache: bool = True, rows=None):
    """``(SplitData, Proposals, source)`` for running a checkpoint's model over a split, or over
    ``rows`` of its table (a DataFrame in memory, e.g. one shard's rows)."""
    data = load_split(splits_dir, split, rows)
    tc = cfg["train"]
    mcfg = cfg["model"]
    kind = tc.get("proposals_resolved") or tc.get("proposals", "auto")
    if boxes is not None:
        kind = "table"
    table = boxes if boxes is not None else None
    if kind == "table" and table is None:
        # the table the run used, else ROOT/boxes.parquet of this dataset
        used = tc.get("boxes_resolved")
        auto = data.root / BOXES_FILE
        table = auto if auto.is_file() else used
    kind, table_p = resolve_proposal_kind(kind, table, mcfg.detector_weights, data.root)
    cache_root = Path(cache_dir) if cache_dir is not None else default_cache_dir(splits_dir)
    props = make_proposals(model, data, kind, table_p, cache_root=cache_root, device=device)
    items = ImageItems(ImageStore(data, mcfg.image_size), props, base_entries(data),
                       label_map=cfg["label_map"])
    source, _ = make_source(model, items, use_cache=use_cache, cache_root=cache_root,
                            proposals_source=props.source, device=device, desc=f"{split} features")
    return data, props, source


def predict(checkpoint: str | Path, splits_dir: str | Path, split: str, *,
            cache_dir: str | Path | None = None, batch_size: int = 64, device: str = "cpu",
            boxes: str | Path | None = None) -> Predictions:
    """Predictions of ``checkpoint`` for every image of ``splits_dir/{split}.parquet``.

    Args:
        checkpoint: a ``.pt`` written by ``bddoia train``.
        splits_dir: folder with ``{train,val,test}.parquet``.
        split: which split.
        cache_dir: feature cache (frozen extractors); default ``<splits_dir>/../feature_cache``.
        boxes: a boxes table to use instead of the one the run used.

    Raises:
        CheckpointError, ManifestError, ConfigError: with what to fix.
    """
    model, cfg = load_model(checkpoint, device)
    return predict_loaded(model, cfg, splits_dir, split, cache_dir=cache_dir,
                          batch_size=batch_size, device=device, boxes=boxes)


def predict_loaded(model, cfg: dict, splits_dir: str | Path, split: str, *,
                   cache_dir: str | Path | None = None, batch_size: int = 64,
                   device: str = "cpu", boxes: str | Path | None = None,
                   rows=None) -> Predictions:
    """:func:`predict` for a model already loaded with :func:`load_model`; ``rows``: only these
    rows of the split table (a DataFrame, kept in its order)."""
    data, props, source = split_source(model, cfg, splits_dir, split, cache_dir=cache_dir,
                                       boxes=boxes, device=device, rows=rows)
    out = infer(model, source, batch_size=batch_size, device=device,
                desc=f"{split}: {len(data.file_names)} images")
    return Predictions.from_outputs(data, props, out, cfg["model"])


def image_outputs(model, config: dict, images: list[np.ndarray], boxes: list[np.ndarray], *,
                  device: str = "cpu", batch_size: int = 32) -> dict:
    """Run a model on images directly (the one place the model sees raw images).

    Args:
        model, config: from :func:`load_model`.
        images: BGR uint8 images of any size.
        boxes: per image, ``(k, 4)`` x1, y1, x2, y2 in that image's own pixels (k may be 0);
            the best ``max_proposals`` first.

    Returns:
        ``alpha``, ``beta`` (N, 25) float64 (None without evidence), ``p`` (N, 25) float64,
        ``selector_weights`` (N, n_selectors, k) float32, ``selected`` (N, n_selectors, k) int64.
    """
    import torch

    mcfg = config["model"]
    w, h = mcfg.image_size
    n, pmax = len(images), mcfg.max_proposals
    if len(boxes) != n:
        raise ValueError(f"{n} images but {len(boxes)} box arrays")
    parts: dict[str, list] = {"alpha": [], "beta": [], "p": [], "w": [], "sel": []}
    model.eval()
    for s in range(0, n, batch_size):
        imgs, bx, mk = [], [], []
        for img, b in zip(images[s : s + batch_size], boxes[s : s + batch_size], strict=True):
            imgs.append(to_tensor_array(resize(img, (w, h))))
            b = scale_boxes(np.asarray(b, np.float32).reshape(-1, 4)[:pmax],
                            (img.shape[1], img.shape[0]), (w, h))
            scaled = np.zeros((pmax, 4), np.float32)
            scaled[: len(b)] = b
            m = np.zeros(pmax, bool)
            m[: len(b)] = True
            bx.append(scaled)
            mk.append(m)
        with torch.no_grad():
            out = model(torch.from_numpy(np.stack(bx)).to(device),
                        torch.from_numpy(np.stack(mk)).to(device),
                        images=torch.from_numpy(np.stack(imgs)).to(device))
            alpha, beta, p = model.outputs(out["raw"])
        parts["p"].append(p.double().cpu().numpy())
        parts["w"].append(out["selector_weights"].float().cpu().numpy())
        parts["sel"].append(out["selected"].cpu().numpy())
        if alpha is not None:
            parts["alpha"].append(alpha.double().cpu().numpy())
            parts["beta"].append(beta.double().cpu().numpy())
    evidential = get_head(mcfg.head).evidential

    def cat(k):
        return np.concatenate(parts[k]) if parts[k] else None

    return {"alpha": cat("alpha") if evidential else None,
            "beta": cat("beta") if evidential else None,
            "p": cat("p") if parts["p"] else np.zeros((0, 25)),
            "selector_weights": cat("w"), "selected": cat("sel")}


def predict_images(model, config: dict, images: list[np.ndarray], boxes: list[np.ndarray], *,
                   device: str = "cpu", batch_size: int = 32):
    """``(alpha, beta, p)`` of :func:`image_outputs` (alpha/beta None for BCE)."""
    out = image_outputs(model, config, images, boxes, device=device, batch_size=batch_size)
    return out["alpha"], out["beta"], out["p"]
