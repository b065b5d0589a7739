"""Each status message's phase through the loop under a manual clock, and PlantStatus."""

from __future__ import annotations

import pytest

from bevhil.config import Config
from bevhil.errors import ConfigError
from bevhil.node.mapping import mapping_for
from bevhil.node.tables import build_tables

MAPPING = mapping_for(Config())


def tx_schedule(period_s: float) -> list[tuple[str, int, int, int]]:
    """(message, frame id, every, phase) of the node's tx messages at *period_s*."""
    return build_tables(MAPPING, period_s).schedule()


IDS = {"MotorStatus": 0x200, "BatteryStatus": 0x210, "VehicleStatus": 0x220,
       "BatteryLimits": 0x300, "PlantStatus": 0x310}


def test_phase_locked_cycle_indices_at_1khz(make_loop):
    loop, bus, clock = make_loop(duration_s=0.3)
    loop.run()
    assert loop.result.cycles == 300
    assert bus.ids_at(0x200) == list(range(0, 300, 10))
    assert bus.ids_at(0x210) == list(range(1, 300, 10))
    assert bus.ids_at(0x220) == list(range(2, 300, 20))
    assert bus.ids_at(0x300) == [3, 103, 203]
    assert bus.ids_at(0x310) == [4, 104, 204]
    assert len(bus.sent) == 30 + 30 + 15 + 3 + 3


@pytest.mark.parametrize("rate, expect", [
    (100.0, {"MotorStatus": (1, 0), "BatteryStatus": (1, 0), "VehicleStatus": (2, 0),
             "BatteryLimits": (10, 3), "PlantStatus": (10, 4)}),
    (5000.0, {"MotorStatus": (50, 0), "BatteryStatus": (50, 1), "VehicleStatus": (100, 2),
              "BatteryLimits": (500, 3), "PlantStatus": (500, 4)}),
])
def test_schedule_other_rates(rate, expect):
    got = {n: (e, p) for n, _, e, p in tx_schedule(1.0 / rate)}
    assert got == expect
    assert {n: fid for n, fid, _, _ in tx_schedule(1.0 / rate)} == IDS


def test_phase_at_100hz_through_the_loop(make_loop):
    loop, bus, clock = make_loop(rate_hz=100.0, duration_s=0.5)
    loop.run()
    assert bus.ids_at(0x220) == list(range(0, 50, 2))
    assert bus.ids_at(0x310) == [4, 14, 24, 34, 44]


def test_rate_not_dividing_the_cycle_times():
    assert len(tx_schedule(1.0 / 300)) == 5  # 3, 6 and 30 periods: fine
    with pytest.raises(ConfigError) as exc:
        tx_schedule(1.0 / 333)
    assert str(exc.value) == ("loop.rate_hz: expected a rate at which every DBC cycle time is "
                              "a whole number of loop periods, but got 333 Hz (MotorStatus: "
                              "10 ms = 3.33 periods)")
    with pytest.raises(ConfigError, match=r"but got 250 Hz \(MotorStatus: 10 ms = 2.5 periods\)"):
        tx_schedule(1.0 / 250)


def test_skip_policy_keeps_phase_on_the_deadline_grid(make_loop):
    """A stall of 2.5 periods in cycle 8 drops cycles 9 and 10: MotorStatus, due on 10, goes
    out late in cycle 11 (none missing), and the next is on 20: phase kept."""
    def stall(loop):
        if loop.sched.k == 8:
            clock.advance(2.5e-3)

    loop, bus, clock = make_loop(duration_s=0.03, on_cycle=stall)
    loop.run()
    assert bus.ids_at(0x200) == [0, 11, 20]
    assert bus.ids_at(0x210) == [1, 11, 21]
    assert loop.result.overruns == 1 and loop.result.skipped == 2
    assert loop.result.cycles == 28


def test_plant_status_fields(make_loop, codec):
    def stall(loop):
        if loop.sched.k == 50:
            clock.advance(1.5e-3)  # overrun in the first window

    loop, bus, clock = make_loop(duration_s=0.25, on_cycle=stall)
    loop.run()
    frames = [codec.decode(0x310, m.data) for m in bus.frames(0x310)]
    assert [f["PlantState"] for f in frames] == [1, 3, 3]  # Ready, then SafeState (timeout)
    assert [f["CommandTimeout"] for f in frames] == [0, 1, 1]
    assert [f["Overrun"] for f in frames] == [0, 1, 0]  # stall in the window 5..104
    assert [f["ChecksumError"] + f["CounterError"] + f["OutOfRange"] for f in frames] == [0] * 3
    # the cycle after the stall woke on time (skip re-phases to a future deadline)
    assert [f["LatenessMax"] for f in frames] == [0, 0, 0]
    # the stall ends at 51.5 periods: deadline 51 dropped, cycle 52 next
    assert loop.result.skipped == 1
    # SimTime = plant time = steps done = executed cycles up to the frame's cycle
    assert frames[0]["SimTime"] == pytest.approx(0.005, abs=1e-9)
    # the skipped deadline's step is made up in the next cycle: plant time keeps to k*period
    assert frames[1]["SimTime"] == pytest.approx(0.105, abs=1e-9)
