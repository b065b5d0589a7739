"""The one place that sets numba's decorator options.

Every kernel is nopython (njit), cached on disk, fastmath off (the energy balance and the
solve_ivp comparison rely on IEEE arithmetic), and uses numpy's error model so a
division by zero gives inf/nan (caught by the guards) instead of raising.
"""

from __future__ import annotations

import numba

JIT_OPTIONS = dict(cache=True, fastmath=False, nogil=True, error_model="numpy")


def njit(*args, **kwargs):
    """``numba.njit`` with bevhil's fixed options (signature optional)."""
    opts = dict(JIT_OPTIONS)
    opts.update(kwargs)
    return numba.njit(*args, **opts)
