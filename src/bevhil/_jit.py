"""The one place that sets numba's decorator options and its on-disk cache.

Every kernel is nopython (njit), cached on disk, fastmath off (the energy balance and the
solve_ivp comparison rely on IEEE arithmetic), and uses numpy's error model so a division
by zero gives inf/nan (caught by the guards) instead of raising.

numba's cache checks only the source file of the function it caches, not the kernels it
calls or inlines from other modules: edit ``plant/model.py`` and a cached
``sim/kernel.py:run_offline`` would keep the old physics. So the cache lives in a folder
named by a hash of every bevhil source file: any change to the package gives a fresh cache.
It is under ``$NUMBA_CACHE_DIR`` when that is set (the systemd unit sets it), else under
``$XDG_CACHE_HOME/bevhil`` (``~/.cache/bevhil``).
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numba
from numba.extending import intrinsic as _numba_intrinsic

from bevhil import _inline_copies

JIT_OPTIONS = dict(cache=True, fastmath=False, nogil=True, error_model="numpy")


def _source_hash() -> str:
    root = Path(__file__).resolve().parent
    h = hashlib.sha256(numba.__version__.encode())
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where bevhil's compiled kernels are cached."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    if base:
        return Path(base) / f"bevhil-{_source_hash()}"
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(xdg) / "bevhil" / f"numba-{_source_hash()}"


CACHE_DIR = cache_dir()
numba.config.CACHE_DIR = str(CACHE_DIR)  # type: ignore[attr-defined]  # numba.config fills itself at import
#: whether numba's IR inliner skips its copies of fresh IR (bevhil._inline_copies)
INLINE_COPIES_SKIPPED = _inline_copies.install()


def njit(*args: Any, **kwargs: Any) -> Any:
    """``numba.njit`` with bevhil's fixed options (signature optional)."""
    opts: dict[str, Any] = dict(JIT_OPTIONS)
    opts.update(kwargs)
    return numba.njit(*args, **opts)


def intrinsic(fn: Callable[..., Any]) -> Any:
    """``numba.extending.intrinsic``, typed as the compiled callers use it: numba's stubs
    type the result as called with the typing context first, which jitted code never passes."""
    return _numba_intrinsic(fn)
