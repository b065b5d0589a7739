"""The node's cycle in two compiled phases around a plant step made outside them.

:func:`bevhil.node.kernel.node_cycle` runs the frame checks, the command monitor,
PlantControl, the built-in plant's step and the tx encoding in one nogil call. A plant
stepped from Python (an FMU through fmpy, :class:`bevhil.fmi.plant.FmuPlant`) cannot run
inside it, so :class:`ExternalPlantCycle` runs :func:`node_rx` (phases 1 and 2 of
``node_cycle``: the same helpers, the same tables and state arrays), the plant's own
``step()``, then :func:`node_tx` (phase 3's bookkeeping and phase 4). The built-in plant
through these phases gives exactly what ``node_cycle`` gives (tests/node/test_phases.py
holds the two side by side frame by frame).
"""

from __future__ import annotations

import math

from bevhil._jit import njit
from bevhil.node import kernel as kn
from bevhil.node.kernel import (
    FAULT, FL_ERR, FL_EXT, M_BUS, M_EVERY, M_FAULTS, M_FLAGS, M_ID, M_LEN, M_PHASE, M_ROLE,
    MS_SENT, N_ERRFRAMES, N_NONFINITE_STEPS, N_OTHER, N_RX, N_TX_CLAMPED, NX, OFF_GX, OFF_P,
    OFF_U, OFF_X, OFF_Y, P_MAX_CATCHUP, P_NGRADE, P_PERIOD, P_WHEEL, R_BUS, R_FLAGS, R_ID,
    R_LEN, R_MSG, R_REASON, ROLE_COMMAND, ROLE_CONTROL, ROLE_TX, RUNNING, S_BATT_LATCH,
    S_CMD_MODE, S_CMD_SPEED, S_CMD_TORQUE, S_DESIRED, S_ENGAGED, S_EVENTS, S_FAULT,
    S_LATE_MAX, S_LOST_T, S_MON, S_ODO, S_OVR_LATCH, S_PAUSED, S_RI, S_STATE, S_T,
    _faults_window, _forget_terrain, _on_command, _on_control, encode_message, fill_outputs,
    monitor_update,
)
from bevhil.node.quantities import ControlCommand
from bevhil.plant import indices as ix

__all__ = ["node_rx", "node_tx", "ExternalPlantCycle"]


@njit(nogil=True)
def node_rx(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring, vals, out,
            buf, init, rx_meta, rx_data, nrx, now, overran):
    """Phases 1 and 2 of :func:`~bevhil.node.kernel.node_cycle`: every received frame
    checked and applied, the monitor at *now*, the plant's inputs ``u`` in *buf* set."""
    if overran:
        s[S_OVR_LATCH] = 1.0
    for i in range(nrx):
        flags = rx_meta[i, R_FLAGS]
        rx_meta[i, R_MSG] = -1
        rx_meta[i, R_REASON] = -1
        if (flags & FL_ERR) != 0:
            n[N_ERRFRAMES] += 1
            continue
        fid = rx_meta[i, R_ID]
        bus = rx_meta[i, R_BUS]
        ext = (flags & FL_EXT) != 0
        m = -1
        for j in range(2):
            row_role = msg[j, M_ROLE]
            if (row_role == ROLE_COMMAND or row_role == ROLE_CONTROL) and msg[j, M_ID] == fid \
                    and msg[j, M_BUS] == bus and ((msg[j, M_FLAGS] & FL_EXT) != 0) == ext:
                m = j
                break
        if m < 0:
            n[N_OTHER] += 1
            continue
        rx_meta[i, R_MSG] = m
        if m == 0:
            rx_meta[i, R_REASON] = _on_command(msg, bind, bindf, enum, reserved, e2e_rows, s, par,
                                               n, flags, rx_meta[i, R_LEN], rx_data[i], vals, now)
        else:
            rx_meta[i, R_REASON] = _on_control(msg, bind, bindf, enum, reserved, e2e_rows, s, par,
                                               n, flags, rx_meta[i, R_LEN], rx_data[i], vals, now,
                                               buf, init)
    n[N_RX] += nrx
    monitor_update(s, par, now)
    u = OFF_U
    if s[S_FAULT] != 0.0:
        s[S_STATE] = FAULT
        buf[u + ix.U_MODE] = ix.MODE_OFF
        buf[u + ix.U_TORQUE] = 0.0
        buf[u + ix.U_SPEED] = 0.0
        s[S_DESIRED] = math.nan
    else:
        s[S_STATE] = s[S_MON]
        if s[S_MON] == RUNNING:
            if s[S_ENGAGED] == 0.0:
                s[S_ENGAGED] = 1.0
                if buf[OFF_P + ix.P_GRADE_BY_DIST] < 0.5:
                    ngrade = int(par[P_NGRADE])
                    for i in range(ngrade):
                        buf[OFF_GX + i] = init[NX + i] + s[S_T]
                    _forget_terrain(buf)
            mode = s[S_CMD_MODE]
            buf[u + ix.U_MODE] = ix.MODE_SPEED if mode == 2.0 else (
                ix.MODE_TORQUE if mode == 1.0 else ix.MODE_OFF)
            buf[u + ix.U_TORQUE] = s[S_CMD_TORQUE]
            buf[u + ix.U_SPEED] = s[S_CMD_SPEED]
            s[S_DESIRED] = s[S_CMD_SPEED] * par[P_WHEEL] if mode == 2.0 else math.nan
        else:
            buf[u + ix.U_MODE] = ix.MODE_OFF
            buf[u + ix.U_TORQUE] = 0.0
            buf[u + ix.U_SPEED] = 0.0
            s[S_DESIRED] = math.nan


