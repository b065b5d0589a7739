"""``bevhil simulate`` with an FMU plant: the offline driver around :class:`FmuPlant`.

The same loop as :func:`bevhil.sim.kernel.run_offline` (the driver sampled every
``drv_every`` steps and held, a trace row every ``rec_every`` steps, the row's outputs
those at its time), in Python around one ``fmi2DoStep`` per step.
"""

from __future__ import annotations

import math
import time

import numpy as np

from bevhil.config import Config
from bevhil.errors import ConfigError
from bevhil.fmi.plant import FmuPlant, open_fmu_plant
from bevhil.plant import indices as ix
from bevhil.plant.tables import interp
from bevhil.sim.driver import NS, driver_gains, driver_update
from bevhil.sim.offline import Trace  # offline imports this module lazily
from bevhil.sim.scenarios import KIND_PACK_CURRENT, Scenario
from bevhil.sim.trace import NCOL, fill_trace_row


def simulate_fmu(cfg: Config, sc: Scenario, h: float, rec_every: int, drv_every: int) -> Trace:
    """Run ``sc`` on the FMU of ``cfg.plant.fmu``; returns a :class:`bevhil.sim.offline.Trace`.

    The FMU owns its parameters and terrain: an FMU with a String parameter ``terrain``
    (bevhil's own) gets the scenario's name. Scenarios that change the configuration
    (pulse-discharge: one cell, limits on, its own SOC) need the built-in plant."""

    if sc.single_cell or sc.force_limits or sc.initial_soc is not None:
        raise ConfigError(f"{cfg.source}: plant.fmu: expected a scenario that keeps the "
                          f"configuration, but {sc.name} changes it (one cell, limits or its "
                          f"own SOC): run it on the built-in plant")
    plant = open_fmu_plant(cfg, h, sc)
    try:
        return _run(plant, cfg, sc, h, rec_every, drv_every, Trace)
    finally:
        plant.close()


def _run(plant: FmuPlant, cfg: Config, sc: Scenario, h: float, rec_every: int, drv_every: int,
         Trace: type[Trace]) -> Trace:
    nsteps = int(round(sc.duration_s / h))
    g = driver_gains(cfg)
    g[5] = drv_every * h
    ds = np.zeros(NS)
    nrows = (nsteps + rec_every - 1) // rec_every + 1
    out = np.empty((nrows, NCOL))
    ct = np.ascontiguousarray(sc.cycle_t, dtype=np.float64)
    cv = np.ascontiguousarray(sc.cycle_v, dtype=np.float64)
    u, x, y = plant.u, plant.x, plant.y
    u[ix.U_GRADE] = math.nan
    u[ix.U_BRAKE_BLEND] = 1.0 if cfg.vehicle.friction_brake else 0.0
    pack = sc.kind == KIND_PACK_CURRENT
    u[ix.U_MODE] = ix.MODE_PACK_CURRENT if pack else ix.MODE_TORQUE
    plant.engage()  # offline, the terrain's clock runs from t = 0
    r_over_g = plant.p[ix.P_RADIUS] / plant.p[ix.P_GEAR]
    rows = 0
    v_des = 0.0
    done = nsteps
    t0 = time.perf_counter()
    for i in range(nsteps):
        t = i * h
        if i % drv_every == 0:
            v_des = interp(t, ct, cv)
            if pack:
                u[ix.U_PACK_CURRENT] = v_des
            else:
                u[ix.U_TORQUE] = driver_update(v_des, y[ix.Y_OMEGA] * r_over_g, g, ds)
        if i % rec_every == 0:
            fill_trace_row(out, rows, t, x, u, v_des, y)
            rows += 1
        if not plant.step():
            done = i
            break
    else:
        if rows < nrows:
            fill_trace_row(out, rows, nsteps * h, x, u, interp(nsteps * h, ct, cv), y)
            rows += 1
    wall = time.perf_counter() - t0
    return Trace(out[:rows], cfg, sc, h, 1, wall, plant.p.copy(), completed=(done == nsteps),
                 fmu_steps=plant.steps)
