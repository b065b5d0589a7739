"""Numerical guards as properties (hypothesis): random valid configs and random command
sequences keep the plant finite, SOC in [0, 1] with BatteryLimit flagged at the edges, and
every value the plant would publish inside its DBC range. The frames are the compiled
node's (its outputs and tx encoder, as its cycle runs them), decoded with cantools."""

import math
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bevhil.canio.dbc import load_dbc
from bevhil.config import Config, with_overrides
from bevhil.node import kernel as kn
from bevhil.node.mapping import mapping_for
from bevhil.node.node import PlantNode
from bevhil.node.tables import M_LEN, M_ROLE, MAX_DATA, ROLE_TX, build_tables
from bevhil.plant import indices as ix
from bevhil.sim.plant import Plant

ROOT = Path(__file__).resolve().parents[2]
DB = load_dbc(ROOT / "dbc/bevhil.dbc")
TABLES = build_tables(mapping_for(Config()), 1e-3)
#: the value each physics signal publishes, in its DBC unit, from the plant's SI arrays
#: (docs/can-interface.md); the odometer and the counter echo are 0 here (no node cycle ran)
EXPECTED = {
    "MotorStatus": {"MotorSpeed": lambda y, x: y[ix.Y_OMEGA] * 60.0 / (2.0 * math.pi),
                    "MotorTorque": lambda y, x: y[ix.Y_TORQUE],
                    "MotorCurrent": lambda y, x: y[ix.Y_MOTOR_I],
                    "MotorVoltage": lambda y, x: y[ix.Y_MOTOR_V],
                    "CommandCounterEcho": lambda y, x: 0.0},
    "BatteryStatus": {"PackVoltage": lambda y, x: y[ix.Y_PACK_V],
                      "PackCurrent": lambda y, x: y[ix.Y_PACK_I],
                      "SOC": lambda y, x: x[ix.X_SOC] * 100.0},
    "VehicleStatus": {"VehicleSpeed": lambda y, x: y[ix.Y_SPEED] * 3.6,
                      "Grade": lambda y, x: math.tan(y[ix.Y_GRADE]) * 100.0,
                      "Odometer": lambda y, x: 0.0},
    "BatteryLimits": {"MaxDischargeCurrent": lambda y, x: y[ix.Y_IDIS_LIM],
                      "MaxChargeCurrent": lambda y, x: y[ix.Y_ICHG_LIM]},
}
TX_MSGS = [(m, TABLES.names[m]) for m in range(TABLES.n_messages)
           if TABLES.msg[m, M_ROLE] == ROLE_TX and TABLES.names[m] != "PlantStatus"]
assert sorted(n for _, n in TX_MSGS) == sorted(EXPECTED)
RANGES = {name: [(s.name, s.minimum, s.maximum) for s in
                 (DB.get_message_by_name(name).get_signal_by_name(n) for n in sigs)]
          for name, sigs in EXPECTED.items()}
for _name, _ranges in RANGES.items():  # the oracle names every signal of the message
    assert {n for n, *_ in _ranges} == {s.name for s in DB.get_message_by_name(_name).signals}
# "no limit" (a guard that is not configured) publishes as the top of the range
OPEN_ENDED = {"MaxDischargeCurrent", "MaxChargeCurrent"}

configs = st.fixed_dictionaries({
    "limits": st.fixed_dictionaries({"enabled": st.booleans()}),
    "battery": st.fixed_dictionaries({
        "cells_series": st.integers(40, 110),
        "cells_parallel": st.integers(2, 12),
        "initial_soc": st.one_of(st.floats(0.0, 0.02), st.floats(0.02, 0.98),
                                 st.floats(0.98, 1.0)),
    }),
    "vehicle": st.fixed_dictionaries({
        "mass_kg": st.floats(800.0, 2500.0),
        "gear_ratio": st.floats(4.0, 12.0),
        "rolling_resistance": st.sampled_from([0.0, 0.01]),
        "drag_area_m2": st.sampled_from([0.0, 0.6]),
    }),
})
segment = st.tuples(
    st.integers(1, 1500),  # steps of 1 ms
    st.sampled_from([ix.MODE_OFF, ix.MODE_TORQUE, ix.MODE_SPEED]),
    st.floats(-300.0, 300.0),  # torque request, N*m (the DBC range is wider)
    st.floats(-1000.0, 1000.0),  # speed request, rad/s
    st.one_of(st.none(), st.floats(-0.3, 0.3)),  # grade override, rad
)


