"""DC permanent-magnet machine (Modelica DCPM; Seaman & McPhee 2010 eqs. 1-2).

    J_a theta'' - k I = -tau_load                       (eq. 1)
    L_a I' + R_a I - V + k theta' = 0                   (eq. 2)
    k = (V_nom - R_a I_nom) / omega_nom,  omega_nom = 2 pi f_nom

Current loop (our choice, see docs/model.md): the converter is a current source driven by
a PI current controller tuned by internal-model pole/zero cancellation
(K_p = L_a/tau_c, K_i = R_a/tau_c, back-EMF feed-forward). The closed loop is then exactly
``I' = (I_ref - I)/tau_c`` and eq. 2 gives the terminal voltage
``V = R_a I + k omega + L_a (I_ref - I)/tau_c``.
"""

from __future__ import annotations

import math

from bevhil._jit import njit


def motor_constant(rated_voltage_v: float, resistance_ohm: float, rated_current_a: float,
                   rated_speed_rpm: float) -> float:
    """k in V*s/rad (= N*m/A) from the nominal ratings (model.md, eq. 1-2)."""
    omega_nom = 2.0 * math.pi * rated_speed_rpm / 60.0
    return (rated_voltage_v - resistance_ohm * rated_current_a) / omega_nom


@njit
def current_derivative(i_ref, i_m, tau_c):
    """dI/dt of the closed current loop, A/s."""
    return (i_ref - i_m) / tau_c


@njit
def terminal_voltage(i_m, di_dt, omega, r_a, l_a, k):
    """Motor terminal voltage from eq. 2, V."""
    return r_a * i_m + l_a * di_dt + k * omega
