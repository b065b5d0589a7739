"""Deadline logic and overrun policies under a manual clock (exact values)."""

from __future__ import annotations

import pytest

from bevhil.errors import DeadlineError
from bevhil.rt.clock import ManualClock
from bevhil.rt.schedule import Scheduler

P = 1.0 / 1024  # exact in binary: deadlines compare exactly


def run(sched, clock, n, work=None):
    """``n`` cycles; ``work(k)`` returns the compute time of cycle k. Returns per-cycle
    ``(k, due, wake, late, overran, skipped_now)``."""
    out = []
    for _ in range(n):
        late = sched.wait()
        out.append((sched.k, sched.due, sched.wake, late, sched.overran, sched.skipped_now))
        if work is not None:
            clock.advance(work(sched.k))
    return out


def test_absolute_deadlines_no_drift():
    clock = ManualClock(10.0)
    s = Scheduler(clock, P, spin_s=P / 4)
    s.start()
    rows = run(s, clock, 2000, work=lambda k: P / 3)
    assert [r[0] for r in rows] == list(range(2000))
    assert all(r[1] == 10.0 + r[0] * P for r in rows)  # due = t0 + k P, exactly
    assert all(r[2] == r[1] and r[3] == 0.0 for r in rows)  # woke at the deadline
    assert s.overruns == 0 and s.skipped == 0


def test_sleeps_then_spins():
    class Recording(ManualClock):
        def __init__(self):
            super().__init__(0.0)
            self.calls = []

        def sleep_until(self, t):
            self.calls.append(("sleep", t))
            super().sleep_until(t)

        def spin_until(self, t):
            self.calls.append(("spin", t))
            return super().spin_until(t)

    clock = Recording()
    s = Scheduler(clock, P, spin_s=P / 8)
    s.start()
    s.wait()  # cycle 0 at t0: nothing to wait for
    s.wait()
    assert clock.calls[-2:] == [("sleep", P - P / 8), ("spin", P)]


def test_skip_drops_missed_cycles_and_rephases():
    clock = ManualClock(0.0)
    s = Scheduler(clock, P, policy="skip")
    s.start()
    rows = run(s, clock, 6, work=lambda k: 2.5 * P if k == 3 else 0.0)
    ks = [r[0] for r in rows]
    # cycle 3 ends at 5.5 P: deadlines 4 P and 5 P are past and dropped, next is 6 P
    assert ks == [0, 1, 2, 3, 6, 7]
    assert rows[4][1:] == (6 * P, 6 * P, 0.0, True, 2)
    assert rows[5][4:] == (False, 0)
    assert s.overruns == 1 and s.skipped == 2 and s.cycles == 6


def test_skip_exactly_on_deadline_is_not_an_overrun():
    clock = ManualClock(0.0)
    s = Scheduler(clock, P, policy="skip")
    s.start()
    rows = run(s, clock, 4, work=lambda k: P if k == 1 else 0.0)
    assert [r[0] for r in rows] == [0, 1, 2, 3]
    assert s.overruns == 0


def test_catch_up_runs_missed_cycles_back_to_back():
    clock = ManualClock(0.0)
    s = Scheduler(clock, P, policy="catch-up")
    s.start()
    rows = run(s, clock, 7, work=lambda k: 2.5 * P if k == 3 else 0.0)
    assert [r[0] for r in rows] == [0, 1, 2, 3, 4, 5, 6]
    assert rows[4][1:] == (4 * P, 5.5 * P, 1.5 * P, True, 0)
    assert rows[5][1:] == (5 * P, 5.5 * P, 0.5 * P, True, 0)
    assert rows[6][1:] == (6 * P, 6 * P, 0.0, False, 0)
    assert s.overruns == 2 and s.skipped == 0


@pytest.mark.parametrize("kw, msg", [
    (dict(period_s=0.0), "loop period: expected a positive number of seconds, but got 0.0"),
    (dict(period_s=P, policy="late"),
     "loop.overrun_policy: expected one of skip, catch-up, but got 'late'"),
    (dict(period_s=P, spin_s=P), "loop.spin_s: expected 0 <= spin_s < period"),
])
def test_bad_settings(kw, msg):
    with pytest.raises(DeadlineError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        Scheduler(ManualClock(), **kw)
