"""Speed-tracking driver for offline runs: a discrete PID with back-calculation anti-windup.

Sampled every ``period`` seconds like an ECU task; output is the torque request at the
motor shaft (N*m), held until the next sample. Derivative acts on the measurement (no kick
on set-point steps).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from bevhil._jit import njit

if TYPE_CHECKING:  # annotations only
    from bevhil.config import Config

# gains array g
D_KP = 0  # N*m per m/s
D_KI = 1  # N*m per m
D_KD = 2  # N*m*s^2/m (on measured acceleration)
D_TMAX = 3  # output bound, N*m
D_KAW = 4  # back-calculation gain, 1/s
D_PERIOD = 5  # sample period, s
ND = 6

# state array s
S_INT = 0  # integral term, N*m
S_PREV_V = 1  # last measured speed, m/s
S_HAVE_PREV = 2
NS = 3


def driver_gains(cfg: Config) -> np.ndarray:
    d = cfg.driver
    g = np.zeros(ND)
    g[D_KP] = d.kp_nm_per_m_s
    g[D_KI] = d.ki_nm_per_m
    g[D_KD] = d.kd_nm_s2_per_m
    g[D_TMAX] = d.max_torque_nm
    g[D_KAW] = d.anti_windup_gain_per_s
    g[D_PERIOD] = d.period_s
    return g


@njit
def driver_update(v_des, v, g, s):
    """One PID sample: returns the torque request (N*m) and updates the state ``s``."""
    dt = g[D_PERIOD]
    e = v_des - v
    deriv = 0.0
    if s[S_HAVE_PREV] > 0.5:
        deriv = -(v - s[S_PREV_V]) / dt
    s[S_PREV_V] = v
    s[S_HAVE_PREV] = 1.0
    u_unsat = g[D_KP] * e + s[S_INT] + g[D_KD] * deriv
    tmax = g[D_TMAX]
    u = min(max(u_unsat, -tmax), tmax)
    s[S_INT] += dt * (g[D_KI] * e + g[D_KAW] * (u - u_unsat))
    return u
