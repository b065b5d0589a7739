"""Numerical guards as properties (hypothesis): random valid configs and random command
sequences keep the plant finite, SOC in [0, 1] with BatteryLimit flagged at the edges, and
every value the plant would publish inside its DBC range."""

import math
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bevhil.canio.codec import Codec
from bevhil.canio.dbc import load_dbc
from bevhil.canio.tx import TX_SIGNALS, TxStatus, plant_providers
from bevhil.config import Config, with_overrides
from bevhil.plant import indices as ix
from bevhil.sim.plant import Plant

ROOT = Path(__file__).resolve().parents[2]
DB = load_dbc(ROOT / "dbc/bevhil.dbc")
RANGES = {name: [(s.name, s.minimum, s.maximum) for s in
                 (DB.get_message_by_name(name).get_signal_by_name(n) for n in sigs)]
          for name, sigs in TX_SIGNALS.items() if name != "PlantStatus"}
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


CODEC = Codec(DB)
ENC = {name: CODEC.encoder(name, list(TX_SIGNALS[name])) for name in RANGES}


def _check_published(pl, status, strict):
    """Every published value decodes inside its DBC range. With the rating limits on
    (``strict``) the plant's own values are inside without clamping; with the paper's ideal
    parts an extreme command can drive e.g. the motor current past the DBC range, and the
    encoder then clamps it and counts the clamp."""
    prov = plant_providers(pl.y, pl.x, status)
    for name, fn in prov.items():
        values = fn()
        enc = ENC[name]
        before = enc.clamp_count
        data = enc.encode(values)
        decoded = DB.decode_message(enc.frame_id, data, decode_choices=False)
        outside = False
        for (sig, lo, hi), v in zip(RANGES[name], values):
            assert lo <= decoded[sig] <= hi, f"{name}.{sig} published {decoded[sig]}"
            if sig in OPEN_ENDED and v == math.inf:
                continue  # no limit configured: published as the top of the range
            assert math.isfinite(v), f"{name}.{sig} = {v}"
            if not lo - 1e-9 <= v <= hi + 1e-9:
                outside = True
                assert not strict, f"{name}.{sig} = {v} outside [{lo}, {hi}] with limits on"
        if outside:
            assert enc.clamp_count > before


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(over=configs, segments=st.lists(segment, min_size=1, max_size=8))
def test_random_commands_keep_the_plant_finite_and_in_range(over, segments):
    cfg = with_overrides(Config(), **over)
    pl = Plant(cfg, 1e-3)
    status = TxStatus()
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
                _check_published(pl, status, strict=cfg.limits.enabled)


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
