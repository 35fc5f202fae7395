"""Run ``python -m bddoia_tools ...`` from a given checkout (``--baseline-src``), for real.

``python -m`` and ``python -c`` put the *current directory* first on ``sys.path``, ahead of
``PYTHONPATH``. A benchmark started from the repository root that only sets ``PYTHONPATH=OLD``
therefore runs the current checkout twice and calls one of them the baseline. Every
subprocess here runs with its working directory at the checkout it means, and
:func:`check_imports_from` refuses to go on when the interpreter would import the package from
anywhere else.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def checkout_env(src: Path | None) -> dict:
    """The environment of a child that must import ``bddoia_tools`` from ``src`` (None: this
    checkout); run it with ``cwd=src`` too (see the module docstring)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(src or HERE).resolve())
    return env


def check_imports_from(src: Path | None) -> Path:
    """The ``bddoia_tools`` folder a child started with ``cwd=src`` and :func:`checkout_env`
    imports; exits with a message when it is not ``src``'s own. Asked once per checkout."""
    return _imports_from(Path(src or HERE).resolve())


@functools.cache
def _imports_from(src: Path) -> Path:
    res = subprocess.run(
        [sys.executable, "-c", "import bddoia_tools, pathlib; "
         "print(pathlib.Path(bddoia_tools.__file__).resolve().parent)"],
        cwd=src, env=checkout_env(src), capture_output=True, text=True)
    got = Path(res.stdout.strip()) if res.returncode == 0 else None
    if got is None or got.parent != src:
        sys.exit(f"Error: a child run from {src} imports bddoia_tools from "
                 f"{got or res.stderr.strip().splitlines()[-1:]}, not from that checkout; "
                 "is it a checkout of this repository?")
    return got
