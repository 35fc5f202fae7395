"""The audit's variant scorer makes every grid variant from the image resized to the model's
input: its u agree with the same transforms applied to the original before the resize (up to
interpolation), and its pixels are those training applies the chosen variant to."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from benchmark_module import load_benchmark
from test_train import make_toy

from bddoia_tools.model.config import ModelConfig
from bddoia_tools.model.registry import create_model
from bddoia_tools.pipelines import data as D
from bddoia_tools.pipelines.audit import DEFAULT_GRID
from bddoia_tools.pipelines.audit.scorer import ModelVariantScorer
from bddoia_tools.pipelines.data import scale_boxes

ORIGINAL = (384, 256)  # (W, H) of the toy images: 4x the model's input each way
INPUT = (96, 64)
NOISE = [k for k, v in enumerate(DEFAULT_GRID) if v.transform == "noise"]
SAME_PIXELS = [k for k in range(len(DEFAULT_GRID)) if k not in NOISE]


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("bench_fullsize")


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return make_toy(tmp_path_factory.mktemp("scorer"), n={"train": 12}, size=ORIGINAL)


def _scorer(splits: Path) -> ModelVariantScorer:
    root = splits.parent
    df = pd.read_parquet(splits / "train.parquet")
    bx = pd.read_parquet(root / "boxes.parquet")
    boxes = [bx[bx["file_name"] == f][["x1", "y1", "x2", "y2"]].to_numpy(np.float32)
             for f in df["file_name"]]
    torch.manual_seed(0)
    mcfg = ModelConfig(name="tiny", image_size=INPUT, hidden=16, width=8)
    model = create_model(mcfg).eval()
    with torch.no_grad():  # random heads give u ~0.495 +- 0.0005; x4 spreads u by ~0.01
        for name, p in model.named_parameters():
            if name.startswith("heads"):
                p.mul_(4.0)
    return ModelVariantScorer(model, {"model": mcfg}, [root / p for p in df["image_path"]],
                              boxes, "all")


def test_resize_first_variants_agree_with_the_original_size_path(toy, bench):
    scorer = _scorer(toy)
    rows = list(range(12))
    new = scorer(rows, DEFAULT_GRID)  # (12, 8)
    old = bench.full_image_variant_scores(scorer, rows, DEFAULT_GRID)
    spread = np.median(old.max(axis=1) - old.min(axis=1))
    assert spread > 0.005  # the variants differ enough for the checks below to mean something
    # pointwise transforms and the flip commute with the resize up to its rounding: well under
    # the spread (boxes left in the original's pixels miss by >= 0.025, the flip mirrored
    # across the original's width by >= 0.03 on the flip)
    np.testing.assert_allclose(new[:, SAME_PIXELS], old[:, SAME_PIXELS], rtol=0, atol=0.006)
    # noise of the same sigma at the model's input is stronger than the original's noise
    # averaged by the resize; the u stays close
    np.testing.assert_allclose(new[:, NOISE], old[:, NOISE], rtol=0, atol=0.01)
    # the chosen variant's u (what the search keeps), and the chosen variant itself
    np.testing.assert_allclose(new.max(axis=1), old.max(axis=1), rtol=0, atol=0.006)
    assert (new.argmax(axis=1) == old.argmax(axis=1)).sum() >= 11


def test_variants_start_from_the_pixels_training_transforms(toy):
    scorer = _scorer(toy)
    data = D.load_split(toy, "train")
    store = D.ImageStore(data, INPUT)  # what materialise transforms for phase-2 AG
    imgs, bxs = scorer.model_inputs([3, 7])
    for img, b, r in zip(imgs, bxs, (3, 7), strict=True):
        assert img.shape == (INPUT[1], INPUT[0], 3)
        np.testing.assert_array_equal(img, store.get(r))
        np.testing.assert_allclose(b, scorer.boxes[r] / 4.0, rtol=1e-6)


def test_scale_boxes_per_axis():
    b = np.array([[128.0, 72.0, 640.0, 360.0]], np.float32)
    np.testing.assert_allclose(scale_boxes(b, (1280, 720), (320, 184)),
                               [[32.0, 18.4, 160.0, 92.0]], rtol=1e-6)
    assert scale_boxes(np.zeros((0, 4)), (1280, 720), (320, 184)).shape == (0, 4)
