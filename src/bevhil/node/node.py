"""``PlantNode``: the tables, the state arrays and the plant, around the compiled cycle.

The node owns every array :func:`bevhil.node.kernel.node_cycle` reads and writes, so a
cycle from Python is one call with preallocated arguments. It knows nothing of buses or
clocks: the shell (:class:`bevhil.rt.loop.HilLoop`) fills :attr:`rx_meta` /
:attr:`rx_data`, calls :meth:`cycle`, and sends what :attr:`tx_meta` / :attr:`tx_data`
hold. Readable views: :attr:`counts` (command frames by reason), :attr:`faults`,
:attr:`state`, :attr:`control_counts`.
"""

from __future__ import annotations

import numpy as np

from bevhil.config import Config
from bevhil.node import fault_kernels as fk
from bevhil.node import kernel as kn
from bevhil.node import quantities as q
from bevhil.node.tables import MAX_DATA, NodeTables
from bevhil.plant import indices as ix
from bevhil.sim.plant import Plant
from bevhil.units import RAD_S_PER_RPM

__all__ = ["PlantNode", "MAX_RX", "MAX_TX"]

#: Frames one cycle takes in at most (loop.max_rx_per_cycle is capped here).
MAX_RX = 4096
#: Frames one cycle sends at most.
MAX_TX = 256


