"""The audit's model side: the checkpoint loaded once per audit, its predictions of split-table
rows (in memory, no temporary tables) and its scores of augmented variants (torch, imported
lazily: the pure audit modules and their tests never need it)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from bddoia_tools.errors import CheckpointError, ManifestError
from bddoia_tools.pipelines.audit.augment import VariantScorer
from bddoia_tools.pipelines.audit.config import AuditConfig, Variant
from bddoia_tools.pipelines.audit.schema import SCOPES
from bddoia_tools.tables import read_parquet_meta


class CheckpointModel:
    """The audit's checkpoint, loaded on first use and then shared (one load per audit)."""

    def __init__(self, config: AuditConfig):
        self.config = config
        self._loaded: tuple[Any, dict] | None = None

    def get(self) -> tuple[Any, dict]:
        """``(model, config)`` as :func:`bddoia_tools.pipelines.predict.load_model` returns them."""
        if self._loaded is None:
            from bddoia_tools.pipelines.predict import load_model  # lazy: torch

            self._loaded = load_model(self.config.checkpoint, self.config.device)
        return self._loaded


#: ``predictor(split, split_table DataFrame) -> Predictions`` (rows in the table's order).
Predictor = Callable[[str, Any], Any]


@contextmanager
def penultimate_features(model: Any) -> Iterator[list[np.ndarray]]:
    """Collect the model's penultimate features while it runs, batch by batch.

    Each label head reads ``[global, selected local]`` ``(B, 2h)``; the features of an image are
    those inputs of every head side by side, ``(B, n_heads * 2h)`` float32 (the space the model
    itself separates the labels in, where the neighbours' view looks). The list yielded receives
    one array per forward pass, in call order.
    """
    parts: list[np.ndarray] = []
    batch: dict[int, np.ndarray] = {}
    heads = list(model.heads)

    def hook(i: int):
        def grab(_module: Any, inputs: tuple, _output: Any) -> None:
            batch[i] = inputs[0].detach().float().cpu().numpy()
            if len(batch) == len(heads):
                parts.append(np.concatenate([batch[k] for k in range(len(heads))], axis=1))
                batch.clear()
        return grab

    handles = [h.register_forward_hook(hook(i)) for i, h in enumerate(heads)]
    try:
        yield parts
    finally:
        for h in handles:
            h.remove()


def model_predictor(config: AuditConfig, ckpt: CheckpointModel) -> Predictor:
    """Predictions of the checkpoint's model for rows of a split table (a shard, or all), each
    with ``features`` (N, F): the penultimate features (:func:`penultimate_features`)."""

    def run(split: str, df: Any) -> Any:
        from bddoia_tools.pipelines import predict as P  # lazy: torch

        model, cfg = ckpt.get()
        cache = config.cache_dir or P.default_cache_dir(config.splits_dir)
        with penultimate_features(model) as parts:
            pred = P.predict_loaded(model, cfg, config.splits_dir, split, cache_dir=cache,
                                    batch_size=config.batch_size, device=config.device, rows=df)
        feats = np.concatenate(parts) if parts else None
        # the neighbours' view reads them (pipelines.audit.fusion); None if a pass was odd
        pred.features = feats if feats is not None and len(feats) == len(pred.file_name) else None
        return pred

    return run


def default_scorer_factory(config: AuditConfig, ckpt: CheckpointModel | None = None
                           ) -> Callable[[str, Any, Any], VariantScorer]:
    def factory(split: str, df: Any, pred: Any) -> VariantScorer:
        return ModelVariantScorer.from_checkpoint(config, df, pred, ckpt)

    return factory


