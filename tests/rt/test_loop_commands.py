"""Commands through the loop under a manual clock: timeout, recovery, rejections, control."""

from __future__ import annotations

import math

import pytest

from bevhil.plant import indices as ix
from bevhil.rt.loop import PlantState

PERIOD = 1e-3


def scripted(bus, ecu, plan):
    """on_cycle hook: ``plan(k)`` returns bytes (or a list of (data, dlc)) to inject after
    cycle k, received in cycle k + 1."""
    def hook(loop):
        out = plan(loop.sched.k)
        if out is None:
            return
        for item in out if isinstance(out, list) else [out]:
            data, dlc = item if isinstance(item, tuple) else (item, None)
            bus.inject(ecu.frame_id, data, dlc)
    return hook


def test_timeout_gives_safe_state_within_timeout_plus_one_cycle(make_loop, ecu):
    states, torques = {}, {}

    def plan(k):
        if k < 200 and k % 10 == 0:
            return ecu.command(torque=40.0)
        return None

    def hook(loop):
        states[loop.sched.k] = loop.state
        torques[loop.sched.k] = (loop.plant.u[ix.U_MODE], loop.plant.u[ix.U_TORQUE])
        inject(loop)

    loop, bus, clock = make_loop(duration_s=0.4, on_cycle=hook)
    inject = scripted(bus, ecu, plan)
    loop.run()
    # the last valid frame was sent after cycle 190, received and accepted in cycle 191
    last_valid = 191
    assert states[last_valid] == PlantState.RUNNING
    assert torques[last_valid] == (ix.MODE_TORQUE, 40.0)
    first_safe = min(k for k, s in states.items() if s == PlantState.SAFE_STATE and k > 10)
    timeout_cycles = round(loop.cfg.loop.command_timeout_s / PERIOD)
    assert first_safe - last_valid <= timeout_cycles + 1
    assert first_safe - last_valid >= timeout_cycles
    assert all(torques[k] == (ix.MODE_OFF, 0.0) for k in range(first_safe, 400))
    assert loop.monitor.faults & 1  # CommandTimeout


def test_recovery_after_recover_count_valid_frames(make_loop, ecu):
    states = {}

    def plan(k):
        if k >= 300 and k % 10 == 0:
            return ecu.command(torque=25.0)
        return None

    def hook(loop):
        states[loop.sched.k] = loop.state
        inject(loop)

    loop, bus, clock = make_loop(duration_s=0.4, on_cycle=hook)
    inject = scripted(bus, ecu, plan)
    loop.run()
    assert states[299] == PlantState.SAFE_STATE
    n = loop.cfg.loop.recover_count  # 3: frames received in cycles 301, 311, 321
    assert states[301 + 10 * (n - 2)] == PlantState.SAFE_STATE
    assert states[301 + 10 * (n - 1)] == PlantState.RUNNING
    assert loop.plant.u[ix.U_TORQUE] == 25.0


def test_invalid_frames_counted_by_reason_and_never_reach_the_plant(make_loop, ecu, codec):
    good = ecu.command(torque=10.0, counter=0)
    bad_crc = bytearray(ecu.command(torque=99.0, counter=1))
    bad_crc[7] ^= 0xFF
    frames = {
        0: (ecu.frame_id, good, 8),
        10: (ecu.frame_id, bytes(bad_crc), 8),  # BAD_CHECKSUM (reference stays 0)
        11: (ecu.frame_id, ecu.command(torque=98.0, counter=0), 8),  # COUNTER_REPEAT
        12: (ecu.frame_id, ecu.command(torque=97.0, counter=3), 8),  # COUNTER_JUMP
        13: (ecu.frame_id, ecu.command(torque=96.0, mode=7, counter=4), 8),  # OUT_OF_RANGE
        14: (ecu.frame_id, good[:5], 5),  # WRONG_LENGTH
        15: (0x123, good, 8),  # another id: counted, ignored
    }
    seen = set()

    def hook(loop):
        seen.add(float(loop.plant.u[ix.U_TORQUE]))
        item = frames.get(loop.sched.k)
        if item is not None:
            bus.inject(item[0], item[1], item[2])

    loop, bus, clock = make_loop(duration_s=0.11, on_cycle=hook)
    loop.run()
    c = loop.monitor.counts
    assert {k: v for k, v in c.items() if v} == {
        "OK": 1, "BAD_CHECKSUM": 1, "COUNTER_REPEAT": 1, "COUNTER_JUMP": 1,
        "OUT_OF_RANGE": 1, "WRONG_LENGTH": 1}
    assert loop.result.rx_other == 1
    assert loop.result.rx_frames == 7
    assert seen <= {0.0, 10.0}  # nothing but the one valid command reached the plant
    ps = [codec.decode(0x310, m.data) for m in bus.frames(0x310)]
    assert [(f["ChecksumError"], f["CounterError"], f["OutOfRange"]) for f in ps] == [
        (0, 0, 0), (1, 1, 1)]