@njit(nogil=True)
def node_tx(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring, vals, out,
            buf, init, k, skipped, late, stepped, pos0, tx_meta, tx_data):
    """After the plant stepped (*stepped*: it was not paused; *pos0*: the position before,
    m): the odometer and battery-limit latch, the lateness window, and the tx messages due
    on *k* or the deadlines dropped before it. Returns the frames written to ``tx_*``."""
    if stepped:
        s[S_ODO] += abs(buf[OFF_X + ix.X_POS] - pos0)
        if int(buf[OFF_Y + ix.Y_FLAGS]) & ix.FLAG_BATTERY_ANY:
            s[S_BATT_LATCH] = 1.0
    w = ring.shape[0]
    ri = int(s[S_RI])
    ring[ri] = late
    s[S_RI] = float((ri + 1) % w)
    ntx = 0
    filled = False
    for m in range(msg.shape[0]):
        if msg[m, M_ROLE] != ROLE_TX:
            continue
        every = msg[m, M_EVERY]
        ph = msg[m, M_PHASE]
        if (k - ph) // every == (k - skipped - 1 - ph) // every:
            continue
        if not filled:
            late_max = ring[0]
            for j in range(1, w):
                if ring[j] > late_max:
                    late_max = ring[j]
            s[S_LATE_MAX] = late_max
            fill_outputs(s, buf, ring, out)
            filled = True
        if msg[m, M_FAULTS] != 0:
            _faults_window(s, out)
        n[N_TX_CLAMPED] += encode_message(msg, bind, bindf, enum, muxv, e2e_rows, ms, m, out,
                                          tx_data[ntx])
        tx_meta[ntx, R_BUS] = msg[m, M_BUS]
        tx_meta[ntx, R_ID] = msg[m, M_ID]
        tx_meta[ntx, R_FLAGS] = msg[m, M_FLAGS]
        tx_meta[ntx, R_LEN] = msg[m, M_LEN]
        tx_meta[ntx, R_MSG] = m
        ms[m, MS_SENT] += 1
        ntx += 1
    return ntx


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
        node_rx(*args, node.rx_meta, node.rx_data, nrx, now, overran)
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
        return node_tx(*args, k, skipped, late, stepped, pos0, node.tx_meta, node.tx_data)

    def warm_up(self) -> None:
        """Compile (or load) both phases without changing any state."""
        node = self.node
        saved = [a.copy() for a in (node.s, node.n, node.ms, node.ring, self._buf)]
        node_rx(*self._args, node.rx_meta, node.rx_data, 0, 0.0, False)
        node_tx(*self._args, 0, 0, 0.0, False, 0.0, node.tx_meta, node.tx_data)
        for a, b in zip((node.s, node.n, node.ms, node.ring, self._buf), saved):
            a[...] = b
