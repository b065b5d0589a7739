"""Offline simulation: the Python API over the many-steps kernel.

>>> import bevhil
>>> tr = bevhil.simulate("configs/paper-2010.toml", "hill-up")
>>> tr["soc"][-1], tr.energy_balance()["residual_rel"]
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevhil.config import Config, as_config, with_overrides
from bevhil.errors import ConfigError
from bevhil.plant import indices as ix
from bevhil.plant.params import build_params, initial_state, substeps_for
from bevhil.sim.driver import NS, driver_gains
from bevhil.sim.kernel import run_offline
from bevhil.sim.scenarios import KIND_PACK_CURRENT, Scenario, get_scenario
from bevhil.sim.trace import COL, NCOL, TRACE_COLUMNS


@dataclass
class Trace:
    """A simulated run: ``data`` is (rows x columns) float64; ``trace[name]`` is a column."""

    data: np.ndarray
    config: Config
    scenario: Scenario
    step_s: float
    substeps: int
    wall_s: float
    params: np.ndarray
    completed: bool = True
    columns: tuple[str, ...] = field(default=TRACE_COLUMNS)
    #: fmi2DoStep calls of an FMU plant (``plant.fmu``); 0 for the built-in plant
    fmu_steps: int = 0

    def __getitem__(self, name: str) -> np.ndarray:
        col: np.ndarray = self.data[:, COL[name]]
        return col

    def __len__(self) -> int:
        return int(self.data.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.data[-1, 0])

    @property
    def real_time_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else math.inf

    def energy_balance(self) -> dict[str, float]:
        """Pack terminal energy against where it went, J (first to last row)."""
        p = self.params
        j_eq = p[ix.P_JA] + p[ix.P_MASS] * (p[ix.P_RADIUS] / p[ix.P_GEAR]) ** 2
        w = self["motor_speed_rad_s"]
        i = self["motor_current_a"]
        kinetic = 0.5 * j_eq * (w[-1] ** 2 - w[0] ** 2)
        potential = p[ix.P_MASS] * p[ix.P_G] * (self["elevation_m"][-1] - self["elevation_m"][0])
        magnetic = 0.5 * p[ix.P_LA] * (i[-1] ** 2 - i[0] ** 2)

        def d(name):
            c = self[name]
            return float(c[-1] - c[0])

        pack = d("e_pack_j")
        parts = {
            "kinetic_j": float(kinetic), "potential_j": float(potential),
            "copper_j": d("e_copper_j"), "converter_j": d("e_converter_j"),
            "brake_j": d("e_brake_j"), "resistance_j": d("e_resist_j"),
            "magnetic_j": float(magnetic),
        }
        total = sum(parts.values())
        residual = pack - total
        scale = max(abs(pack), sum(abs(v) for v in parts.values()), 1e-9)
        return {"pack_terminal_j": pack, **parts, "residual_j": residual,
                "residual_rel": residual / scale}

    def battery_balance(self) -> dict[str, float]:
        """The pack's own balance, J: chemical energy (integral of V_oc I) against terminal
        energy + internal losses + the change of RC capacitor energy, less the part that
        moves with the SOC-dependent capacitance (V I = d(CV^2/2)/dt - C'V^2/2 + V^2/R)."""
        def d(name):
            c = self[name]
            return float(c[-1] - c[0])

        chem = d("e_chemical_j")
        parts = {"pack_terminal_j": d("e_pack_j"), "internal_loss_j": d("e_battery_loss_j"),
                 "capacitor_j": d("cap_energy_j"), "capacitance_change_j": -d("e_cap_var_j")}
        residual = chem - sum(parts.values())
        scale = max(abs(chem), sum(abs(v) for v in parts.values()), 1e-9)
        return {"chemical_j": chem, **parts, "residual_j": residual,
                "residual_rel": residual / scale}

    def to_csv(self, path: str | os.PathLike) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.columns)
            for row in self.data:
                w.writerow([f"{v:.10g}" for v in row])


def prepare(config: Config | str | os.PathLike | None, scenario: str | Scenario,
            grade_index: str | None = None) -> tuple[Config, Scenario]:
    """Resolve config and scenario; apply the scenario's config needs (single cell, limits)."""
    cfg = as_config(config)
    gi = grade_index or cfg.terrain.grade_index
    sc = get_scenario(scenario, gi) if isinstance(scenario, str) else scenario
    over: dict[str, dict[str, Any]] = {}
    if sc.single_cell:
        over["battery"] = {"cells_series": 1, "cells_parallel": 1}
    if sc.force_limits:
        over["limits"] = {"enabled": True}
    if sc.initial_soc is not None:
        over.setdefault("battery", {})["initial_soc"] = sc.initial_soc
    if over:
        cfg = with_overrides(cfg, **over)
    return cfg, sc


#: The longest RK4 step (s): the range of the config's ``simulation.step_s``.
MAX_STEP_S = 0.1
#: How :func:`step_plan` names its arguments in errors: (label, scale, unit).
API_NAMES = {"step_s": ("step_s", 1.0, "s"), "record_every_s": ("record_every_s", 1.0, "s"),
             "driver_period_s": ("driver_period_s", 1.0, "s")}


def _whole(ratio: float) -> int | None:
    """``ratio`` as an integer >= 1 when it is one (to 1e-6), else None."""
    n = round(ratio)
    return n if n >= 1 and abs(ratio - n) <= 1e-6 * max(1.0, ratio) else None


