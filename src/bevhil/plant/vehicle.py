"""1-D vehicle on an incline behind a fixed gear (Seaman & McPhee 2010 eq. 3, Table 2).

    tau_shaft = (m R / rho) * ((R / rho) theta'' + g sin(alpha))          (eq. 3)

with the motor inertia reflected (J_a rho^2 / R^2 of equivalent mass) and, beyond the
paper, rolling resistance C_rr m g cos(alpha) sgn(v), aerodynamic drag 1/2 rho_air C_d A v|v|
and a friction brake opposing motion. sgn(v) is smoothed as tanh(v / v_eps).
"""

from __future__ import annotations

import math

from bevhil._jit import njit


@njit
def road_forces(v, alpha, mass, g, crr, cda, rho_air, v_eps):
    """(gravity, resistance) forces opposing forward motion, N.

    gravity = m g sin(alpha); resistance = rolling + aerodynamic drag.
    """
    f_grav = mass * g * math.sin(alpha)
    f_roll = crr * mass * g * math.cos(alpha) * math.tanh(v / v_eps)
    f_aero = 0.5 * rho_air * cda * v * abs(v)
    return f_grav, f_roll + f_aero


@njit
def equivalent_inertia(j_a, mass, radius, gear):
    """Inertia seen at the motor shaft, kg*m^2: J_a + m (R/rho)^2."""
    r = radius / gear
    return j_a + mass * r * r
