"""Drive cycles for the sweep: the paper's, and standard cycles from packages that ship them.

Sources (docs/sweep.md):

- ``hard``, ``gentle``, ``hill-up``, ``hill-down``: Seaman & McPhee 2010 (sec. 3, Table 3,
  Fig. 5) as built in :mod:`bevhil.sim.scenarios` (30 s, with our documented deceleration).
- ``udds``, ``hwfet``: US EPA dynamometer driver's aids (UDDS, 40 CFR 86 App. I, 1369 s;
  HWFET, 40 CFR 600 App. I, 765 s), 1 Hz, as shipped by NREL's ``fastsim`` package
  (``fastsim.Cycle.from_resource``; pip install fastsim). fastsim stores m/s converted
  from the EPA's 0.1 mph values; we round back to 0.1 mph and convert with the exact
  0.44704 m/s per mph, so the table is the EPA's own.
- ``wltc3b``: UNECE GTR No. 15, Annex 1, WLTC class 3b (v_max >= 120 km/h), 1800 s, 1 Hz,
  0.1 km/h, as shipped by the JRC's ``wltp`` package (``wltp.cycles.class3``; pip install
  wltp==0.1.2a0), which also carries the GTR's checksum.

Nothing here is typed in by hand: a cycle whose package is missing is not available, and
every loaded table is checked against the published duration, distance and top speed
(``CHECKS``) before use.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from bevhil.errors import ScenarioError
from bevhil.sim.scenarios import get_scenario

MPH = 0.44704  # m/s per mile/h, exact
MILE = 1609.344  # m, exact

PAPER_CYCLES = ("hard", "gentle", "hill-up", "hill-down")
STANDARD_CYCLES = ("udds", "hwfet", "wltc3b")
CYCLE_NAMES = PAPER_CYCLES + STANDARD_CYCLES

# Published figures: (duration s, distance m, top speed m/s, tolerance on distance m).
# UDDS 7.45 mi, 56.7 mph; HWFET 10.26 mi, 59.9 mph (EPA); WLTC 3b 23.266 km, 131.3 km/h
# (GTR 15). Distances are given to 0.01 mi / 1 m in the sources: that is the tolerance.
CHECKS = {
    "udds": (1369.0, 7.45 * MILE, 56.7 * MPH, 0.005 * MILE),
    "hwfet": (765.0, 10.26 * MILE, 59.9 * MPH, 0.005 * MILE),
    "wltc3b": (1800.0, 23266.0, 131.3 / 3.6, 1.0),
}


@dataclass(frozen=True)
class Cycle:
    """A speed-vs-time table (s, m/s) and a terrain (grade rad vs s, or vs m)."""

    name: str
    t: np.ndarray
    v: np.ndarray
    grade_x: np.ndarray
    grade_rad: np.ndarray
    grade_by_distance: bool
    source: str

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    @property
    def distance_m(self) -> float:
        """Distance of the table itself (trapezoidal, exact for piecewise-linear speed)."""
        return float(np.sum(0.5 * (self.v[1:] + self.v[:-1]) * np.diff(self.t)))


def _flat(duration: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([0.0, duration]), np.zeros(2)


def _fastsim(name: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        import fastsim  # noqa: PLC0415
    except ImportError:
        raise ScenarioError(f"cycle {name!r}: expected the fastsim package, which ships the "
                            f"EPA table (pip install fastsim), but it is not installed") from None
    d = fastsim.Cycle.from_resource(f"{name}.csv").to_dict()
    t = np.asarray(d["time_seconds"], dtype=float)
    v = np.round(np.asarray(d["speed_meters_per_second"], dtype=float) / MPH, 1) * MPH
    return t, v


def _wltc3b() -> tuple[np.ndarray, np.ndarray]:
    try:
        from wltp.cycles import class3  # noqa: PLC0415
    except ImportError:
        raise ScenarioError("cycle 'wltc3b': expected the wltp package, which ships the GTR 15 "
                            "table (pip install wltp==0.1.2a0), but it is not installed") from None
    data = class3.class_data_b()
    kmh = np.asarray(data["cycle"], dtype=float)
    if not math.isclose(float(kmh.sum()), float(data["checksum"]), abs_tol=0.05):
        raise ScenarioError(f"cycle 'wltc3b': expected the GTR 15 checksum {data['checksum']}, "
                            f"but got {kmh.sum():.1f}")
    return np.arange(kmh.size, dtype=float), kmh / 3.6


def _check(name: str, cyc: Cycle) -> None:
    dur, dist, vmax, tol = CHECKS[name]
    got = (cyc.duration_s, cyc.distance_m, float(cyc.v.max()))
    if not (got[0] == dur and abs(got[1] - dist) <= tol and abs(got[2] - vmax) < 1e-9):
        raise ScenarioError(
            f"cycle {name!r}: expected the published {dur:g} s, {dist:.0f} m, {vmax:.3f} m/s "
            f"top speed, but got {got[0]:g} s, {got[1]:.0f} m, {got[2]:.3f} m/s")


@functools.lru_cache(maxsize=32)
def get_cycle(name: str, grade_index: str = "time") -> Cycle:
    """A cycle by name (``CYCLE_NAMES``); standard cycles are checked against the sources.

    Cached: the arrays are shared, treat them as read-only."""
    if name in PAPER_CYCLES:
        sc = get_scenario(name, grade_index)
        return Cycle(name, sc.cycle_t, sc.cycle_v, sc.grade_x, sc.grade_rad,
                     sc.grade_by_distance, f"Seaman & McPhee 2010: {sc.description}")
    if name in ("udds", "hwfet"):
        t, v = _fastsim(name)
        src = ("EPA UDDS driver's aid (40 CFR 86 App. I), via fastsim" if name == "udds" else
               "EPA HWFET driver's aid (40 CFR 600 App. I), via fastsim")
    elif name == "wltc3b":
        t, v = _wltc3b()
        src = "UNECE GTR 15 Annex 1, WLTC class 3b, via wltp"
    else:
        raise ScenarioError(f"cycle: expected one of {', '.join(CYCLE_NAMES)}, but got {name!r}")
    gx, gy = _flat(float(t[-1]))
    cyc = Cycle(name, t, v, gx, gy, False, src)
    _check(name, cyc)
    return cyc


def available_cycles() -> list[str]:
    """Names whose data can be loaded here (the standard ones need their packages)."""
    out = list(PAPER_CYCLES)
    for name in STANDARD_CYCLES:
        try:
            get_cycle(name)
        except ScenarioError:
            continue
        out.append(name)
    return out
