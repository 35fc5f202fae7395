"""Progress bars for people: tqdm on a terminal, silent when stdout/stderr is not a TTY."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def progress(it: Iterable[T], total: int | None = None, desc: str = "", unit: str = "it",
             enabled: bool | None = None) -> Iterator[T]:
    """Wrap ``it`` in a tqdm bar on stderr when it is a terminal (or ``enabled`` forces it)."""
    show = sys.stderr.isatty() if enabled is None else enabled
    if not show:
        yield from it
        return
    from tqdm import tqdm

    yield from tqdm(it, total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)
