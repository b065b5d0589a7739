"""Clocks for the real-time loop: one interface, a wall clock and a manual one for tests.

A clock has ``now() -> float`` (seconds, monotonic, arbitrary origin),
``sleep_until(t)`` (return at or after ``now() == t``, give the CPU away; at once if ``t``
is past) and ``spin_until(t) -> now`` (the same, busy-waiting). The loop
and the scheduler only ever talk to the clock they are given, so the same code runs on the
wall clock in production and deterministically under :class:`ManualClock` in tests.
"""

from __future__ import annotations

import time
from typing import Protocol

__all__ = ["Clock", "MonotonicClock", "ManualClock"]


class Clock(Protocol):
    """What the scheduler and the ECU use of a clock (seconds, monotonic)."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...

    def spin_until(self, t: float) -> float: ...


class MonotonicClock:
    """``CLOCK_MONOTONIC`` through :func:`time.perf_counter_ns` (integer ns, no drift).

    :meth:`sleep_until` sleeps for what is left until ``t`` (``time.sleep`` is
    ``clock_nanosleep`` on Linux); the scheduler calls it for ``t`` slightly before the
    deadline and spins the rest on :meth:`now`.
    """

    __slots__ = ("_ns",)

    def __init__(self) -> None:
        self._ns = time.perf_counter_ns

    def now(self) -> float:
        return self._ns() * 1e-9

    def sleep_until(self, t: float) -> None:
        left = t - self._ns() * 1e-9
        if left > 0.0:
            time.sleep(left)

    def spin_until(self, t: float) -> float:
        """Busy-wait until ``now() >= t``; returns that ``now()``."""
        ns = self._ns
        while True:
            now = ns() * 1e-9
            if now >= t:
                return now


class ManualClock:
    """A clock that only moves when told: :meth:`sleep_until` jumps to ``t``,
    :meth:`advance` adds ``dt`` (a test's way to model compute time or a stall)."""

    __slots__ = ("t", "sleeps")

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)
        #: Number of calls of :meth:`sleep_until` that moved the clock.
        self.sleeps = 0

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        if t > self.t:
            self.t = t
            self.sleeps += 1

    def spin_until(self, t: float) -> float:
        if t > self.t:
            self.t = t
        return self.t

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError(f"advance: expected dt >= 0 s, but got {dt}")
        self.t += dt
