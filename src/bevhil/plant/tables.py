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
    return segment_n(xq, xs, xs.shape[0])


@njit
def segment_n(xq, xs, n):
    """:func:`segment` on the first ``n`` entries of ``xs`` (an array or a pointer)."""
    lo = 0
    hi = n - 1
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
    return interp_n(xq, xs, ys, xs.shape[0])


@njit
def interp_n(xq, xs, ys, n):
    """:func:`interp` on the first ``n`` entries of ``xs``, ``ys`` (arrays or pointers)."""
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
    lo = segment_n(xq, xs, n)
    x0 = xs[lo]
    x1 = xs[lo + 1]
    return ys[lo] + (ys[lo + 1] - ys[lo]) * (xq - x0) / (x1 - x0)
