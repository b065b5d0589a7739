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
