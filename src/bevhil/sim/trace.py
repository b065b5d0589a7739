"""Trace columns of offline runs and of the HIL recorder (SI units; soc a fraction), and
the one kernel that writes a trace row from the plant arrays (both use it)."""

TRACE_COLUMNS = (
    "t_s", "soc", "pack_voltage_v", "pack_current_a", "motor_voltage_v", "motor_current_a",
    "motor_speed_rad_s", "motor_torque_nm", "vehicle_speed_m_s", "desired_speed_m_s",
    "position_m", "elevation_m", "grade_rad",
    # beyond the required set
    "torque_request_nm", "brake_force_n", "cell_voltage_v", "v_ts_v", "v_tl_v",
    "e_pack_j", "e_copper_j", "e_converter_j", "e_brake_j", "e_resist_j", "flags",
    "e_battery_loss_j", "e_chemical_j", "e_cap_var_j", "cap_energy_j",
)
COL = {name: i for i, name in enumerate(TRACE_COLUMNS)}
NCOL = len(TRACE_COLUMNS)


# ---- the row writer (imports below the column table: the kernel needs COL) ----
from bevhil._jit import njit  # noqa: E402
from bevhil.plant import indices as ix  # noqa: E402

_C = COL
C_T, C_SOC, C_PV, C_PI = _C["t_s"], _C["soc"], _C["pack_voltage_v"], _C["pack_current_a"]
C_MV, C_MI, C_W, C_TQ = (_C["motor_voltage_v"], _C["motor_current_a"], _C["motor_speed_rad_s"],
                         _C["motor_torque_nm"])
C_V, C_VD, C_POS, C_EL, C_GR = (_C["vehicle_speed_m_s"], _C["desired_speed_m_s"],
                                _C["position_m"], _C["elevation_m"], _C["grade_rad"])
C_TR, C_BF, C_VC, C_VTS, C_VTL = (_C["torque_request_nm"], _C["brake_force_n"],
                                  _C["cell_voltage_v"], _C["v_ts_v"], _C["v_tl_v"])
C_EP, C_ECU, C_ECV, C_EBR, C_ERS, C_FL = (_C["e_pack_j"], _C["e_copper_j"],
                                          _C["e_converter_j"], _C["e_brake_j"],
                                          _C["e_resist_j"], _C["flags"])
C_EBL, C_ECH, C_ECA, C_CAP = (_C["e_battery_loss_j"], _C["e_chemical_j"], _C["e_cap_var_j"],
                              _C["cap_energy_j"])


@njit
def fill_trace_row(out, r, t, x, u, v_des, y):  # pragma: no cover - compiled
    """Row ``r`` of ``out`` (rows x NCOL) at plant time ``t`` (s), SI units, no allocation.

    ``v_des`` is the desired speed (m/s): the drive cycle offline; in a HIL run the
    commanded speed as a vehicle speed in ControlMode Speed, NaN otherwise."""
    out[r, C_T] = t
    out[r, C_SOC] = x[ix.X_SOC]
    out[r, C_PV] = y[ix.Y_PACK_V]
    out[r, C_PI] = y[ix.Y_PACK_I]
    out[r, C_MV] = y[ix.Y_MOTOR_V]
    out[r, C_MI] = y[ix.Y_MOTOR_I]
    out[r, C_W] = y[ix.Y_OMEGA]
    out[r, C_TQ] = y[ix.Y_TORQUE]
    out[r, C_V] = y[ix.Y_SPEED]
    out[r, C_VD] = v_des
    out[r, C_POS] = x[ix.X_POS]
    out[r, C_EL] = x[ix.X_ELEV]
    out[r, C_GR] = y[ix.Y_GRADE]
    out[r, C_TR] = u[ix.U_TORQUE]
    out[r, C_BF] = y[ix.Y_BRAKE_F]
    out[r, C_VC] = y[ix.Y_VCELL]
    out[r, C_VTS] = x[ix.X_VTS]
    out[r, C_VTL] = x[ix.X_VTL]
    out[r, C_EP] = x[ix.X_E_PACK]
    out[r, C_ECU] = x[ix.X_E_CU]
    out[r, C_ECV] = x[ix.X_E_CONV]
    out[r, C_EBR] = x[ix.X_E_BRAKE]
    out[r, C_ERS] = x[ix.X_E_RES]
    out[r, C_FL] = y[ix.Y_FLAGS]
    out[r, C_EBL] = x[ix.X_E_BATT]
    out[r, C_ECH] = x[ix.X_E_CHEM]
    out[r, C_ECA] = x[ix.X_E_CVAR]
    out[r, C_CAP] = y[ix.Y_E_CAP]