def _check_published(node, strict):
    """Every published value decodes inside its DBC range. With the rating limits on
    (``strict``) the plant's own values are inside without clamping; with the paper's ideal
    parts an extreme command can drive e.g. the motor current past the DBC range, and the
    node's encoder then clamps it and counts the clamp. A value inside its range is
    published as itself (within half a step of the signal's scale)."""
    pl, t = node.plant, node.tables
    kn.fill_outputs(node.s, pl.buf, node.ring, node.out)
    data = np.zeros(MAX_DATA, dtype=np.uint8)
    for m, name in TX_MSGS:
        clamped = kn.encode_message(t.msg, t.bind, t.bindf, t.enum, t.muxv, t.e2e, node.ms, m,
                                    node.out, data)
        frame = data[: t.msg[m, M_LEN]].tobytes()
        msg = DB.get_message_by_name(name)
        decoded = DB.decode_message(msg.frame_id, frame, decode_choices=False)
        outside = False
        for sig, lo, hi in RANGES[name]:
            v = EXPECTED[name][sig](pl.y, pl.x)
            assert lo <= decoded[sig] <= hi, f"{name}.{sig} published {decoded[sig]}"
            if sig in OPEN_ENDED and v == math.inf:
                assert decoded[sig] == hi, f"{name}.{sig}: no limit published as {decoded[sig]}"
                continue  # no limit configured: published as the top of the range
            assert math.isfinite(v), f"{name}.{sig} = {v}"
            if not lo - 1e-9 <= v <= hi + 1e-9:
                outside = True
                assert not strict, f"{name}.{sig} = {v} outside [{lo}, {hi}] with limits on"
            else:
                half = msg.get_signal_by_name(sig).scale / 2
                assert abs(decoded[sig] - v) <= half + 1e-9 * max(1.0, abs(v)), (
                    f"{name}.{sig}: {v} published as {decoded[sig]}")
        if outside:
            assert clamped > 0, f"{name}: a value outside its range, no clamp counted"


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(over=configs, segments=st.lists(segment, min_size=1, max_size=8))
def test_random_commands_keep_the_plant_finite_and_in_range(over, segments):
    cfg = with_overrides(Config(), **over)
    pl = Plant(cfg, 1e-3)
    node = PlantNode(TABLES, pl, cfg)
    for steps, mode, torque, speed, grade in segments:
        pl.command(mode, torque, speed)
        pl.set_grade_override(grade)
        for i in range(steps):
            assert pl.step(), "a step had to be rolled back (non-finite state)"
            soc = pl.x[ix.X_SOC]
            assert 0.0 <= soc <= 1.0
            flags = pl.flags
            if soc <= cfg.battery.soc_min and pl.y[ix.Y_PACK_I] >= 0:
                assert pl.y[ix.Y_PACK_I] == 0.0 or not flags & ix.FLAG_SOC_LOW
            if soc <= cfg.battery.soc_min:
                assert flags & ix.FLAG_SOC_LOW and flags & ix.FLAG_BATTERY_ANY
                assert pl.y[ix.Y_PACK_I] <= 1e-9  # no discharge below the guard
            if soc >= cfg.battery.soc_max:
                assert flags & ix.FLAG_SOC_HIGH and flags & ix.FLAG_BATTERY_ANY
                assert pl.y[ix.Y_PACK_I] >= -1e-9  # no charge above the guard
            if i % 50 == 0 or i == steps - 1:
                assert np.all(np.isfinite(pl.x))
                _check_published(node, strict=cfg.limits.enabled)


@settings(max_examples=15, deadline=None)
@given(soc0=st.sampled_from([0.0005, 0.9995]), torque=st.floats(50.0, 300.0))
def test_soc_edges_are_held_and_flagged(soc0, torque):
    """Drive the pack into an edge: discharge at the bottom, regenerate at the top."""
    cfg = with_overrides(Config(), battery={"initial_soc": soc0})
    pl = Plant(cfg, 1e-3)
    if soc0 < 0.5:
        pl.command(ix.MODE_TORQUE, torque)
    else:
        pl.x[ix.X_OMEGA] = 600.0
        pl.command(ix.MODE_TORQUE, -torque)
    seen = 0
    for _ in range(3000):
        assert pl.step()
        soc = pl.x[ix.X_SOC]
        assert 0.0 <= soc <= 1.0
        if soc in (0.0, 1.0):
            seen |= pl.flags
    assert seen & (ix.FLAG_SOC_LOW | ix.FLAG_SOC_HIGH)
