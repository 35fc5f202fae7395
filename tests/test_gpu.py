"""The CUDA paths: device selection, mixed precision, checkpoints moving between CUDA and CPU.

Every test but the last carries the ``gpu`` marker (deselected by default; ``-m gpu`` runs them
and, on a machine without CUDA, each skips saying so). The last (``slow``) runs the CPU dry run
of benchmarks/gpu_check.sh, the script that checks the whole GPU path on a GPU machine.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bddoia_tools.errors import ConfigError
from bddoia_tools.model.checkpoint import load_checkpoint, restore_model, save_checkpoint
from bddoia_tools.model.devices import check_device
from bddoia_tools.model.network import ModelConfig
from bddoia_tools.model.registry import create_model

ROOT = Path(__file__).resolve().parents[1]
SIZE = (96, 64)
NO_CUDA = "needs a CUDA device (torch.cuda.is_available() is False here)"


@pytest.fixture
def cuda() -> torch.device:
    if not torch.cuda.is_available():
        pytest.skip(NO_CUDA)
    return torch.device("cuda")


def _model() -> torch.nn.Module:
    torch.manual_seed(0)
    return create_model(ModelConfig(image_size=SIZE, hidden=32, width=16))


def _inputs(device: torch.device, b: int = 3, p: int = 20):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(b, 3, SIZE[1], SIZE[0], generator=g)
    xy = torch.rand(b, p, 2, generator=g) * torch.tensor([60.0, 40.0])
    boxes = torch.cat([xy, xy + torch.rand(b, p, 2, generator=g) * 30 + 4], dim=-1)
    mask = torch.ones(b, p, dtype=torch.bool)
    return images.to(device), boxes.to(device), mask.to(device)


@pytest.mark.gpu
def test_device_selection_accepts_every_cuda_index_and_refuses_the_next(cuda):
    n = torch.cuda.device_count()
    assert check_device("cuda") == "cuda"
    for i in range(n):
        assert check_device(f"cuda:{i}") == f"cuda:{i}"
    with pytest.raises(ConfigError, match=f"has {n} CUDA device"):
        check_device(f"cuda:{n}")


@pytest.mark.gpu
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_mixed_precision_step_is_finite_and_matches_float32(cuda, dtype):
    if dtype is torch.bfloat16 and not torch.cuda.is_bf16_supported():
        pytest.skip("this GPU has no bfloat16")
    m = _model().to(cuda).train()
    images, boxes, mask = _inputs(cuda)
    y = torch.randint(0, 2, (3, 25), generator=torch.Generator().manual_seed(1)).to(cuda)
    with torch.no_grad():
        ref = m(boxes, mask, images=images)["raw"].float()
    scaler = torch.amp.GradScaler("cuda", enabled=dtype is torch.float16)
    with torch.autocast("cuda", dtype=dtype):
        out = m(boxes, mask, images=images)
        loss, _ = m.objective(out["raw"], y, 5)
    assert torch.isfinite(loss)
    # bfloat16 keeps 8 mantissa bits, float16 11: about 0.2 and 0.03 on these logits
    tol = {"rtol": 0.05, "atol": 0.3} if dtype is torch.bfloat16 else {"rtol": 0.01, "atol": 0.05}
    torch.testing.assert_close(out["raw"].float(), ref, **tol)
    scaler.scale(loss).backward()
    for name, prm in m.named_parameters():
        assert prm.grad is not None and torch.isfinite(prm.grad).all(), name


@pytest.mark.gpu
def test_a_cuda_checkpoint_loads_on_the_cpu_and_back(cuda, tmp_path):
    m = _model().to(cuda).eval()
    images, boxes, mask = _inputs(cuda)
    with torch.no_grad():
        on_gpu = m(boxes, mask, images=images)["raw"]
    path = tmp_path / "gpu.pt"
    save_checkpoint(path, m, train_config={"device": "cuda"}, epoch=0)
    ck = load_checkpoint(path)  # map_location="cpu": opens on a machine without CUDA
    assert all(t.device.type == "cpu" for t in ck["state_dict"].values()
               if isinstance(t, torch.Tensor))
    cpu_model, _ = restore_model(ck)
    cpu_model.eval()
    with torch.no_grad():
        on_cpu = cpu_model(*[t.cpu() for t in (boxes, mask)], images=images.cpu())["raw"]
    torch.testing.assert_close(on_cpu, on_gpu.cpu(), rtol=1e-4, atol=1e-4)
    back = tmp_path / "cpu.pt"
    save_checkpoint(back, cpu_model, train_config={"device": "cpu"}, epoch=0)
    again, _ = restore_model(load_checkpoint(back))
    again = again.to(cuda).eval()
    with torch.no_grad():
        torch.testing.assert_close(again(boxes, mask, images=images)["raw"], on_gpu,
                                   rtol=1e-4, atol=1e-4)


@pytest.mark.gpu
def test_train_amp_on_cuda_scales_the_loss_and_saves_float32(cuda, tmp_path):
    """`train --amp` on CUDA: float16 autocast with a loss scaler whose state last.pt carries;
    finite losses; best.pt is float32 and predicts on the CPU without --amp."""
    from test_train import make_toy

    from bddoia_tools.pipelines.predict import predict
    from bddoia_tools.pipelines.train import TrainConfig, train

    splits = make_toy(tmp_path / "toy", n={"train": 24, "val": 8, "test": 8})
    run = tmp_path / "run"
    cfg = TrainConfig(splits_dir=str(splits), out=str(run), image_size=SIZE, epochs=2,
                      batch_size=8, hidden=32, width=16, seed=0, device="cuda", amp=True,
                      cache_dir=str(tmp_path / "cache"))
    s = train(cfg)
    assert s.epochs_completed == 2
    last = torch.load(run / "last.pt", weights_only=True)
    assert last["train_config"]["amp"] is True
    scaler = last["extra"]["amp_scaler"]
    assert scaler is not None and scaler["scale"] > 0  # float16: the loss was scaled
    for row in last["extra"]["metrics_rows"]:
        assert all(math.isfinite(row[k]) for k in ("train_loss", "val_loss")), row
    ck = load_checkpoint(run / "best.pt")
    assert {t.dtype for t in ck["state_dict"].values() if t.is_floating_point()} == \
        {torch.float32}
    pred = predict(run / "best.pt", splits, "test", cache_dir=tmp_path / "cache", device="cpu")
    assert np.isfinite(pred.alpha).all() and np.isfinite(pred.beta).all()


@pytest.mark.gpu
def test_train_amp_on_cuda_resumes_with_its_loss_scale(cuda, tmp_path):
    """An interrupted --amp run resumed carries on with the loss scaler of an uninterrupted
    one (its scale and its count of steps since the last overflow)."""
    from test_train import make_toy

    from bddoia_tools.pipelines.train import TrainConfig, train

    splits = make_toy(tmp_path / "toy", n={"train": 24, "val": 8, "test": 8})
    kw = {"splits_dir": str(splits), "image_size": SIZE, "batch_size": 8, "hidden": 32,
          "width": 16, "seed": 0, "device": "cuda", "amp": True,
          "cache_dir": str(tmp_path / "cache")}
    train(TrainConfig(out=str(tmp_path / "ref"), epochs=2, **kw))
    train(TrainConfig(out=str(tmp_path / "run"), epochs=1, **kw))
    train(TrainConfig(out=str(tmp_path / "run"), epochs=2, resume=True, **kw))
    ref, run = (torch.load(tmp_path / d / "last.pt", weights_only=True) for d in ("ref", "run"))
    assert run["epoch"] == 1 and run["train_config"]["amp"] is True
    assert run["extra"]["amp_scaler"] == ref["extra"]["amp_scaler"]
    assert all(math.isfinite(r["train_loss"]) for r in run["extra"]["metrics_rows"])


@pytest.mark.slow  # a dozen fresh interpreters: about a minute of CPU
def test_gpu_check_dry_run_on_the_cpu(tmp_path):
    env = dict(os.environ, PYTHON=sys.executable)
    p = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--device", "cpu",
                        "--work", str(tmp_path / "gc"), "--n", "60"],
                       capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    out = p.stdout
    for line in ("gpu_check: CPU dry run", "mixed precision on", "losses recorded, all finite",
                 "images/s (process start", "gloo all_reduce over 1 process(es) ok",
                 "torchrun --nproc_per_node 1: process group and one training epoch",
                 "the checkpoint evaluates and audits on the CPU", "all checks passed"):
        assert line in out, (line, out[-3000:])
