"""Absolute-deadline cycle scheduler with a documented overrun policy.

Deadlines are ``t0 + k * period`` for integer cycle indices ``k`` (computed from ``k``, so
there is no accumulated float drift; the same as ``due += period``). :meth:`Scheduler.wait`
sleeps until ``spin_s`` before the next deadline, then busy-waits the rest, and returns the
wake lateness ``now - due``.

Overrun: when :meth:`wait` is entered and the deadline it would wait for has already
passed (``now > due``), the previous cycle overran (its work, plus whatever ran between its
end and this call, took the loop past the next cycle's start). It is counted in
:attr:`overruns` and flagged in :attr:`overran`, and handled by the policy:

* ``"skip"`` (default): the missed deadlines are dropped and the loop re-phases to the
  next deadline in the future: ``k`` jumps over every deadline ``<= now`` (counted in
  :attr:`skipped`, :attr:`skipped_now` for this wait), then sleeps until that deadline. The
  deadline grid (``t0 + k * period``) never moves, so messages stay phase-locked. No
  frames are sent at a skipped deadline: the messages due on it go out, late, in the next
  cycle (once each), and the loop steps the plant once for each in the
  next cycle (up to ``MAX_CATCHUP_STEPS``, :mod:`bevhil.rt.loop`), so plant time keeps to
  the wall clock.
* ``"catch-up"``: the missed cycles run back to back, without sleeping, until the loop is
  on time again (each late one is an overrun too). Every deadline gets its cycle, so plant
  time stays equal to ``k * period``.
"""

from __future__ import annotations

import math

from bevhil.errors import DeadlineError
from bevhil.rt.clock import Clock

__all__ = ["Scheduler", "POLICIES"]

POLICIES = ("skip", "catch-up")


class Scheduler:
    """Cycle timing for one loop. Call :meth:`start` once, then :meth:`wait` per cycle.

    After :meth:`wait`: :attr:`k` is the index of the cycle to run, :attr:`due` its
    deadline (clock seconds), :attr:`wake` the time it woke, :attr:`overran` /
    :attr:`skipped_now` what the wait found.
    """

    __slots__ = ("clock", "period", "spin_s", "policy", "t0", "k", "due", "wake", "cycles",
                 "overruns", "skipped", "overran", "skipped_now", "_next", "_skip", "warm")

    @property
    def next_index(self) -> int:
        """The deadline index the next :meth:`wait` starts from (the raw path sets it from
        the compiled loop's figures)."""
        return self._next

    @next_index.setter
    def next_index(self, k: int) -> None:
        self._next = int(k)

    def __init__(self, clock: Clock, period_s: float, spin_s: float = 0.0, policy: str = "skip"):
        if not (period_s > 0 and math.isfinite(period_s)):
            raise DeadlineError(f"loop period: expected a positive number of seconds, "
                                f"but got {period_s}")
        if policy not in POLICIES:
            raise DeadlineError(f"loop.overrun_policy: expected one of {', '.join(POLICIES)}, "
                                f"but got {policy!r}")
        if not 0.0 <= spin_s < period_s:
            raise DeadlineError(f"loop.spin_s: expected 0 <= spin_s < period ({period_s} s), "
                                f"but got {spin_s}")
        self.clock = clock
        self.period = float(period_s)
        self.spin_s = float(spin_s)
        self.policy = policy
        self._skip = policy == "skip"
        self.t0 = math.nan
        self.k = -1
        self.due = math.nan
        self.wake = math.nan
        self.cycles = 0  # cycles run (waits returned)
        self.overruns = 0
        self.skipped = 0
        self.overran = False
        self.skipped_now = 0
        self._next = 0
        #: called (no arguments) when the wait wakes for its spin: warms the caches for
        #: the cycle (None: nothing)
        self.warm = None

    def start(self, t0: float | None = None) -> None:
        """Set the first deadline (cycle 0) to ``t0`` (default: now)."""
        self.t0 = self.clock.now() if t0 is None else float(t0)
        self._next = 0
        self.k = -1

    def deadline(self, k: int) -> float:
        """Deadline of cycle ``k`` (clock seconds)."""
        return self.t0 + k * self.period

    def wait(self) -> float:
        """Wait for the next cycle's deadline; returns the wake lateness in seconds."""
        clock = self.clock
        k = self._next
        period = self.period
        due = self.t0 + k * period
        now: float = clock.now()
        if now > due and k > 0:
            self.overran = True
            self.overruns += 1
            if self._skip:
                n = int((now - due) // period) + 1  # deadlines due .. due+(n-1)P are <= now
                due = self.t0 + (k + n) * period
                if due <= now:  # float edge
                    n += 1
                    due = self.t0 + (k + n) * period
                k += n
                self.skipped += n
                self.skipped_now = n
            else:
                self.skipped_now = 0
        else:
            self.overran = False
            self.skipped_now = 0
        if now < due:
            wake_at = due - self.spin_s
            if now < wake_at:
                clock.sleep_until(wake_at)
                if self.warm is not None and due - clock.now() > 5e-5:  # not on a late wake
                    self.warm()
            now = clock.spin_until(due)
        self.k = k
        self.due = due
        self.wake = now
        self._next = k + 1
        self.cycles += 1
        return now - due
