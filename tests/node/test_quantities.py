"""One place for the value tables: the enumerations, the mapping's member names and the
compiled cycle's constants agree; unit conversions are the textbook factors."""

from __future__ import annotations

import math

import pytest

from bevhil.node import kernel as kn
from bevhil.node import quantities as q


def test_enumerations_are_the_mapping_members_and_the_kernel_constants():
    assert [m.name.lower() for m in q.PlantState] == list(q.PLANT_STATES)
    assert [m.name.lower() for m in q.ControlCommand] == list(q.CONTROL_ACTIONS)
    assert [m.name.lower() for m in q.Mode] == list(q.MODES)
    assert (kn.INIT, kn.READY, kn.RUNNING, kn.SAFE_STATE, kn.FAULT) == tuple(q.PlantState)
    assert (kn.F_TIMEOUT, kn.F_CHECKSUM, kn.F_COUNTER, kn.F_OOR) == (1, 2, 4, 8)
    assert kn.A_RESET == q.ControlCommand.RESET and kn.A_RESUME == q.ControlCommand.RESUME


@pytest.mark.parametrize("family, unit, factor", [
    ("rad/s", "rpm", 60 / (2 * math.pi)), ("rad/s", "RPM", 60 / (2 * math.pi)),
    ("m/s", "km/h", 3.6), ("m/s", "mph", 1 / 0.44704), ("1", "%", 100.0), ("1", "", 1.0),
    ("W", "kW", 1e-3), ("s", "us", 1e6), ("N*m", "Nm", 1.0), ("rad", "deg", 180 / math.pi),
])
def test_unit_factors(family, unit, factor):
    kind, f = q.conversion(family, unit)
    assert kind == q.CONV_LINEAR and f == pytest.approx(factor, rel=1e-12)


def test_grade_percent_is_a_tangent_and_misfits_are_refused():
    assert q.conversion("rad", "%") == (q.CONV_TAN_PCT, 1.0)
    assert q.conversion("m/s", "rpm") is None
    assert q.conversion("V", "A") is None
