"""numba's IR inliner without its defensive copies of fresh IR (compile time only).

``@njit(inline="always")`` is inlined by numba's ``InlineInlinables`` pass:
``InlineWorker.inline_function`` runs the untyped pipeline over the callee afresh, once per
call site, and hands that IR to ``InlineWorker.inline_ir``, which deep-copies it twice
before splicing it in. Each copy is taken block by block, each block with a memo of its
own, so every block's copy drags along a copy of the function's whole ``Scope`` (all its
variables). The IR is fresh and both copies are thrown away: they only guard IR that
someone else keeps, which this path never has (numba issues #8989 and #9204; numba-cuda
PR #689 drops them). For the sweep's lane tiles, four levels of ``inline="always"`` with
hundreds of blocks, they were 80 % of the compile: 48 of the 57 s one tile took
(docs/performance.md, "Compile time").

:func:`install` gives ``inline_ir`` a ``copy`` module whose ``deepcopy`` returns an
``ir.Block`` itself while an ``inline_function`` call runs on this thread. The typed
inliner (``InlineOverloads``), which inlines IR it caches, calls ``inline_ir`` outside
``inline_function`` and keeps its copies. The spliced IR is the same, so is the machine
code; the tests compare the kernels' outputs bit for bit.

Installed for the numba versions it was read against (:data:`TESTED`); set
``BEVHIL_NUMBA_INLINE_COPIES=1`` to keep numba's copies.
"""

from __future__ import annotations

import copy
import os
import threading
from typing import Any

import numba
from numba.core import inline_closurecall, ir

#: numba (major, minor) versions whose ``inline_closurecall`` this was read against
TESTED = ((0, 68),)

class _Fresh(threading.local):
    #: inline_function calls running on this thread (nested: the callee's own inlining)
    depth = 0


_fresh = _Fresh()


class _InlinerCopy:
    """``copy`` as ``inline_closurecall`` sees it (see the module docstring)."""

    def __getattr__(self, name: str) -> Any:
        return getattr(copy, name)

    @staticmethod
    def deepcopy(x: Any, memo: dict[int, Any] | None = None) -> Any:
        if isinstance(x, ir.Block) and _fresh.depth:
            return x
        return copy.deepcopy(x, memo)


def _version() -> tuple[int, int]:
    major, minor = numba.__version__.split(".")[:2]
    return int(major), int(minor)


def install() -> bool:
    """Install the change (once); whether it is in effect."""
    worker = inline_closurecall.InlineWorker
    if getattr(worker.inline_function, "_bevhil", False):
        return True
    if (os.environ.get("BEVHIL_NUMBA_INLINE_COPIES") == "1" or _version() not in TESTED
            or inline_closurecall.copy is not copy):
        return False
    plain = worker.inline_function

    def inline_function(self: Any, *args: Any, **kwargs: Any) -> Any:
        # the callee's IR is made by this call (run_untyped_passes) and used once
        _fresh.depth += 1
        try:
            return plain(self, *args, **kwargs)
        finally:
            _fresh.depth -= 1

    inline_function._bevhil = True  # type: ignore[attr-defined]
    inline_function.__doc__ = plain.__doc__
    inline_closurecall.copy = _InlinerCopy()  # type: ignore[assignment]
    worker.inline_function = inline_function  # type: ignore[method-assign]
    return True