def test_plant_control_rejected_unless_enabled(make_loop, codec):
    enc = codec.encoder("PlantControl", ("Command", "GradeValue", "SOCValue"))
    set_grade = enc.encode([1, 10.0, 0.0])

    def hook(loop):
        if loop.sched.k == 2:
            bus.inject(enc.frame_id, set_grade)

    loop, bus, clock = make_loop(duration_s=0.01, on_cycle=hook)
    loop.run()
    assert loop.result.control_rejected == 1
    assert math.isnan(loop.plant.u[ix.U_GRADE])

    loop, bus, clock = make_loop({"control": {"plant_control_enabled": True}},
                                 duration_s=0.01, on_cycle=hook)
    loop.run()
    assert loop.result.control_rejected == 0
    assert loop.result.control_applied["SET_GRADE"] == 1
    assert loop.plant.u[ix.U_GRADE] == pytest.approx(math.atan(0.10))


def test_pause_resume_and_set_soc(make_loop, codec):
    enc = codec.encoder("PlantControl", ("Command", "GradeValue", "SOCValue"))
    plan = {9: enc.encode([5, 0, 0]), 19: enc.encode([3, 0, 55.5]), 29: enc.encode([6, 0, 0])}

    def hook(loop):
        if loop.sched.k in plan:
            bus.inject(enc.frame_id, plan[loop.sched.k])

    loop, bus, clock = make_loop({"control": {"plant_control_enabled": True}},
                                 duration_s=0.04, on_cycle=hook)
    loop.run()
    # paused for the cycles 10..29 (20 steps not done)
    assert loop.plant.t == pytest.approx(0.020, abs=1e-12)
    assert loop.plant.soc == pytest.approx(0.555, abs=1e-4)


def test_nonfinite_step_gives_fault_and_reset_leaves_it(make_loop, codec, ecu):
    enc = codec.encoder("PlantControl", ("Command", "GradeValue", "SOCValue"))
    states = {}

    mass = {}

    def hook(loop):
        k = loop.sched.k
        states[k] = loop.state
        if k % 10 == 0:
            bus.inject(ecu.frame_id, ecu.command(torque=30.0))
        if k == 48:  # a real numerical blow-up in the step of cycle 49: a NaN mass
            mass["kg"] = loop.plant.p[ix.P_MASS]
            loop.plant.p[ix.P_MASS] = math.nan
        if k == 49:
            loop.plant.p[ix.P_MASS] = mass["kg"]
        if k == 150:
            bus.inject(enc.frame_id, enc.encode([4, 0, 0]))  # Reset

    loop, bus, clock = make_loop({"control": {"plant_control_enabled": True}},
                                 duration_s=0.2, on_cycle=hook)
    loop.run()
    assert states[48] == PlantState.RUNNING
    assert states[49] == PlantState.FAULT  # 50th step (cycle 49) rolled back
    assert all(states[k] == PlantState.FAULT for k in range(49, 151))
    # after Reset (read in cycle 151), recover_count (3) valid commands again before
    # Running: those injected at 160, 170, 180 are read one cycle later
    assert all(states[k] == PlantState.READY for k in range(151, 181))
    assert states[181] == PlantState.RUNNING
    assert loop.plant.u[ix.U_TORQUE] == 30.0
    assert states[199] == PlantState.RUNNING
    ps = [codec.decode(0x310, m.data)["PlantState"] for m in bus.frames(0x310)]
    assert ps == [2, 4]  # statuses kept being sent in Fault
    # in Fault the plant got zero torque
    assert loop.result.control_applied["RESET"] == 1
