"""bevhil._inline_copies: numba's IR inliner without its copies of fresh IR.

The same functions are compiled by numba's own inliner (in a child process with
``BEVHIL_NUMBA_INLINE_COPIES=1``) and by the patched one (this process): the LLVM IR after
inlining must be the same, statement for statement, and the results the same bits.
"""

from __future__ import annotations

import json
import os
import re
import runpy
import subprocess
import sys
import textwrap

import numba
import numpy as np
import pytest
from numba.core import inline_closurecall, ir

from bevhil import _inline_copies, _jit

# three levels of inline="always", selects (blocks) and loops: the shape of sweep/lanes.py
KERNELS = textwrap.dedent('''
    import math
    import numba
    import numpy as np

    @numba.njit(inline="always")
    def fmin(a, b):
        return b if b < a else a

    @numba.njit(inline="always")
    def stage(x, v, k):
        s = fmin(abs(x), 1.0)
        y = math.sqrt(s) if x > 0.0 else -s
        z = y * k + v if v > 0.0 else y - v
        return z, fmin(z, x)

    @numba.njit(inline="always")
    def substep(T, j, h):
        a1, a2 = stage(T[0, j], T[1, j], 0.5)
        b1, b2 = stage(T[0, j] + h * a1, T[1, j] + h * a2, 0.25)
        c1, c2 = stage(T[0, j] + h * b1, T[1, j] + h * b2, 0.125)
        T[0, j] = T[0, j] + h * (a1 + 2.0 * b1 + c1)
        T[1, j] = T[1, j] + h * (a2 + 2.0 * b2 + c2) if c2 == c2 else 0.0

    @numba.njit(cache=False)
    def tile(T, n, h):
        for _ in range(n):
            for j in range(T.shape[1]):
                substep(T, j, h)
        return T

    def run():
        """tile's LLVM IR and its results, as floats."""
        T = np.linspace(-1.0, 1.0, 16).reshape(2, 8).copy()
        out = tile(T, 50, 0.01)
        return next(iter(tile.inspect_llvm().values())), [float(x) for x in out.ravel()]
''')


_LOCAL = re.compile(r"%([-\w.$]+)|^([-\w.$]+):", re.M)


class _Renamer:
    """``re.sub`` callback: each local name its number of first appearance."""

    def __init__(self) -> None:
        self.names: dict[str, str] = {}

    def __call__(self, m: re.Match[str]) -> str:
        new = self.names.setdefault(m.group(1) or m.group(2), f"v{len(self.names)}")
        return f"%{new}" if m.group(1) else f"{new}:"


def _canonical(llvm: str) -> list[str]:
    """The functions' bodies of an LLVM module, every local value and block label renamed
    by its first appearance and numba's ``B<n>v<n>`` taken out of the symbols: numba
    numbers them (inlined variables, block labels, versions) by counters that run over
    everything the process compiled before. (Runs of blanks are one: LLVM pads the
    ``; preds`` comments to a column after the label.)"""
    bodies = []
    llvm = re.sub(r"B\d+v\d+", "", llvm)
    for body in re.findall(r"^define .*?^}$", llvm, flags=re.S | re.M):
        bodies.append(re.sub(r"[ \t]+", " ", _LOCAL.sub(_Renamer(), body)))
    return bodies


def test_installed_for_this_numba():
    if _inline_copies._version() not in _inline_copies.TESTED:
        pytest.skip(f"numba {numba.__version__} is not one _inline_copies was read against")
    assert _jit.INLINE_COPIES_SKIPPED is True
    assert isinstance(inline_closurecall.copy, _inline_copies._InlinerCopy)
    assert _inline_copies.install() is True  # once only


def test_the_inlined_code_is_the_same_with_and_without_the_copies(tmp_path):
    src = tmp_path / "kernels.py"
    src.write_text(KERNELS)
    child = textwrap.dedent(f'''
        import json, runpy
        from bevhil import _jit
        assert _jit.INLINE_COPIES_SKIPPED is False
        print(json.dumps(runpy.run_path({str(src)!r})["run"]()))
    ''')
    env = dict(os.environ, BEVHIL_NUMBA_INLINE_COPIES="1")
    r = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    plain_llvm, plain_out = json.loads(r.stdout.strip().splitlines()[-1])

    llvm, out = runpy.run_path(str(src))["run"]()
    assert np.array_equal(np.array(out).view(np.int64), np.array(plain_out).view(np.int64))
    assert _canonical(llvm) == _canonical(plain_llvm)
    assert len(_canonical(llvm)) >= 2  # the kernel and its CPython wrapper
    # the helpers were inlined: no call to them is left, their comparisons are here
    assert not re.search(r"call .*@\S*(stage|fmin|substep)", llvm)
    assert llvm.count("fcmp") >= 6


def test_the_typed_inliner_keeps_its_copies():
    """Outside inline_function (the typed inliner's cached IR) a Block is copied."""
    loc = ir.Loc("f", 1)
    block = ir.Block(ir.Scope(None, loc), loc)
    assert inline_closurecall.copy.deepcopy(block) is not block
