"""A sample controller under test: cruise control for the bevhil plant.

It is written the way a controller developer would write theirs: it knows nothing of the
plant, only the vehicle speed it measures and the torque request it gives, in the units of
the DBC (km/h in, N*m out).
"""

from __future__ import annotations


class CruiseController:
    """PI speed controller with anti-windup: torque (N*m) to hold ``set_kmh``."""

    def __init__(self, set_kmh: float, kp: float = 25.0, ki: float = 12.0,
                 max_nm: float = 70.0, dt: float = 0.01):
        self.set_kmh = set_kmh
        self.kp = kp  # N*m per km/h
        self.ki = ki  # N*m per (km/h * s)
        self.max_nm = max_nm
        self.dt = dt
        self.integral = 0.0

    def update(self, speed_kmh: float) -> float:
        err = self.set_kmh - speed_kmh
        out = self.kp * err + self.integral
        limited = max(-self.max_nm, min(self.max_nm, out))
        if limited == out or (out > limited) != (err > 0):  # integrate unless winding up
            self.integral += self.ki * err * self.dt
        return limited


class BatteryGuard:
    """What the controller does with BatteryStatus: derate the torque limit as the SOC falls
    below ``derate_below_pct`` (to 0 at ``empty_pct``), and command no torque at all while
    BatteryStatus is stale (older than ``stale_s``: a lost BMS is no permission to drive)."""

    def __init__(self, derate_below_pct: float = 20.0, empty_pct: float = 10.0,
                 stale_s: float = 0.05):
        self.derate_below_pct = derate_below_pct
        self.empty_pct = empty_pct
        self.stale_s = stale_s
        self.stale_events = 0
        self._stale = False

    def limit(self, max_nm: float, soc_pct: float | None, age_s: float | None) -> float:
        stale = soc_pct is None or age_s is None or age_s > self.stale_s
        if stale and not self._stale:
            self.stale_events += 1
        self._stale = stale
        if stale:
            return 0.0
        span = self.derate_below_pct - self.empty_pct
        share = min(1.0, max(0.0, (soc_pct - self.empty_pct) / span))
        return max_nm * share
