"""The node's cycle in two compiled phases around a plant step made outside them.

:func:`bevhil.node.kernel.node_cycle` runs the frame checks, the command monitor,
PlantControl, the built-in plant's step and the tx encoding in one nogil call. A plant
stepped from Python (an FMU through fmpy, :class:`bevhil.fmi.plant.FmuPlant`) cannot run
inside it, so :class:`ExternalPlantCycle` runs :func:`node_rx` (phases 1 and 2 of
``node_cycle``), the plant's own ``step()``, then :func:`node_tx` (phase 3's bookkeeping
and phase 4): the very kernels ``node_cycle`` is made of (bevhil.node.kernel). The built-in plant
through these phases gives exactly what ``node_cycle`` gives (tests/node/test_phases.py
holds the two side by side frame by frame).
"""

from __future__ import annotations

from bevhil.node import kernel as kn
from bevhil.node.kernel import (
    FAULT,
    N_NONFINITE_STEPS,
    OFF_X,
    P_MAX_CATCHUP,
    P_PERIOD,
    S_ENGAGED,
    S_EVENTS,
    S_FAULT,
    S_LOST_T,
    S_PAUSED,
    S_STATE,
    S_T,
    node_rx,
    node_tx,
)
from bevhil.node.quantities import ControlCommand
from bevhil.plant import indices as ix

__all__ = ["node_rx", "node_tx", "ExternalPlantCycle"]


class ExternalPlantCycle:
    """``node.cycle`` for a plant whose ``step()`` runs in Python (``plant.external``).

    Same arguments and result as :meth:`bevhil.node.node.PlantNode.cycle`. The plant steps
    once per cycle plus once per dropped deadline (at most ``max_catchup_steps``; the rest
    is ``sim_time_lost_s``), never while paused; a refused step (``step()`` False) is the
    node's Fault, as a non-finite built-in step is. A PlantControl Reset resets the plant
    (``plant.reset()``: fmi2Reset and a new initialisation for an FMU)."""

    def __init__(self, node):
        self.node = node
        self.plant = node.plant
        self._args = node._args
        self._s = node.s
        self._n = node.n
        self._buf = node.plant.buf
        par = node.par
        self._h = float(par[kn.P_STEP])
        self._max_catchup = int(par[P_MAX_CATCHUP])
        self._period = float(par[P_PERIOD])
        self._engage = getattr(self.plant, "engage", None)  # the built-in plant has none
        self._engaged = False
        self._i_reset = kn.N_ACTION0 + int(ControlCommand.RESET)
        self._i_soc = kn.N_ACTION0 + int(ControlCommand.SET_SOC)
        self._resets = int(node.n[self._i_reset])
        self._socs = int(node.n[self._i_soc])

    def __call__(self, nrx: int, now: float, k: int, skipped: int, late: float,
                 overran: bool) -> int:
        node = self.node
        s = self._s
        args = self._args
        node_rx(*args, node.rx_meta, node.rx_data, nrx, now, k, overran)
        plant = self.plant
        nn = self._n
        if nn[self._i_reset] != self._resets:  # Reset: the node set t = 0 and its own state
            self._resets = int(nn[self._i_reset])
            plant.reset()
            self._engaged = False
        if nn[self._i_soc] != self._socs:  # SetSOC: an external plant's SOC is its own
            self._socs = int(nn[self._i_soc])
            plant.refresh()  # its outputs back in the buffer
        if s[S_ENGAGED] != 0.0 and not self._engaged:
            self._engaged = True
            if self._engage is not None:
                self._engage()
        stepped = s[S_PAUSED] == 0.0
        pos0 = self._buf[OFF_X + ix.X_POS]
        if stepped:
            steps = skipped
            if steps > self._max_catchup:
                s[S_LOST_T] += (steps - self._max_catchup) * self._period
                steps = self._max_catchup
            h = self._h
            for _ in range(steps + 1):
                plant.t = s[S_T]
                ok = plant.step()
                s[S_T] += h
                if not ok:
                    self._n[N_NONFINITE_STEPS] += 1
                    if s[S_FAULT] == 0.0:
                        s[S_EVENTS] = float(int(s[S_EVENTS]) | kn.EV_NONFINITE)
                    s[S_FAULT] = 1.0
                    s[S_STATE] = FAULT
                    break
        plant.t = s[S_T]
        ntx: int = node_tx(*args, k, skipped, late, stepped, pos0, node.tx_meta, node.tx_data)
        return ntx

    def warm_up(self) -> None:
        """Compile (or load) both phases without changing any state."""
        node = self.node
        arrays = (node.s, node.n, node.ms, node.ring, self._buf, node.flt, node.dq_meta)
        saved = [a.copy() for a in arrays]
        node_rx(*self._args, node.rx_meta, node.rx_data, 0, 0.0, 0, False)
        node_tx(*self._args, 0, 0, 0.0, False, 0.0, node.tx_meta, node.tx_data)
        for a, b in zip(arrays, saved):
            a[...] = b
