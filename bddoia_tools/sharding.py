"""Shards of a split: which images a run ``--shard i/n`` handles (audit, feature extraction).

An image's shard is a stable hash of ``split/file_name``, so it does not depend on row order or
on which machine computes it.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence

import numpy as np

from bddoia_tools.errors import ConfigError


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` → ``(i, n)`` with 0 <= i < n; raises :class:`ConfigError`."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text or "")
    if not m:
        raise ConfigError(f"--shard {text!r}: expected i/n, e.g. 0/4")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise ConfigError(f"--shard {text}: need 0 <= i < n")
    return i, n


def shard_of(split: str, file_name: str, n: int) -> int:
    """The shard of an image: a stable hash of ``split/file_name`` (independent of row order)."""
    if n == 1:
        return 0
    h = hashlib.sha1(f"{split}/{file_name}".encode()).digest()
    return int.from_bytes(h[:8], "big") % n


def shard_mask(split: str, file_names: Sequence[str], shard: tuple[int, int]) -> np.ndarray:
    i, n = shard
    return np.array([shard_of(split, str(f), n) == i for f in file_names], dtype=bool)