class ModelVariantScorer:
    """Runs the checkpoint's model on augmented variants of split-table rows (torch, lazily).

    Each row's object boxes are the proposals the model used for the original image (the
    predictions' ``boxes``, scaled back to the image's own pixels), mirrored for the flip.

    Each image is decoded and resized to the model's input once per batch, its boxes scaled with
    it, and every grid variant is made from that resized image: the pixels training applies the
    chosen variant to (``pipelines.data.materialise`` transforms the decoded, resized image),
    so each transform costs the model's input size, not the original's (docs/BENCHMARKS.md,
    Full size).
    """

    def __init__(self, model: Any, model_config: Any, image_paths: Sequence[Path],
                 boxes: Sequence[np.ndarray], scope: str, device: str = "cpu"):
        self.model, self.model_config = model, model_config
        self.image_paths, self.boxes = list(image_paths), list(boxes)
        self.scope_idx = list(SCOPES[scope])
        self.device = device

    @classmethod
    def from_checkpoint(cls, config: AuditConfig, df: Any, pred: Any,
                        ckpt: CheckpointModel | None = None) -> ModelVariantScorer:
        model, model_config = (ckpt or CheckpointModel(config)).get()
        paths = resolve_image_paths(config.splits_dir, df)
        return cls(model, model_config, paths, prediction_boxes(pred, df), config.rules.scope,
                   config.device)

    def model_inputs(self, rows: Sequence[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The rows' images resized to the model's input ``(H, W, 3)`` BGR uint8 and their
        boxes ``(k, 4)`` in those pixels."""
        from bddoia_tools.pipelines import data as D  # lazy: cv2

        size = tuple(self.model_config["model"].image_size)  # (W, H)
        imgs, bxs = [], []
        for r in rows:
            img = D.read_image(self.image_paths[r])
            imgs.append(D.resize(img, size))
            bxs.append(D.scale_boxes(self.boxes[r], (img.shape[1], img.shape[0]), size))
        return imgs, bxs

    def __call__(self, rows: Sequence[int], variants: Sequence[Variant]) -> np.ndarray:
        from bddoia_tools.pipelines import data as D  # lazy: torch
        from bddoia_tools.pipelines import predict as P

        out = np.zeros((len(rows), len(variants)))
        imgs, bxs = self.model_inputs(rows)
        width = float(self.model_config["model"].image_size[0])
        for k, v in enumerate(variants):
            vi = [D.apply_transform(img, v.transform, dict(v.params)) for img in imgs]
            vb = [D.flip_boxes(b, width) if v.transform == "hflip" else b for b in bxs]
            alpha, beta, _ = P.predict_images(self.model, self.model_config, vi, vb,
                                              device=self.device)
            if alpha is None:
                raise CheckpointError("the augmentation search needs an EDL checkpoint")
            u = 2.0 / (np.asarray(alpha, np.float64) + np.asarray(beta, np.float64))
            # u_score over the scope. The flip's remap permutes labels within the actions and
            # within the reasons, so the scope mean is the same before and after remapping.
            out[:, k] = u[:, self.scope_idx].mean(axis=1)
        return out


def prediction_boxes(pred: Any, df: Any) -> list[np.ndarray]:
    """Per row, the proposals the model used ``(k, 4)`` in the image's own pixels."""
    boxes = getattr(pred, "boxes", None)
    mask = getattr(pred, "mask", None)
    if boxes is None or mask is None:
        return [np.zeros((0, 4), np.float32) for _ in range(len(df))]
    w_in, h_in = pred.image_size
    out = []
    for i in range(len(df)):
        w0 = float(df["width"].iloc[i]) if "width" in df.columns else float(w_in)
        h0 = float(df["height"].iloc[i]) if "height" in df.columns else float(h_in)
        b = np.asarray(boxes[i][np.asarray(mask[i], bool)], np.float32)
        out.append(b * np.array([w0 / w_in, h0 / h_in, w0 / w_in, h0 / h_in], np.float32))
    return out


def resolve_image_paths(splits_dir: Path, df: Any) -> list[Path]:
    """Absolute image paths of split-table rows (``image_path`` is relative to ``config.root``)."""
    split = str(df["split"].iloc[0]) if len(df) else "train"
    meta = read_parquet_meta(splits_dir / f"{split}.parquet")
    root = Path((meta.get("config") or {}).get("root") or splits_dir.parent)
    if "image_path" not in df.columns:
        raise ManifestError(f"{splits_dir / (split + '.parquet')}: no image_path column; "
                            "re-run `bddoia splits`")
    return [Path(p) if Path(p).is_absolute() else root / p for p in df["image_path"]]
