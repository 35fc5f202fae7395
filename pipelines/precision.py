"""Mixed precision for training steps (``bddoia train --amp``).

The forward pass runs under ``torch.autocast``: float16 on CUDA, with a ``GradScaler`` that
scales the loss so float16 gradients do not underflow (and skips a step whose gradients
overflowed); bfloat16 on the CPU, whose float32-wide exponent needs no scaling. The model's
raw outputs are cast back to float32 before the objective, so the loss, the recorded Beta
parameters and the weights (and so every checkpoint) stay float32.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from bddoia_tools.errors import ConfigError

#: autocast's dtype per device type (see the module docstring).
AMP_DTYPES: dict[str, torch.dtype] = {"cuda": torch.float16, "cpu": torch.bfloat16}


def cpu_has_bfloat16() -> bool:
    """Whether this CPU runs bfloat16 natively (oneDNN's check: AVX-512 BF16 or AMX); True
    when torch cannot say."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return True


def amp_note(device: str) -> str | None:
    """A line for the person starting ``--amp`` on ``device`` where it will be slow: on a CPU
    without bfloat16 instructions autocast emulates it, several times slower than float32."""
    if torch.device(device).type != "cpu" or cpu_has_bfloat16():
        return None
    return ("--amp: this CPU has no bfloat16 instructions, so bfloat16 autocast runs slower "
            "than float32 here (docs/BENCHMARKS.md, Full size); drop --amp on this machine")


class MixedPrecision:
    """The training step's precision on ``device``: float32 when not ``enabled``."""

    def __init__(self, enabled: bool, device: str):
        self.device_type = torch.device(device).type
        self.enabled = bool(enabled)
        self.dtype = AMP_DTYPES.get(self.device_type) if self.enabled else None
        if self.enabled and self.dtype is None:
            raise ConfigError(f"--amp runs on {' or '.join(AMP_DTYPES)}, not {device!r}; "
                              "drop --amp or choose another --device")
        self.scaler = (torch.amp.GradScaler(self.device_type)
                       if self.dtype is torch.float16 else None)

    def describe(self) -> str:
        """``"float32"``, ``"bfloat16 autocast"`` or ``"float16 autocast, loss scaling"``."""
        if not self.enabled:
            return "float32"
        name = str(self.dtype).removeprefix("torch.")
        return f"{name} autocast" + (", loss scaling" if self.scaler is not None else "")

    def forward(self, fn: Callable[..., dict], *args: Any) -> dict:
        """``fn(*args)`` (a model call returning ``{"raw": ...}``) under autocast, its ``raw``
        ``(B, n_labels, k)`` as float32."""
        if not self.enabled:
            return fn(*args)
        with torch.autocast(self.device_type, dtype=self.dtype):
            out = fn(*args)
        return {**out, "raw": out["raw"].float()}

    def backward_step(self, loss: torch.Tensor, optimizer: torch.optim.Optimizer) -> None:
        """Backward pass of ``loss`` and one ``optimizer`` step (scaled on CUDA float16)."""
        if self.scaler is None:
            loss.backward()
            optimizer.step()
            return
        self.scaler.scale(loss).backward()
        self.scaler.step(optimizer)  # unscales first; skipped when a gradient is inf/NaN
        self.scaler.update()

    def state_dict(self) -> dict | None:
        """The loss scaler's state (plain Python values), None without one."""
        return None if self.scaler is None else self.scaler.state_dict()

    def load_state_dict(self, state: dict | None) -> None:
        """Continue with a saved loss scale (``--resume``); None keeps the initial one."""
        if self.scaler is not None and state:
            self.scaler.load_state_dict(state)
