"""Bidirectional DC/DC power converter (Seaman & McPhee 2010, sec. 2.2).

The paper's converter is ideal (efficiency 1.0): the pack delivers exactly the motor-side
power. The loss model ``P_loss = a + b*|I_m| + c*I_m^2`` (W; I_m the motor-side current)
adds what the paper names as the next step (a Hellgren-style efficiency model).
"""

from __future__ import annotations

import math

from bevhil._jit import njit


@njit
def converter_loss(i_m, a_w, b_w_per_a, c_w_per_a2):
    """Converter loss, W, for motor-side current ``i_m`` (A)."""
    return a_w + b_w_per_a * abs(i_m) + c_w_per_a2 * i_m * i_m


@njit
def motor_current_window(p_lo_w, p_hi_w, k_omega_v, r_total_ohm, b_w_per_a, a_w):
    """Motor current bounds (A) that keep the pack-side power within ``[p_lo, p_hi]``.

    Uses the steady-state pack power of a motor current I,
    ``P(I) = (R_a + c) I^2 + (k*omega) I + a + b|I|``; ``r_total_ohm = R_a + c``.
    Returns ``(i_lo <= 0, i_hi >= 0)``; ``-inf`` where no lower bound applies. Roots are taken
    in the cancellation-free form.
    """
    A = r_total_ohm
    # discharge side, I >= 0: A I^2 + (k w + b) I + (a - P_hi) = 0, largest root
    if math.isinf(p_hi_w):
        i_hi = math.inf
    else:
        B = k_omega_v + b_w_per_a
        C = a_w - p_hi_w
        if C >= 0.0:
            i_hi = 0.0
        else:
            d = B * B - 4.0 * A * C
            sd = math.sqrt(d)
            if B >= 0.0:
                i_hi = -2.0 * C / (B + sd)
            else:
                i_hi = (-B + sd) / (2.0 * A)
    # charge side, I <= 0: A I^2 + (k w - b) I + (a - P_lo) >= 0, root nearest zero
    if math.isinf(p_lo_w):
        i_lo = -math.inf
    else:
        B = k_omega_v - b_w_per_a
        C = a_w - p_lo_w  # >= 0: p_lo <= 0 <= a
        d = B * B - 4.0 * A * C
        if B <= 0.0 or d < 0.0:
            # k*omega <= b: a negative current draws power from the pack; no charge bound
            i_lo = -math.inf
        else:
            i_lo = -2.0 * C / (B + math.sqrt(d))
    return i_lo, i_hi