def step_plan(cfg: Config, sc: Scenario, step_s: float | None = None,
              record_every_s: float | None = None, driver_period_s: float | None = None,
              names: dict[str, tuple[str, float, str]] = API_NAMES) -> tuple[float, int, int]:
    """(step, record every N steps, driver every N steps), checked; ConfigError otherwise.

    Every period given must be a finite number > 0; the step at most :data:`MAX_STEP_S`;
    the record period and (for vehicle scenarios) the driver period whole numbers of
    steps, so no period is silently rounded to another. ``names`` maps each argument
    to the label, scale and unit its errors use (the CLI gives its flags in ms).
    """
    def shown(key: str, v: float) -> str:
        _, scale, unit = names[key]
        return f"{v * scale:g} {unit}"

    for key, v in (("step_s", step_s), ("record_every_s", record_every_s),
                   ("driver_period_s", driver_period_s)):
        if v is None:
            continue
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not (ok and v > 0):
            flag, scale, unit = names[key]
            got = f"{v * scale:g}" if ok else repr(v)
            raise ConfigError(f"{flag}: expected a number > 0 ({unit}), but got {got}")
    label = names["step_s"][0]
    if step_s is not None:
        h, where = float(step_s), ""
    elif sc.default_step_s:
        h, where = sc.default_step_s, f" (the {sc.name} default)"
    else:
        h, where = cfg.simulation.step_s, f" (simulation.step_s of {cfg.source})"
    if h > MAX_STEP_S:
        raise ConfigError(f"{label}: expected a step <= {shown('step_s', MAX_STEP_S)}, but got "
                          f"{shown('step_s', h)}{where}")
    def whole_steps(key: str, given: float | None, default: float, default_where: str,
                    what: str) -> int:
        period = float(given) if given is not None else default
        n = _whole(period / h)
        if n is not None or (key == "driver_period_s" and sc.kind == KIND_PACK_CURRENT):
            return n or max(1, int(round(period / h)))  # a current cycle has no driver
        ratio = f"{period / h:.3g} steps"
        if given is not None:  # the period the caller gave is the odd one
            raise ConfigError(f"{names[key][0]}: expected a whole number of steps of "
                              f"{shown('step_s', h)}{where}, but got {shown(key, period)} "
                              f"({ratio})")
        raise ConfigError(f"{label}: expected a step that divides the {what} "
                          f"({shown(key, period)}, {default_where}) into whole steps, but got "
                          f"{shown('step_s', h)} ({ratio})")

    rec_every = whole_steps("record_every_s", record_every_s,
                            1.0 if sc.kind == KIND_PACK_CURRENT else h,
                            f"the {sc.name} default", "record period")
    drv_every = whole_steps("driver_period_s", driver_period_s, cfg.driver.period_s,
                            f"driver.period_s of {cfg.source}", "driver period")
    return h, rec_every, drv_every


def simulate(config: Config | str | os.PathLike | None = None, scenario: str | Scenario = "hill-up",
             *, step_s: float | None = None, record_every_s: float | None = None,
             driver_period_s: float | None = None, grade_index: str | None = None,
             initial_soc: float | None = None) -> Trace:
    """Simulate a scenario offline and return its :class:`Trace`.

    ``step_s`` defaults to the scenario's (pulse-discharge: 0.1 s) or the config's
    ``simulation.step_s``; ``record_every_s`` to one row per step (pulse-discharge: 1 s);
    ``driver_period_s`` to ``driver.period_s``. The record and driver periods must be
    whole numbers of steps, the step at most 0.1 s (:func:`step_plan`; ConfigError else).
    """
    cfg, sc = prepare(config, scenario, grade_index)
    h, rec_every, drv_every = step_plan(cfg, sc, step_s, record_every_s, driver_period_s)
    if cfg.plant.fmu is not None:  # an FMU plant (docs/fmi.md); fmpy only when asked for
        if initial_soc is not None:
            raise ConfigError(f"{cfg.source}: plant.fmu: expected no initial_soc with an FMU "
                              f"plant (its SOC is its own), but got {initial_soc}")
        from bevhil.fmi.simulate import simulate_fmu  # noqa: PLC0415 (FMU plants only: fmpy is the optional fmi extra)

        return simulate_fmu(cfg, sc, h, rec_every, drv_every)
    nsteps = int(round(sc.duration_s / h))
    g = driver_gains(cfg)
    g[5] = drv_every * h  # the PID's own dt is the real sample period
    nsub = substeps_for(h, cfg, motor_active=sc.kind != KIND_PACK_CURRENT)
    p = build_params(cfg, grade_by_distance=sc.grade_by_distance)
    x = initial_state(cfg, initial_soc)
    ds = np.zeros(NS)
    nrows = (nsteps + rec_every - 1) // rec_every + 1
    out = np.empty((nrows, NCOL))  # every row handed back is written
    blend = 1.0 if cfg.vehicle.friction_brake else 0.0
    t0 = time.perf_counter()
    f64 = np.ascontiguousarray  # the kernel runs on raw pointers: C-contiguous float64 only
    gx, gy = f64(sc.grade_x, dtype=np.float64), f64(sc.grade_rad, dtype=np.float64)
    ct, cv = f64(sc.cycle_t, dtype=np.float64), f64(sc.cycle_v, dtype=np.float64)
    rows, done = run_offline(x, p, gx, gy, ct, cv, sc.kind, blend, g, ds, h, nsub, nsteps,
                             drv_every, rec_every, out)
    wall = time.perf_counter() - t0
    return Trace(out[:rows], cfg, sc, h, nsub, wall, p, completed=(done == nsteps))
