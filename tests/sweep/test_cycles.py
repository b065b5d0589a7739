"""Drive cycles: the paper's, and standard cycles from their packages, checked against the
published figures (EPA: UDDS 1369 s, 7.45 mi, 56.7 mph; HWFET 765 s, 10.26 mi, 59.9 mph;
UNECE GTR 15: WLTC class 3b 1800 s, 23.266 km, 131.3 km/h)."""

from __future__ import annotations

import numpy as np
import pytest

from bevhil.errors import ScenarioError
from bevhil.sweep.cycles import MILE, MPH, get_cycle


def test_paper_cycles_come_from_the_scenarios():
    c = get_cycle("hard")
    assert c.duration_s == 30.0 and c.v.max() == 9.0
    hill = get_cycle("hill-up", "distance")
    assert hill.grade_by_distance and hill.grade_rad.max() == pytest.approx(np.radians(8))


def test_unknown_cycle():
    with pytest.raises(ScenarioError) as e:
        get_cycle("nedc")
    assert str(e.value) == ("cycle: expected one of hard, gentle, hill-up, hill-down, udds, "
                            "hwfet, wltc3b, but got 'nedc'")


@pytest.mark.parametrize("name,dur,miles,top_mph", [("udds", 1369, 7.45, 56.7),
                                                    ("hwfet", 765, 10.26, 59.9)])
def test_epa_cycles(name, dur, miles, top_mph):
    pytest.importorskip("fastsim")
    c = get_cycle(name)
    assert c.duration_s == dur and len(c.t) == dur + 1
    assert np.all(np.diff(c.t) == 1.0)
    assert c.distance_m / MILE == pytest.approx(miles, abs=0.005)
    assert c.v.max() == pytest.approx(top_mph * MPH, abs=1e-12)
    assert np.allclose(c.v / MPH, np.round(c.v / MPH, 1), atol=1e-9)  # 0.1 mph table


def test_wltc_class_3b():
    pytest.importorskip("wltp")
    c = get_cycle("wltc3b")
    assert c.duration_s == 1800 and len(c.t) == 1801
    assert c.distance_m == pytest.approx(23266, abs=1.0)
    assert c.v.max() * 3.6 == pytest.approx(131.3)
    assert (c.v * 3.6).sum() == pytest.approx(83758.6, abs=0.05)  # GTR 15 checksum
