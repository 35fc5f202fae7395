"""`bddoia train --amp` on the CPU (bfloat16 autocast): finite losses, float32 checkpoints that
load without it, recorded in the run's config and kept by --resume; the model's forward under
float16 autocast (what CUDA runs) holds its masking constant. tests/test_gpu.py runs the CUDA
float16 path with its loss scaler."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pandas as pd
import pytest
import torch
from click.testing import CliRunner
from test_train import make_toy

from bddoia_tools.cli import cli
from bddoia_tools.errors import ConfigError
from bddoia_tools.model.checkpoint import load_checkpoint
from bddoia_tools.model.config import ModelConfig
from bddoia_tools.model.registry import create_model
from bddoia_tools.pipelines import precision
from bddoia_tools.pipelines.precision import MixedPrecision

SIZE = (96, 64)


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return make_toy(tmp_path_factory.mktemp("amp"), n={"train": 24, "val": 8, "test": 8})


def _train(toy: Path, out: Path, *extra: str) -> str:
    cfg = out.parent / "tiny.json"
    cfg.write_text(json.dumps({"hidden": 16, "width": 8, "torch_threads": 1,
                               "cache_dir": str(out.parent / "cache")}))
    res = CliRunner().invoke(cli, ["train", str(toy), "--out", str(out), "--config", str(cfg),
                                   "--image-size", "96x64", "--batch-size", "8", "--seed", "0",
                                   *extra])
    assert res.exit_code == 0, res.output
    return res.output


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_the_forward_pass_under_autocast_is_finite_with_padded_boxes(dtype):
    torch.manual_seed(0)
    m = create_model(ModelConfig(image_size=SIZE, hidden=16, width=8)).train()
    g = torch.Generator().manual_seed(0)
    images = torch.rand(3, 3, SIZE[1], SIZE[0], generator=g)
    xy = torch.rand(3, 20, 2, generator=g) * torch.tensor([60.0, 40.0])
    boxes = torch.cat([xy, xy + 8.0], dim=-1)
    mask = torch.ones(3, 20, dtype=torch.bool)
    mask[0, 5:] = False  # padded proposals, and an image without any
    mask[1] = False
    with torch.autocast("cpu", dtype=dtype):
        raw = m(boxes, mask, images=images)["raw"]
    assert raw.dtype == dtype and torch.isfinite(raw).all()


def test_train_amp_on_the_cpu_and_its_checkpoint_without_it(toy, tmp_path):
    out = _train(toy, tmp_path / "amp", "--amp", "--epochs", "2")
    assert "mixed precision" in out
    assert ("no bfloat16 instructions" in out) == (not precision.cpu_has_bfloat16())
    run = tmp_path / "amp"
    assert json.loads((run / "config.json").read_text())["amp"] is True
    m = pd.read_parquet(run / "metrics.parquet")
    assert len(m) == 2 and all(math.isfinite(v) for v in [*m["train_loss"], *m["val_loss"]])
    ck = load_checkpoint(run / "best.pt")
    assert ck["train_config"]["amp"] is True
    dtypes = {v.dtype for v in ck["state_dict"].values() if v.is_floating_point()}
    assert dtypes == {torch.float32}
    res = CliRunner().invoke(cli, ["evaluate", "--checkpoint", str(run / "best.pt"), str(toy),
                                   "--split", "test", "--out", str(tmp_path / "eval"),
                                   "--cache-dir", str(tmp_path / "cache")])
    assert res.exit_code == 0, res.output
    # autocast did run: the same seed in float32 rounds every step differently
    _train(toy, tmp_path / "f32", "--epochs", "2")
    f32 = pd.read_parquet(tmp_path / "f32" / "metrics.parquet")
    assert not m["train_loss"].equals(f32["train_loss"])
    pd.testing.assert_series_equal(m["train_loss"], f32["train_loss"], rtol=1e-2)
    assert json.loads((tmp_path / "f32" / "config.json").read_text())["amp"] is False


def test_resume_keeps_amp_and_refuses_a_change(toy, tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    _train(toy, ref, "--amp", "--epochs", "3")
    _train(toy, run, "--amp", "--epochs", "2")
    res = CliRunner().invoke(cli, ["train", "--resume", str(run), "--no-amp", "--epochs", "3"])
    assert res.exit_code == 1
    assert "the run was made with amp true (given false)" in res.output
    res = CliRunner().invoke(cli, ["train", "--resume", str(run), "--epochs", "3"])
    assert res.exit_code == 0, res.output
    assert json.loads((run / "config.json").read_text())["amp"] is True
    cols = ["epoch", "train_loss", "val_loss", "val_auc"]
    pd.testing.assert_frame_equal(pd.read_parquet(ref / "metrics.parquet")[cols],
                                  pd.read_parquet(run / "metrics.parquet")[cols])


def test_the_loss_scaler_path_resumes_with_its_scale(toy, tmp_path, monkeypatch):
    """CUDA's float16 with a loss scaler, run on the CPU: last.pt carries the scaler, and a
    resumed run continues it (3 steps per epoch since the last overflow: 6 after two epochs
    whether or not it was interrupted; a scaler restarted on resume would count 3)."""
    monkeypatch.setitem(precision.AMP_DTYPES, "cpu", torch.float16)
    ref, run = tmp_path / "ref", tmp_path / "run"
    _train(toy, ref, "--amp", "--epochs", "2")
    _train(toy, run, "--amp", "--epochs", "1")
    res = CliRunner().invoke(cli, ["train", "--resume", str(run), "--epochs", "2"])
    assert res.exit_code == 0, res.output
    states = [torch.load(d / "last.pt", weights_only=True)["extra"]["amp_scaler"]
              for d in (ref, run)]
    assert states[0] == states[1] and states[0]["_growth_tracker"] == 6
    assert states[0]["scale"] > 1
    cols = ["epoch", "train_loss", "val_loss"]
    pd.testing.assert_frame_equal(pd.read_parquet(ref / "metrics.parquet")[cols],
                                  pd.read_parquet(run / "metrics.parquet")[cols])


def test_amp_on_a_cpu_without_bfloat16_says_it_is_slower(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_bfloat16", lambda: False)
    assert "no bfloat16 instructions" in precision.amp_note("cpu")
    assert precision.amp_note("cuda") is None
    monkeypatch.setattr(precision, "cpu_has_bfloat16", lambda: True)
    assert precision.amp_note("cpu") is None


def test_mixed_precision_settings_per_device():
    assert MixedPrecision(False, "cpu").describe() == "float32"
    cpu = MixedPrecision(True, "cpu")
    assert cpu.dtype is torch.bfloat16 and cpu.scaler is None and cpu.state_dict() is None
    assert cpu.describe() == "bfloat16 autocast"
    with pytest.raises(ConfigError, match="--amp runs on cuda or cpu, not 'meta'"):
        MixedPrecision(True, "meta")
    assert MixedPrecision(False, "meta").forward(lambda x: {"raw": x}, 1) == {"raw": 1}
