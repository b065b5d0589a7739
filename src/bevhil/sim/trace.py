"""Trace columns of offline runs and of the HIL recorder (SI units; soc a fraction)."""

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
