"""Import (issue 20, part 2) in the loop: the node's phases around a plant stepped from
Python give the frames node_cycle gives, and bevhil's FMU as the plant gives the frames
of the built-in plant. Under a manual clock on the loop tests' in-memory bus; commands,
a bad checksum, PlantControl grade/pause/resume/Reset and a command timeout."""

from __future__ import annotations

import pytest

from bevhil.config import Config, with_overrides
from bevhil.fmi.plant import FmuPlant
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop, PlantState
from bevhil.rt.realtime import RealtimeRequest
from bevhil.sim.plant import Plant

from .conftest import Ecu, FakeBus

CFG = with_overrides(Config(), control={"plant_control_enabled": True})


class SteppedFromPython(Plant):
    """The built-in plant, stepped by the loop from Python (``Plant.step``) through the
    node's two phases instead of inside node_cycle."""

    external = True


def run_script(codec, plant=None, duration_s=0.7):
    ecu = Ecu(codec)
    ctl = codec.encoder("PlantControl", ("Command", "GradeValue", "SOCValue"))
    bus = FakeBus()
    states = {}

    def hook(loop):
        k = loop.sched.k
        states[k] = loop.state
        if (k < 300 or k >= 420) and k % 10 == 0:
            bus.inject(ecu.frame_id, ecu.command(torque=60.0 if k < 300 else -20.0))
        if k == 105:
            bus.inject(ecu.frame_id, bytes(8))  # bad checksum
        if k == 150:
            bus.inject(ctl.frame_id, ctl.encode([1, 4.0, 0]))  # SetGrade 4 %
        if k == 200:
            bus.inject(ctl.frame_id, ctl.encode([5, 0, 0]))  # Pause
        if k == 220:
            bus.inject(ctl.frame_id, ctl.encode([6, 0, 0]))  # Resume
        if k == 500:
            bus.inject(ctl.frame_id, ctl.encode([4, 0, 0]))  # Reset

    loop = HilLoop(CFG, bus, clock=ManualClock(100.0), plant=plant,
                   duration_s=duration_s, on_cycle=hook,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    bus.loop = loop
    res = loop.run()
    return loop, res, bus, states


def frames(bus):
    return [(k, m.arbitration_id, bytes(m.data)) for k, m in bus.sent]


def test_phases_around_a_python_step_give_node_cycles_frames(codec):
    ref_loop, ref, ref_bus, ref_states = run_script(codec)
    loop, res, bus, states = run_script(codec, SteppedFromPython(CFG, 1e-3))
    assert loop.external and not ref_loop.external
    assert frames(bus) == frames(ref_bus)
    assert states == ref_states
    assert res.command_reasons == ref.command_reasons and ref.command_reasons["BAD_CHECKSUM"] == 1
    assert res.control_applied == ref.control_applied and ref.control_applied["RESET"] == 1
    assert (loop.plant.x == ref_loop.plant.x).all()
    # the script did what it says: SafeState after the silence, Running again, a Reset
    assert PlantState.SAFE_STATE in states.values() and states[480] == PlantState.RUNNING


def test_bevhil_fmu_as_the_plant_gives_the_built_in_plants_frames(codec, bevhil_fmu):
    ref_loop, ref, ref_bus, _ = run_script(codec)
    plant = FmuPlant(CFG, 1e-3, bevhil_fmu)
    try:
        loop, res, bus, states = run_script(codec, plant)
    finally:
        plant.close()
    assert loop.external
    # the FMU did every step (700 cycles, less the 20 paused ones), nothing else did
    assert plant.steps == res.cycles - 20
    got, want = frames(bus), frames(ref_bus)
    assert [f[:2] for f in got] == [f[:2] for f in want]  # the same frames on the same cycles
    same = sum(a == b for a, b in zip(got, want))
    assert same == len(want)  # the same RK4 step behind FMI: the same bytes
    assert res.control_applied == ref.control_applied
    assert loop.plant.soc == pytest.approx(ref_loop.plant.soc, abs=1e-12)
    assert loop.plant.t == pytest.approx(ref_loop.plant.t)
