"""Lookup tables: piecewise-linear interpolation, clamped at the ends.

Breakpoints must be non-decreasing. A repeated breakpoint makes a step: at exactly that
abscissa the value after the step is taken (right-continuous), as a drive-cycle or terrain
table written as ``(9.5, 0), (9.5, 0.14)`` means.
"""

from __future__ import annotations

from bevhil._jit import njit


@njit
def segment(xq, xs):
    """Largest i with xs[i] <= xq, for xs[0] <= xq < xs[-1] (binary search)."""
    lo = 0
    hi = xs.shape[0] - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xs[mid] <= xq:
            lo = mid
        else:
            hi = mid
    return lo


@njit
def interp(xq, xs, ys):
    """Value of the table (xs, ys) at xq; xs non-decreasing, len >= 1."""
    n = xs.shape[0]
    if n == 1 or xq <= xs[0]:
        if n > 1 and xq == xs[0]:
            # right-continuous at a leading step
            i = 0
            while i + 1 < n and xs[i + 1] == xq:
                i += 1
            return ys[i]
        return ys[0]
    if xq >= xs[n - 1]:
        return ys[n - 1]
    lo = segment(xq, xs)
    x0 = xs[lo]
    x1 = xs[lo + 1]
    return ys[lo] + (ys[lo + 1] - ys[lo]) * (xq - x0) / (x1 - x0)
