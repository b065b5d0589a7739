"""``Plant``: the stateful wrapper the real-time loop and tools use around the njit kernels.

It sits above the kernels (:mod:`bevhil.plant`) and the integrator
(:mod:`bevhil.integrate`): the terrain table comes in (a :class:`Scenario`, default flat).
It owns the preallocated arrays (state, inputs, parameters, terrain table, scratch) so a
step from Python is one call into compiled code with no allocation.
"""

from __future__ import annotations

import math

import numpy as np

from bevhil.config import Config
from bevhil.integrate.rk4 import STEP_OK, packed_layout, plant_step_at
from bevhil.plant import indices as ix
from bevhil.plant.model import dynamics, forget_terrain, prepare
from bevhil.plant.params import build_params, initial_state, substeps_for
from bevhil.sim.scenarios import Scenario, get_scenario
from bevhil.units import RPM_PER_RAD_S


class Plant:
    """The powertrain plant at a fixed step ``step_s``.

    Commands go into :attr:`u` through :meth:`command`; after :meth:`step` the outputs
    (``ix.Y_*``) are in :attr:`y` and the state (``ix.X_*``) in :attr:`x`, SI units.
    """

    def __init__(self, cfg: Config, step_s: float, terrain: Scenario | None = None):
        self.cfg = cfg
        self.step_s = float(step_s)
        self.substeps = substeps_for(self.step_s, cfg)
        if terrain is None:
            terrain = get_scenario("hard")  # flat road; grade comes from overrides
        self.terrain = terrain
        self.p = build_params(cfg, grade_by_distance=terrain.grade_by_distance)
        # every array lives in one buffer so a step from Python passes a single array
        self._ngrade = int(len(terrain.grade_x))
        lay = packed_layout(self._ngrade)
        self.buf = np.zeros(lay["total"][0])
        # the step is called with the buffer's address (no array argument, no allocation);
        # self.buf keeps the memory alive
        self._nbuf = int(self.buf.shape[0])
        self._addr = int(self.buf.ctypes.data)

        def view(name):
            off, n = lay[name]
            return self.buf[off:off + n]

        self.x, self.u, p, self.c, self.y = (view(n) for n in ("x", "u", "p", "c", "y"))
        self.work = view("work").reshape(6, ix.NX)
        self.gx, self.gy = view("gx"), view("gy")
        p[:] = self.p
        self.p = p
        self.gx[:] = terrain.grade_x
        self.gy[:] = terrain.grade_rad
        self.x[:] = initial_state(cfg)
        self.u[ix.U_GRADE] = math.nan
        self.t = 0.0
        self.nonfinite_steps = 0
        self.refresh()

    # ---- commands ----
    def command(self, mode: float, torque_nm: float = 0.0, speed_rad_s: float = 0.0) -> None:
        """Set the motor command held over the next steps (``ix.MODE_*``)."""
        u = self.u
        u[ix.U_MODE] = mode
        u[ix.U_TORQUE] = torque_nm
        u[ix.U_SPEED] = speed_rad_s

    def set_grade_override(self, grade_rad: float | None) -> None:
        """Hold the road grade at ``grade_rad`` (None: back to the terrain table)."""
        self.u[ix.U_GRADE] = math.nan if grade_rad is None else float(grade_rad)

    def set_soc(self, soc: float) -> None:
        """Set the state of charge (fraction 0..1) and relax the RC circuits."""
        if not 0.0 <= soc <= 1.0:
            raise ValueError(f"soc: expected a fraction in [0, 1], but got {soc}")
        self.x[ix.X_SOC] = soc
        self.x[ix.X_VTS] = 0.0
        self.x[ix.X_VTL] = 0.0
        self.refresh()

    def start_terrain_clock(self) -> None:
        """Start a time-indexed terrain now: the table's t = 0 becomes the present plant
        time (the HIL loop calls this when the ECU first engages, so a drive cycle run by the
        ECU meets the hill when the offline run does). No effect on distance tables."""
        if self.p[ix.P_GRADE_BY_DIST] < 0.5:
            self.gx[:] = self.terrain.grade_x + self.t
            forget_terrain(self.c)

    def reset(self) -> None:
        """Back to the initial state at t = 0 (config's initial SOC, at rest)."""
        self.x[:] = initial_state(self.cfg)
        self.t = 0.0
        self.gx[:] = self.terrain.grade_x
        forget_terrain(self.c)
        self.refresh()

    # ---- stepping ----
    def step(self) -> bool:
        """Advance one step; returns False if the step was rolled back (non-finite state)."""
        status = plant_step_at(self.t, self.step_s, self.substeps, self._ngrade, self._nbuf,
                               self._addr)
        self.t += self.step_s
        if status != STEP_OK:
            self.nonfinite_steps += 1
            return False
        return True

    def refresh(self) -> None:
        """Recompute the outputs :attr:`y` at the current state without stepping."""

        prepare(self.t, self.x, self.u, self.p, self.gx, self.gy, self.c)
        dynamics(self.t, self.x, self.c, self.p, self.gx, self.gy, self.work[0], self.y,
                 True, False)

    def warm_up(self) -> None:
        """Compile (or load from the cache) every kernel the loop calls, before the loop."""
        saved = (self.x.copy(), self.u.copy(), self.t)
        self.step()
        self.refresh()
        self.x[:], self.u[:], self.t = saved
        self.refresh()

    # ---- convenient views (SI) ----
    @property
    def soc(self) -> float:
        return float(self.x[ix.X_SOC])

    @property
    def motor_speed_rpm(self) -> float:
        return float(self.y[ix.Y_OMEGA]) * RPM_PER_RAD_S

    @property
    def flags(self) -> int:
        return int(self.y[ix.Y_FLAGS])
