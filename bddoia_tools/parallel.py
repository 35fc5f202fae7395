"""Process pools that are safe to start from a process that already ran threads.

Forking a parent whose OpenCV, OpenMP (torch) or BLAS thread pools have run can deadlock the
child, so pools start from a clean ``forkserver`` process. forkserver (like spawn) re-imports
``__main__`` from its file; a ``__main__`` without a file (``python -``, a REPL) gets plain fork.
Platforms without fork get spawn.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
from multiprocessing.context import BaseContext


def pool_context() -> BaseContext:
    """The multiprocessing context every pool of the toolkit uses (see the module doc)."""
    if not hasattr(os, "fork"):
        return mp.get_context("spawn")
    main_file = getattr(sys.modules.get("__main__"), "__file__", None)
    if main_file is None or not os.path.isfile(main_file):
        return mp.get_context("fork")
    return mp.get_context("forkserver")
