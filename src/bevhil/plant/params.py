"""Config -> the flat parameter vector ``p`` (SI units, named indices)."""

from __future__ import annotations

import math

import numpy as np

from bevhil.config.schema import Config
from bevhil.plant import indices as ix
from bevhil.plant.motor import motor_constant


def build_params(cfg: Config, grade_by_distance: bool | None = None) -> np.ndarray:
    """The parameter vector for ``cfg``. ``grade_by_distance`` overrides terrain.grade_index."""
    b, c, m, v = cfg.battery, cfg.converter, cfg.motor, cfg.vehicle
    p = np.zeros(ix.NP)
    p[ix.P_NS] = b.cells_series
    p[ix.P_NP] = b.cells_parallel
    p[ix.P_CAP_AS] = 3600.0 * b.cell_capacity_ah
    p[ix.P_SOC_MIN] = b.soc_min
    p[ix.P_SOC_MAX] = b.soc_max
    p[ix.P_VCELL_MIN] = b.cell_voltage_min_v
    p[ix.P_VCELL_MAX] = b.cell_voltage_max_v
    p[ix.P_IDIS_MAX] = b.max_discharge_current_a
    p[ix.P_ICHG_MAX] = b.max_charge_current_a
    p[ix.P_LIMITS_ON] = 1.0 if cfg.limits.enabled else 0.0
    p[ix.P_CONV_A] = c.loss_constant_w
    p[ix.P_CONV_B] = c.loss_linear_w_per_a
    p[ix.P_CONV_C] = c.loss_quadratic_w_per_a2
    p[ix.P_CONV_IMAX] = c.max_current_a
    p[ix.P_CONV_PMAX] = c.max_power_w
    p[ix.P_RA] = m.resistance_ohm
    p[ix.P_LA] = m.inductance_h
    p[ix.P_JA] = m.inertia_kg_m2
    p[ix.P_K] = motor_constant(m.rated_voltage_v, m.resistance_ohm, m.rated_current_a,
                               m.rated_speed_rpm)
    p[ix.P_IPEAK] = m.peak_current_a
    p[ix.P_PPEAK] = m.peak_power_w
    p[ix.P_TAU_I] = m.current_loop_time_constant_s
    p[ix.P_SPD_KP] = m.speed_loop_kp_a_per_rad_s
    p[ix.P_SPD_KI] = m.speed_loop_ki_a_per_rad
    p[ix.P_MASS] = v.mass_kg
    p[ix.P_RADIUS] = v.tire_radius_m
    p[ix.P_GEAR] = v.gear_ratio
    p[ix.P_G] = v.gravity_m_s2
    p[ix.P_CRR] = v.rolling_resistance
    p[ix.P_CDA] = v.drag_area_m2
    p[ix.P_RHO_AIR] = v.air_density_kg_m3
    p[ix.P_V_EPS] = v.sign_smoothing_speed_m_s
    p[ix.P_BRAKE_MAX] = v.max_brake_force_n if v.friction_brake else 0.0
    if grade_by_distance is None:
        grade_by_distance = cfg.terrain.grade_index == "distance"
    p[ix.P_GRADE_BY_DIST] = 1.0 if grade_by_distance else 0.0
    return p


def initial_state(cfg: Config, soc: float | None = None) -> np.ndarray:
    """The state at rest with relaxed RC circuits and SOC from the config (or ``soc``)."""
    x = np.zeros(ix.NX)
    x[ix.X_SOC] = cfg.battery.initial_soc if soc is None else soc
    return x


def substeps_for(step_s: float, cfg: Config, motor_active: bool = True) -> int:
    """Substeps so that each RK4 substep is at most the current-loop time constant.

    RK4 is stable for h*|lambda| < 2.78; with h <= tau_c the fastest mode (-1/tau_c) sits at
    h*lambda >= -1, where RK4's amplification 0.375 tracks exp(-1) = 0.368 (see docs/model.md).
    """
    if not motor_active:  # battery-only runs: the current loop is at rest at exactly zero
        return cfg.simulation.substeps
    n = max(cfg.simulation.substeps, math.ceil(step_s / cfg.motor.current_loop_time_constant_s
                                               - 1e-9))
    return int(n)
