"""Check a torch device string before a command reads data or builds a model.

A device torch cannot parse, or CUDA on a machine without it, would otherwise fail deep inside
torch with a RuntimeError traceback, after data has been loaded.
"""

from __future__ import annotations

import torch

from bddoia_tools.errors import ConfigError

#: The device types bddoia runs on.
DEVICE_TYPES = ("cpu", "cuda", "mps")


def check_device(device: str) -> str:
    """Return ``device`` when torch can use it on this machine.

    Raises:
        ConfigError: not a torch device string, a type bddoia does not run on, no CUDA (or MPS)
            here, or a CUDA index past the last device; the message says what to use instead.
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"{device!r} is not a torch device; use cpu, cuda or cuda:N") from None
    if dev.type not in DEVICE_TYPES:
        raise ConfigError(f"{device!r}: bddoia runs on {', '.join(DEVICE_TYPES)}")
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise ConfigError(f"{device!r}: torch finds no CUDA device on this machine "
                              "(torch.cuda.is_available() is False); use cpu")
        if dev.index is not None and dev.index >= n:
            raise ConfigError(f"{device!r}: this machine has {n} CUDA device(s), cuda:0 .. "
                              f"cuda:{n - 1}")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"{device!r}: torch finds no MPS device on this machine; use cpu")
    return device