class PlantNode:
    """The plant node of *tables* for *plant* under *cfg* (limits, timeout, PlantControl)."""

    def __init__(self, tables: NodeTables, plant: Plant, cfg: Config, *, max_rx: int = 64,
                 max_catchup_steps: int = 100, status_window_cycles: int = 100):
        self.tables = tables
        self.plant = plant
        self.max_rx = int(min(max_rx, MAX_RX))
        lp = cfg.loop
        cmd = tables.mapping.command
        par = np.zeros(kn.NPARAM)
        par[kn.P_TIMEOUT] = cmd.timeout_s if cmd.timeout_s is not None else lp.command_timeout_s
        par[kn.P_RECOVER] = lp.recover_count
        par[kn.P_TLIM] = lp.command_torque_limit_nm
        par[kn.P_SLIM] = lp.command_speed_limit_rpm * RAD_S_PER_RPM
        par[kn.P_CTRL_ON] = 1.0 if cfg.control.plant_control_enabled else 0.0
        par[kn.P_SOC_MIN] = cfg.battery.soc_min
        par[kn.P_SOC_MAX] = cfg.battery.soc_max
        par[kn.P_WHEEL] = plant.p[ix.P_RADIUS] / plant.p[ix.P_GEAR]
        par[kn.P_STEP] = plant.step_s
        par[kn.P_NSUB] = plant.substeps
        par[kn.P_NGRADE] = plant._ngrade
        par[kn.P_MAX_CATCHUP] = max_catchup_steps
        par[kn.P_PERIOD] = tables.period_s
        self.par = par
        self.s = np.zeros(kn.NS)
        self.s[kn.S_STATE] = kn.INIT
        self.s[kn.S_MON] = kn.READY
        self.s[kn.S_REF] = -1.0
        self.s[kn.S_T] = plant.t
        self.n = np.zeros(kn.NN, dtype=np.int64)
        self.ms = np.zeros((tables.n_messages, kn.MSC), dtype=np.int64)
        self.ring = np.zeros(max(1, int(status_window_cycles)))
        self.vals = np.zeros(kn.NIN)
        self.out = np.zeros(len(q.OUTPUTS))
        ngrade = plant._ngrade
        self.init = np.zeros(ix.NX + ngrade)
        self.init[: ix.NX] = plant.x
        self.init[ix.NX:] = plant.terrain.grade_x
        self.rx_meta = np.zeros((MAX_RX, kn.RC), dtype=np.int64)
        self.rx_data = np.zeros((MAX_RX, MAX_DATA), dtype=np.uint8)
        self.tx_meta = np.zeros((MAX_TX, kn.RC), dtype=np.int64)
        self.tx_data = np.zeros((MAX_TX, MAX_DATA), dtype=np.uint8)
        self._scratch = np.zeros_like(plant.buf)
        #: the fault table and the delay line (bevhil.node.fault_kernels; bevhil.faults
        #: fills the table)
        self.flt = fk.new_table()
        self.dq_meta, self.dq_data = fk.new_delay_line()
        t = tables
        # the kernel's fixed arguments, in its order (one tuple: a cycle unpacks it once)
        self._args = (t.msg, t.bind, t.bindf, t.enum, t.muxv, t.reserved, t.e2e, par, self.s,
                      self.n, self.ms, self.ring, self.vals, self.out, plant.buf, self.init,
                      self.flt, self.dq_meta, self.dq_data)

    # ---- the cycle ----
    def cycle(self, nrx: int, now: float, k: int, skipped: int, late: float, overran: bool) -> int:
        """Run one cycle over the first *nrx* received frames; returns the frames to send."""
        ntx: int = kn.node_cycle(*self._args, self.rx_meta, self.rx_data, nrx, now, k, skipped,
                            late, overran, self.tx_meta, self.tx_data)
        self.plant.t = self.s[kn.S_T]
        return ntx

    def warm_caches(self) -> None:
        """A dry plant step on a scratch copy (:func:`bevhil.node.kernel.warm`): the
        cycle's code and data in the caches before a deadline. Changes no state."""
        kn.warm(self.s, self.par, self.plant.buf, self._scratch)

    def reset_monitor(self, now: float) -> None:
        kn.monitor_reset(self.s, self.par, now)

    def tx_failed(self, m: int) -> None:
        kn.tx_failed(self.s, self.tables.msg, m)

    def warm_up(self) -> None:
        """Compile the cycle (or load it from the cache) without changing any state."""
        arrays = (self.s, self.n, self.ms, self.ring, self.plant.buf, self.flt, self.dq_meta,
                  self.dq_data)
        saved = [a.copy() for a in arrays]
        t = self.plant.t
        self.cycle(0, 0.0, 0, 0, 0.0, False)
        for a, b in zip(arrays, saved):
            a[...] = b
        self.plant.t = t
        # the calls the loop makes once at its start or rarely: loaded now, not on a deadline
        scratch = self.s.copy()
        kn.monitor_reset(scratch, self.par, 0.0)
        kn.tx_failed(scratch, self.tables.msg, 0)
        self.warm_caches()

    def take_events(self) -> int:
        ev = int(self.s[kn.S_EVENTS])
        self.s[kn.S_EVENTS] = 0.0
        return ev

    # ---- views ----
    @property
    def state(self) -> int:
        return int(self.s[kn.S_STATE])

    @property
    def monitor_state(self) -> int:
        return int(self.s[kn.S_MON])

    @property
    def faults(self) -> int:
        """Latched | active command fault flags (not cleared)."""
        return int(self.s[kn.S_LATCHED]) | int(self.s[kn.S_ACTIVE])

    @property
    def counts(self) -> dict[str, int]:
        """Command frames by reason name."""
        return {name: int(self.n[kn.N_REASON0 + i]) for i, name in enumerate(kn.REASON_NAMES)}

    @property
    def control_reasons(self) -> dict[str, int]:
        return {name: int(self.n[kn.N_CTRL_REASON0 + i]) for i, name in enumerate(kn.REASON_NAMES)}

    @property
    def control_counts(self) -> dict[str, int]:
        out = {a.upper(): int(self.n[kn.N_ACTION0 + i]) for i, a in enumerate(q.CONTROL_ACTIONS)}
        out["UNKNOWN"] = int(self.n[kn.N_ACTION0 + len(q.CONTROL_ACTIONS)])
        return out

    @property
    def last_counter(self) -> int:
        return int(self.s[kn.S_CMD_COUNTER])

    @property
    def desired_speed(self) -> float:
        return float(self.s[kn.S_DESIRED])

    @property
    def late_window_max(self) -> float:
        return float(self.ring.max())

    @property
    def paused(self) -> bool:
        return bool(self.s[kn.S_PAUSED] != 0.0)

    @property
    def fault(self) -> bool:
        return bool(self.s[kn.S_FAULT] != 0.0)
