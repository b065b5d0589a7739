"""Built-in drive cycles and terrains (Seaman & McPhee 2010, sec. 3, Table 3, Fig. 5).

Our choices where the paper is silent (docs/model.md):
- deceleration: 1.5 m/s^2 for every cycle, from 23.0 s to 29.0 s, standstill to 30 s;
- hill: by time (the paper's table) 8 degrees from 9.5 s to 20.5 s; by distance, the same
  8 degrees placed where the hard cycle is at 9.5 s (60.27 m) and long enough
  (8.67 m / sin 8 deg = 62.30 m) to climb the paper's 8.67 m;
- pulse-discharge (Fig. 4): one cell from SOC 0.98, 0.24 A for 600 s then 600 s rest,
  repeated, 25 000 s, cut off at the cell's minimum voltage (limits on).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bevhil.errors import ScenarioError

V_MAX = 9.0  # m/s
A_HARD = 1.607  # m/s^2
A_GENTLE = 0.968  # m/s^2
A_DECEL = 1.5  # m/s^2 (our choice)
T_DECEL = 23.0  # s, start of deceleration (our choice)
DURATION = 30.0  # s
HILL_ANGLE = math.radians(8.0)
HILL_T = (9.5, 20.5)  # s
HILL_HEIGHT = 8.67  # m

KIND_SPEED = 0  # cycle values are desired vehicle speed, m/s (driver tracks them)
KIND_PACK_CURRENT = 1  # cycle values are pack current demand, A


@dataclass(frozen=True)
class Scenario:
    """A drive (or current) cycle and a terrain, as lookup tables in SI units."""

    name: str
    duration_s: float
    cycle_t: np.ndarray
    cycle_v: np.ndarray
    grade_x: np.ndarray  # s (grade_by_distance False) or m (True)
    grade_rad: np.ndarray
    grade_by_distance: bool = False
    kind: int = KIND_SPEED
    initial_soc: float | None = None  # None: from the config
    single_cell: bool = False
    force_limits: bool = False
    default_step_s: float | None = None
    description: str = field(default="")


def _speed_cycle(accel: float) -> tuple[np.ndarray, np.ndarray]:
    t_top = V_MAX / accel
    t_stop = T_DECEL + V_MAX / A_DECEL
    return (np.array([0.0, t_top, T_DECEL, t_stop, DURATION]),
            np.array([0.0, V_MAX, V_MAX, 0.0, 0.0]))


def hill_start_distance() -> float:
    """Position of the hard cycle at the paper's hill time (9.5 s), m."""
    t_top = V_MAX / A_HARD
    return 0.5 * A_HARD * t_top**2 + V_MAX * (HILL_T[0] - t_top)


def _terrain(sign: float, by_distance: bool) -> tuple[np.ndarray, np.ndarray]:
    a = sign * HILL_ANGLE
    if by_distance:
        x0 = hill_start_distance()
        x1 = x0 + HILL_HEIGHT / math.sin(HILL_ANGLE)
        return np.array([0.0, x0, x0, x1, x1, 1e9]), np.array([0.0, 0.0, a, a, 0.0, 0.0])
    t0, t1 = HILL_T
    return (np.array([0.0, t0, t0, t1, t1, DURATION]),
            np.array([0.0, 0.0, a, a, 0.0, 0.0]))


def _flat() -> tuple[np.ndarray, np.ndarray]:
    return np.array([0.0, DURATION]), np.zeros(2)


def _pulses(current_a=0.24, on_s=600.0, off_s=600.0, total_s=25000.0):
    ts, vs = [0.0], [current_a]
    t = 0.0
    while t < total_s:
        ts += [t + on_s, t + on_s, t + on_s + off_s, t + on_s + off_s]
        vs += [current_a, 0.0, 0.0, current_a]
        t += on_s + off_s
    return np.array(ts), np.array(vs)


SCENARIO_NAMES = ("hard", "gentle", "hill-up", "hill-down", "pulse-discharge")


def get_scenario(name: str, grade_index: str = "time") -> Scenario:
    """A built-in scenario by name; ``grade_index`` 'time' or 'distance' for the hills."""
    by_dist = grade_index == "distance"
    if name == "hard":
        ct, cv = _speed_cycle(A_HARD)
        gx, gy = _flat()
        return Scenario(name, DURATION, ct, cv, gx, gy, description="hard start, flat")
    if name == "gentle":
        ct, cv = _speed_cycle(A_GENTLE)
        gx, gy = _flat()
        return Scenario(name, DURATION, ct, cv, gx, gy, description="gentle start, flat")
    if name in ("hill-up", "hill-down"):
        ct, cv = _speed_cycle(A_HARD)
        gx, gy = _terrain(1.0 if name == "hill-up" else -1.0, by_dist)
        return Scenario(name, DURATION, ct, cv, gx, gy, grade_by_distance=by_dist,
                        description=f"hard start, 8 degree hill {name[5:]} ({grade_index}-indexed)")
    if name == "pulse-discharge":
        ct, cv = _pulses()
        gx, gy = _flat()
        return Scenario(name, 25000.0, ct, cv, gx, gy, kind=KIND_PACK_CURRENT, initial_soc=0.98,
                        single_cell=True, force_limits=True, default_step_s=0.1,
                        description="one cell, 0.24 A pulses 600 s on / 600 s off (paper Fig. 4)")
    raise ScenarioError(f"scenario: expected one of {', '.join(SCENARIO_NAMES)}, "
                        f"but got {name!r}")
