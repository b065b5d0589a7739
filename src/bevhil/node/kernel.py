"""The plant node's cycle as one compiled function over tables and state arrays.

:func:`node_cycle` takes the frames received since the last cycle as fixed arrays (bus,
id, flags, length, data), the cycle's deadline index and times, and returns the frames to
send (same record layout) after validating every received frame, running the command
monitor, applying PlantControl, stepping the plant and encoding the tx messages due on
this cycle. The Python shell (:mod:`bevhil.rt.loop`) only moves frames between the bus and
these arrays, feeds the recorder and talks to systemd. Everything is ``@njit(nogil=True)``
on flat arrays; nothing allocates.

Rules (docs/can-interface.md has the user's view):

* received frame checks, in this order, the first failing one is the reason (counted):
  error frame (``rx_error_frames``), not a mapped message: other id, 11/29-bit mismatch
  (``rx_other``); RTR or an FD frame on a classic message or the reverse (WRONG_FORMAT);
  length (WRONG_LENGTH); checksum (BAD_CHECKSUM); reserved bits set (RESERVED_BITS);
  counter (COUNTER_REPEAT / COUNTER_JUMP, against the reference, which every frame that
  passed the checksum becomes); SNA, a value outside the DBC range or the configured
  limits, a raw value outside the value table (OUT_OF_RANGE);
* the command monitor (:func:`monitor_update`, :func:`monitor_reset`: Ready / Running / SafeState, timeout,
  ``recover_count`` consecutive valid frames to leave SafeState or after a Reset);
* PlantControl, when enabled: the same frame checks (counted in ``control_rejected`` and
  by reason), a grade outside the signal's DBC range or a SOC outside
  ``[soc_min, soc_max]`` is rejected; Reset returns the plant to its initial state, drops
  the grade override and Pause, and needs ``recover_count`` valid commands before Running.
"""

from __future__ import annotations

import math

import numpy as np

from bevhil._jit import njit
from bevhil.integrate.rk4 import STEP_OK, packed_layout, plant_step_packed
from bevhil.node import e2e
from bevhil.node import fault_kernels as fk
from bevhil.node import quantities as q
from bevhil.node.bits import from_signed, get_raw, set_raw, to_signed
from bevhil.node.tables import (
    B_BE,
    B_CONV,
    B_ENUM0,
    B_HASSNA,
    B_KIND,
    B_LEN,
    B_MUX,
    B_NENUM,
    B_QTY,
    B_RAWMAX,
    B_RAWMIN,
    B_SIGNED,
    B_SNA,
    B_START,
    F_ADD,
    F_CONST,
    F_FACTOR,
    F_MAX,
    F_MIN,
    F_OFFSET,
    F_SCALE,
    FL_ERR,
    FL_EXT,
    FL_FD,
    FL_RTR,
    K_CONST,
    K_MUX,
    K_QTY,
    M_B0,
    M_BUS,
    M_CTRB,
    M_CTRMOD,
    M_E2E,
    M_EVERY,
    M_FAULTS,
    M_FLAGS,
    M_ID,
    M_LEN,
    M_MAXDELTA,
    M_MUX0,
    M_MUXB,
    M_NB,
    M_NMUX,
    M_PHASE,
    M_RES,
    M_ROLE,
    ROLE_COMMAND,
    ROLE_CONTROL,
    ROLE_TX,
)
from bevhil.plant import indices as ix
from bevhil.plant.model import C_G_HI, C_G_LO, dynamics, prepare

# ---- frame records (rx and tx): int64 columns of `meta`, bytes in `data` ----
R_BUS, R_ID, R_FLAGS, R_LEN, R_MSG, R_REASON = range(6)
RC = 6
#: R_REASON of a received frame a fault hid (RX_IGNORE); -1: not a mapped message
IGNORED = -2

# ---- reasons (stable values: the names are those of meta.json and the reports) ----
OK, WRONG_LENGTH, BAD_CHECKSUM, COUNTER_REPEAT, COUNTER_JUMP, OUT_OF_RANGE = range(6)
NON_FINITE, WRONG_ID, WRONG_FORMAT, RESERVED_BITS = range(6, 10)
NREASON = 10
REASON_NAMES = ("OK", "WRONG_LENGTH", "BAD_CHECKSUM", "COUNTER_REPEAT", "COUNTER_JUMP",
                "OUT_OF_RANGE", "NON_FINITE", "WRONG_ID", "WRONG_FORMAT", "RESERVED_BITS")

# ---- fault flags (PlantStatus bits, bevhil.node.quantities.Fault) ----
F_TIMEOUT, F_CHECKSUM, F_COUNTER, F_OOR = (int(q.Fault[n]) for n in (
    "COMMAND_TIMEOUT", "CHECKSUM_ERROR", "COUNTER_ERROR", "OUT_OF_RANGE"))
_FAULT_OF = (0, F_CHECKSUM, F_CHECKSUM, F_COUNTER, F_COUNTER, F_OOR, F_OOR, 0, F_CHECKSUM, F_OOR)

# ---- plant / monitor states (bevhil.node.quantities.PlantState) ----
INIT, READY, RUNNING, SAFE_STATE, FAULT = (int(v) for v in q.PlantState)

# ---- node state vector s (float64) ----
(S_STATE, S_MON, S_DEADLINE, S_ARMED, S_STREAK, S_NEED, S_REF, S_LATCHED, S_ACTIVE,
 S_HASCMD, S_CMD_MODE, S_CMD_TORQUE, S_CMD_SPEED, S_CMD_ENABLE, S_CMD_COUNTER, S_FAULT,
 S_PAUSED, S_ENGAGED, S_ODO, S_OVR_LATCH, S_BATT_LATCH, S_CARRY_F, S_CARRY_OV, S_CARRY_BL,
 S_SENT_F, S_SENT_OV, S_SENT_BL, S_T, S_RI, S_DESIRED, S_EVENTS, S_LAST_ACTION,
 S_LOST_T, S_LATE_MAX, S_NFACT, S_NDQ) = range(36)
NS = 36
# ---- node parameters (float64, fixed for a run) ----
(P_TIMEOUT, P_RECOVER, P_TLIM, P_SLIM, P_CTRL_ON, P_SOC_MIN, P_SOC_MAX, P_WHEEL, P_STEP,
 P_NSUB, P_NGRADE, P_MAX_CATCHUP, P_PERIOD, P_NX0) = range(14)
NPARAM = 14
# ---- events for the shell to log (bits of s[S_EVENTS], cleared by the shell) ----
EV_TIMEOUT = 1  # entered SafeState on the command timeout
EV_TIMEOUT_IDLE = 2  # ... before any command had arrived (the plant's idle state)
EV_RECOVERED = 4
EV_NONFINITE = 8  # a plant step was rolled back: Fault
EV_CONTROL = 16  # a PlantControl action was applied (s[S_LAST_ACTION])
EV_FAULT = 32  # a fault started or ended (the fault table's FT_EV_ON / FT_EV_OFF)
# ---- counters (int64 array n) ----
N_RX, N_OTHER, N_ERRFRAMES, N_CTRL_REJECTED, N_TX_CLAMPED, N_NONFINITE_STEPS = range(6)
N_REASON0 = 6  # NREASON reason counts of the command message
N_CTRL_REASON0 = N_REASON0 + NREASON  # NREASON reason counts of the control message
N_ACTION0 = N_CTRL_REASON0 + NREASON  # applied PlantControl actions, then UNKNOWN
N_FX0 = N_ACTION0 + len(q.CONTROL_ACTIONS) + 1  # what faults did (bevhil.node.fault_kernels)
N_FX_DROPPED, N_FX_DELAYED, N_FX_DELAY_FULL, N_FX_DUPLICATED, N_FX_RX_IGNORED, N_FX_TX_FULL = (
    N_FX0 + i for i in range(6))
NN = N_FX0 + 6
# ---- per-message state (int64 ms[m, :]) ----
MS_COUNTER, MS_MUX, MS_SENT = range(3)
MSC = 3

_TIME_EPS = 1e-9
_O = {name: i for i, name in enumerate(q.OUTPUTS)}
O_PACK_V, O_PACK_I, O_PACK_P, O_SOC, O_VCELL, O_VOC = (_O[n] for n in (
    "pack_voltage", "pack_current", "pack_power", "soc", "cell_voltage", "open_circuit_voltage"))
O_IDIS, O_ICHG, O_OMEGA, O_TORQUE, O_MOTOR_I, O_MOTOR_V = (_O[n] for n in (
    "max_discharge_current", "max_charge_current", "motor_speed", "motor_torque", "motor_current",
    "motor_voltage"))
O_SPEED, O_POS, O_ODO, O_ELEV, O_GRADE, O_BRAKE, O_SIMT, O_LATE = (_O[n] for n in (
    "vehicle_speed", "position", "odometer", "elevation", "grade", "brake_force", "sim_time",
    "lateness_max"))
O_STATE, O_F_TIMEOUT, O_F_CHECKSUM, O_F_COUNTER, O_F_OOR, O_F_OVR, O_F_BATT, O_FAULTS, O_ECHO = (
    _O[n] for n in ("plant_state", "command_timeout", "checksum_error", "counter_error",
                    "out_of_range", "overrun", "battery_limit", "faults", "command_counter_echo"))
_I = {name: i for i, name in enumerate(q.INPUTS)}
I_TORQUE, I_SPEED, I_MODE, I_ENABLE, I_CTRL, I_GRADE, I_SOC = (_I[n] for n in q.INPUTS)
NIN = len(q.INPUTS)
A_NOOP, A_SET_GRADE, A_RELEASE_GRADE, A_SET_SOC, A_RESET, A_PAUSE, A_RESUME = (
    int(v) for v in q.ControlCommand)

_LAY = packed_layout(0)
OFF_X, OFF_U, OFF_P, OFF_C, OFF_WORK, OFF_Y, OFF_GX = (_LAY[n][0] for n in ("x", "u", "p", "c", "work", "y", "gx"))
NX, NU, NY = ix.NX, ix.NU, ix.NY


# ---------------------------------------------------------------- signals


@njit(inline="always")
def _decode(bind, bindf, enum, b, data):
    """Physical SI value of binding *b* in *data*; NaN when invalid (SNA, out of range)."""
    raw = get_raw(data, bind[b, B_START], bind[b, B_LEN], bind[b, B_BE] != 0)
    if bind[b, B_HASSNA] != 0 and np.int64(raw) == bind[b, B_SNA]:
        return math.nan
    if bind[b, B_SIGNED] != 0:
        v = to_signed(raw, bind[b, B_LEN])
        if bind[b, B_HASSNA] != 0 and v == bind[b, B_SNA]:
            return math.nan
        rv = float(v)
    else:
        rv = float(raw)
    n = bind[b, B_NENUM]
    if n > 0:
        e0 = bind[b, B_ENUM0]
        for j in range(n):
            if float(enum[e0 + j, 1]) == rv:
                return float(enum[e0 + j, 0])
        return math.nan
    phys = rv * bindf[b, F_SCALE] + bindf[b, F_OFFSET]
    tol = 1e-9 * max(1.0, abs(bindf[b, F_MAX]) + abs(bindf[b, F_MIN]))
    if phys < bindf[b, F_MIN] - tol or phys > bindf[b, F_MAX] + tol:
        return math.nan
    return _from_phys(bind, bindf, b, phys)


@njit(inline="always")
def _encode(bind, bindf, enum, b, data, si):
    """Write SI value *si* into binding *b* of *data*; returns 1 when it was clamped."""
    clamped = 0
    n = bind[b, B_NENUM]
    if n > 0:
        e0 = bind[b, B_ENUM0]
        raw_i = enum[e0, 1]
        for j in range(n):
            if float(enum[e0 + j, 0]) == si:
                raw_i = enum[e0 + j, 1]
                break
    else:
        phys = bindf[b, F_CONST] if bind[b, B_KIND] == K_CONST else _to_phys(bind, bindf, b, si)
        if not math.isfinite(phys):
            if bind[b, B_HASSNA] != 0:
                sna = bind[b, B_SNA]
                set_raw(data, bind[b, B_START], bind[b, B_LEN], bind[b, B_BE] != 0,
                        np.uint64(sna) if sna >= 0 else from_signed(sna, bind[b, B_LEN]))
                return 1
            clamped = 1
            if math.isnan(phys):
                phys = min(max(0.0, bindf[b, F_MIN]), bindf[b, F_MAX])
        lo, hi = bindf[b, F_MIN], bindf[b, F_MAX]
        if phys < lo:
            phys, clamped = lo, 1
        elif phys > hi:
            phys, clamped = hi, 1
        r = np.rint((phys - bindf[b, F_OFFSET]) / bindf[b, F_SCALE])
        if r < float(bind[b, B_RAWMIN]):
            r = float(bind[b, B_RAWMIN])
        elif r > float(bind[b, B_RAWMAX]):
            r = float(bind[b, B_RAWMAX])
        raw_i = np.int64(r)
    if bind[b, B_SIGNED] != 0:
        set_raw(data, bind[b, B_START], bind[b, B_LEN], bind[b, B_BE] != 0, from_signed(raw_i, bind[b, B_LEN]))
    else:
        set_raw(data, bind[b, B_START], bind[b, B_LEN], bind[b, B_BE] != 0, np.uint64(raw_i))
    return clamped


@njit
def encode_message(msg, bind, bindf, enum, muxv, e2e_rows, ms, m, out, data):
    """Encode tx message *m* from the outputs *out* into *data* (its counter advances).

    Returns the number of clamped signals."""
    n = msg[m, M_LEN]
    for i in range(n):
        data[i] = 0
    mux = -1
    nmux = msg[m, M_NMUX]
    if nmux > 0:
        cur = ms[m, MS_MUX]
        mux = muxv[msg[m, M_MUX0] + cur]
        ms[m, MS_MUX] = (cur + 1) % nmux
    clamped = 0
    b0 = msg[m, M_B0]
    for b in range(b0, b0 + msg[m, M_NB]):
        kind = bind[b, B_KIND]
        bm = bind[b, B_MUX]
        if bm >= 0 and bm != mux:
            continue
        if kind == K_MUX:
            set_raw(data, bind[b, B_START], bind[b, B_LEN], bind[b, B_BE] != 0, np.uint64(mux))
        elif kind == K_QTY:
            clamped += _encode(bind, bindf, enum, b, data, out[bind[b, B_QTY]])
        elif kind == K_CONST:
            clamped += _encode(bind, bindf, enum, b, data, 0.0)
    counter = ms[m, MS_COUNTER]
    cb = msg[m, M_CTRB]
    r = msg[m, M_E2E]
    if r >= 0:
        e2e.protect(e2e_rows[r], data, n, msg[m, M_ID], counter)
    elif cb >= 0:
        set_raw(data, bind[cb, B_START], bind[cb, B_LEN], bind[cb, B_BE] != 0, np.uint64(counter))
    if cb >= 0:
        ms[m, MS_COUNTER] = (counter + 1) % msg[m, M_CTRMOD]
    return clamped


@njit
def check_frame(msg, bind, bindf, enum, reserved, e2e_rows, m, flags, length, data, vals, ref):
    """Reason code for a received frame of message *m*; decoded SI inputs go to *vals*.

    *ref* is the counter reference (-1: none); returns (reason, counter). The counter
    (-1 without one) is returned once the checksum passed, whatever the later checks say.
    """
    want_fd = (msg[m, M_FLAGS] & FL_FD) != 0
    if (flags & FL_RTR) != 0 or ((flags & FL_FD) != 0) != want_fd:
        return WRONG_FORMAT, -1
    n = msg[m, M_LEN]
    if length != n:
        return WRONG_LENGTH, -1
    r = msg[m, M_E2E]
    if r >= 0 and e2e.verify(e2e_rows[r], data, n, msg[m, M_ID]) != 0:
        return BAD_CHECKSUM, -1
    counter = np.int64(-1)
    cb = msg[m, M_CTRB]
    if cb >= 0:
        counter = np.int64(get_raw(data, bind[cb, B_START], bind[cb, B_LEN], bind[cb, B_BE] != 0))
    res0 = msg[m, M_RES]
    for i in range(n):
        if (data[i] & reserved[res0 + i]) != 0:
            return RESERVED_BITS, counter
    if cb >= 0 and ref >= 0:
        delta = (counter - ref) % msg[m, M_CTRMOD]
        if delta == 0:
            return COUNTER_REPEAT, counter
        if delta > msg[m, M_MAXDELTA]:
            return COUNTER_JUMP, counter
    mux = np.int64(-1)
    mb = msg[m, M_MUXB]
    if mb >= 0:
        mux = np.int64(get_raw(data, bind[mb, B_START], bind[mb, B_LEN], bind[mb, B_BE] != 0))
    b0 = msg[m, M_B0]
    for b in range(b0, b0 + msg[m, M_NB]):
        kind = bind[b, B_KIND]
        if kind == K_QTY:
            bm = bind[b, B_MUX]
            if bm >= 0 and bm != mux:
                continue
            v = _decode(bind, bindf, enum, b, data)
            if math.isnan(v):
                return OUT_OF_RANGE, counter
            vals[bind[b, B_QTY]] = v
        elif kind == K_CONST and bind[b, B_QTY] >= 0:
            vals[bind[b, B_QTY]] = bindf[b, F_CONST]
    return OK, counter


# ---------------------------------------------------------------- the monitor


@njit(inline="always")
def _arm(s, par, now):
    s[S_ARMED] = 1.0
    s[S_DEADLINE] = now + par[P_TIMEOUT] - _TIME_EPS


@njit
def monitor_update(s, par, now):
    """The command timeout at *now* (once per cycle, and before each frame)."""
    if s[S_ARMED] == 0.0:
        _arm(s, par, now)
    elif now >= s[S_DEADLINE]:
        if s[S_MON] != SAFE_STATE:
            s[S_MON] = SAFE_STATE
            s[S_LATCHED] = float(int(s[S_LATCHED]) | F_TIMEOUT)
            s[S_ACTIVE] = float(int(s[S_ACTIVE]) | F_TIMEOUT)
            s[S_STREAK] = 0.0
            s[S_NEED] = par[P_RECOVER]
            s[S_REF] = -1.0
            s[S_EVENTS] = float(int(s[S_EVENTS]) | (EV_TIMEOUT if s[S_HASCMD] != 0.0 else EV_TIMEOUT_IDLE))
        else:  # recovery frames too far apart: start over, counter reference too
            s[S_STREAK] = 0.0
            s[S_REF] = -1.0


@njit
def monitor_reset(s, par, now):
    """Back to Ready, no command, faults and counter reference dropped, timer armed."""
    s[S_MON] = READY
    s[S_HASCMD] = 0.0
    s[S_CMD_MODE] = 0.0
    s[S_CMD_TORQUE] = 0.0
    s[S_CMD_SPEED] = 0.0
    s[S_CMD_ENABLE] = 0.0
    s[S_CMD_COUNTER] = 0.0
    s[S_REF] = -1.0
    s[S_STREAK] = 0.0
    s[S_NEED] = 0.0
    s[S_LATCHED] = 0.0
    s[S_ACTIVE] = 0.0
    _arm(s, par, now)


@njit
def _on_command(tb_msg, bind, bindf, enum, reserved, e2e_rows, s, par, n, flags, length, data, vals, now):
    monitor_update(s, par, now)
    for i in range(NIN):
        vals[i] = math.nan
    reason, counter = check_frame(tb_msg, bind, bindf, enum, reserved, e2e_rows, 0, flags, length,
                                  data, vals, np.int64(s[S_REF]))
    if counter >= 0 and reason != WRONG_FORMAT and reason != WRONG_LENGTH and reason != BAD_CHECKSUM:
        s[S_REF] = float(counter)
    if reason == OK:
        tq = vals[I_TORQUE] if not math.isnan(vals[I_TORQUE]) else 0.0
        sp = vals[I_SPEED] if not math.isnan(vals[I_SPEED]) else 0.0
        mode = vals[I_MODE] if not math.isnan(vals[I_MODE]) else 1.0
        en = vals[I_ENABLE] if not math.isnan(vals[I_ENABLE]) else 1.0
        if abs(tq) > par[P_TLIM] or abs(sp) > par[P_SLIM]:
            reason = OUT_OF_RANGE
    n[N_REASON0 + reason] += 1
    if reason != OK:
        s[S_LATCHED] = float(int(s[S_LATCHED]) | _FAULT_OF[reason])
        s[S_STREAK] = 0.0
        return reason
    s[S_HASCMD] = 1.0
    s[S_CMD_MODE] = mode
    s[S_CMD_TORQUE] = tq
    s[S_CMD_SPEED] = sp
    s[S_CMD_ENABLE] = en
    s[S_CMD_COUNTER] = float(max(counter, 0))
    _arm(s, par, now)
    active = en != 0.0 and mode != 0.0
    if s[S_NEED] > 0.0:
        s[S_STREAK] += 1.0
        if s[S_STREAK] < s[S_NEED]:
            return reason
        if s[S_MON] == SAFE_STATE:
            s[S_ACTIVE] = float(int(s[S_ACTIVE]) & ~F_TIMEOUT)
            s[S_EVENTS] = float(int(s[S_EVENTS]) | EV_RECOVERED)
        s[S_STREAK] = 0.0
        s[S_NEED] = 0.0
    s[S_MON] = RUNNING if active else READY
    return reason


# ---------------------------------------------------------------- PlantControl


@njit(inline="always")
def _forget_terrain(buf):
    """:func:`bevhil.plant.model.forget_terrain` on the packed buffer."""
    buf[OFF_C + C_G_LO] = 0.0
    buf[OFF_C + C_G_HI] = 0.0


@njit
def _refresh(t, buf, ngrade):
    x = buf[OFF_X:OFF_X + NX]
    u = buf[OFF_U:OFF_U + NU]
    p = buf[OFF_P:OFF_P + ix.NP]
    c = buf[OFF_C:OFF_C + (OFF_WORK - OFF_C)]
    work0 = buf[OFF_WORK:OFF_WORK + NX]
    y = buf[OFF_Y:OFF_Y + NY]
    gx = buf[OFF_GX:OFF_GX + ngrade]
    gy = buf[OFF_GX + ngrade:OFF_GX + 2 * ngrade]
    prepare(t, x, u, p, gx, gy, c)
    dynamics(t, x, c, p, gx, gy, work0, y, True, False)


@njit
def _decode_qty(tb_msg, bind, bindf, enum, m, qty, data):
    """The SI value of quantity *qty* in a frame of message *m* (NaN: invalid or unbound)."""
    b0 = tb_msg[m, M_B0]
    for b in range(b0, b0 + tb_msg[m, M_NB]):
        if bind[b, B_KIND] == K_QTY and bind[b, B_QTY] == qty:
            return _decode(bind, bindf, enum, b, data)
    return math.nan


@njit
def _on_control(tb_msg, bind, bindf, enum, reserved, e2e_rows, s, par, n, flags, length, data,
                vals, now, buf, init):
    """Apply one PlantControl frame; returns its reason."""
    if par[P_CTRL_ON] == 0.0:
        n[N_CTRL_REJECTED] += 1
        return WRONG_ID
    for i in range(NIN):
        vals[i] = math.nan
    reason, _ = check_frame(tb_msg, bind, bindf, enum, reserved, e2e_rows, 1, flags, length, data, vals, -1)
    action = -1
    if reason == OK:
        a = vals[I_CTRL]
        action = int(a) if not math.isnan(a) else -1
        if action == A_SET_GRADE and math.isnan(vals[I_GRADE]):
            reason = OUT_OF_RANGE
        if action == A_SET_SOC and not (par[P_SOC_MIN] <= vals[I_SOC] <= par[P_SOC_MAX]):
            reason = OUT_OF_RANGE
    n[N_CTRL_REASON0 + reason] += 1
    if reason != OK:
        n[N_CTRL_REJECTED] += 1
        if reason == OUT_OF_RANGE and math.isnan(_decode_qty(tb_msg, bind, bindf, enum, 1, I_CTRL, data)):
            n[N_ACTION0 + len(q.CONTROL_ACTIONS)] += 1  # UNKNOWN: not in the value table
        return reason
    ngrade = int(par[P_NGRADE])
    if action == A_SET_GRADE:
        buf[OFF_U + ix.U_GRADE] = vals[I_GRADE]
    elif action == A_RELEASE_GRADE:
        buf[OFF_U + ix.U_GRADE] = math.nan
    elif action == A_SET_SOC:
        buf[OFF_X + ix.X_SOC] = vals[I_SOC]
        buf[OFF_X + ix.X_VTS] = 0.0
        buf[OFF_X + ix.X_VTL] = 0.0
        _refresh(s[S_T], buf, ngrade)
    elif action == A_RESET:
        for i in range(NX):
            buf[OFF_X + i] = init[i]
        for i in range(ngrade):
            buf[OFF_GX + i] = init[NX + i]
        buf[OFF_U + ix.U_GRADE] = math.nan
        _forget_terrain(buf)
        s[S_T] = 0.0
        s[S_ENGAGED] = 0.0
        s[S_ODO] = 0.0
        s[S_FAULT] = 0.0
        s[S_PAUSED] = 0.0
        monitor_reset(s, par, now)
        s[S_NEED] = par[P_RECOVER]
        _refresh(0.0, buf, ngrade)
    elif action == A_PAUSE:
        s[S_PAUSED] = 1.0
    elif action == A_RESUME:
        s[S_PAUSED] = 0.0
    n[N_ACTION0 + action] += 1
    s[S_LAST_ACTION] = float(action)
    s[S_EVENTS] = float(int(s[S_EVENTS]) | EV_CONTROL)
    return reason


# ---------------------------------------------------------------- the cycle


@njit
def fill_outputs(s, buf, ring, out):
    """The outputs vector (SI, :data:`bevhil.node.quantities.OUTPUTS` order) from the plant
    and the node state. Reading it does not consume the latched flags."""
    x = OFF_X
    y = OFF_Y
    out[O_PACK_V] = buf[y + ix.Y_PACK_V]
    out[O_PACK_I] = buf[y + ix.Y_PACK_I]
    out[O_PACK_P] = buf[y + ix.Y_PACK_V] * buf[y + ix.Y_PACK_I]
    out[O_SOC] = buf[x + ix.X_SOC]
    out[O_VCELL] = buf[y + ix.Y_VCELL]
    out[O_VOC] = buf[y + ix.Y_VOC]
    out[O_IDIS] = buf[y + ix.Y_IDIS_LIM]
    out[O_ICHG] = buf[y + ix.Y_ICHG_LIM]
    out[O_OMEGA] = buf[y + ix.Y_OMEGA]
    out[O_TORQUE] = buf[y + ix.Y_TORQUE]
    out[O_MOTOR_I] = buf[y + ix.Y_MOTOR_I]
    out[O_MOTOR_V] = buf[y + ix.Y_MOTOR_V]
    out[O_SPEED] = buf[y + ix.Y_SPEED]
    out[O_POS] = buf[x + ix.X_POS]
    out[O_ODO] = s[S_ODO]
    out[O_ELEV] = buf[x + ix.X_ELEV]
    out[O_GRADE] = buf[y + ix.Y_GRADE]
    out[O_BRAKE] = buf[y + ix.Y_BRAKE_F]
    out[O_SIMT] = s[S_T]
    out[O_LATE] = s[S_LATE_MAX]
    out[O_STATE] = s[S_STATE]
    out[O_ECHO] = s[S_CMD_COUNTER]


@njit(inline="always")
def _faults_window(s, out):
    """Fill the six flags for one fault-carrying frame and clear the latches."""
    f = int(s[S_LATCHED]) | int(s[S_ACTIVE]) | int(s[S_CARRY_F])
    ov = s[S_OVR_LATCH] != 0.0 or s[S_CARRY_OV] != 0.0
    bl = s[S_BATT_LATCH] != 0.0 or s[S_CARRY_BL] != 0.0
    s[S_LATCHED] = 0.0
    s[S_OVR_LATCH] = 0.0
    s[S_BATT_LATCH] = 0.0
    s[S_CARRY_F] = 0.0
    s[S_CARRY_OV] = 0.0
    s[S_CARRY_BL] = 0.0
    s[S_SENT_F] = float(f)
    s[S_SENT_OV] = 1.0 if ov else 0.0
    s[S_SENT_BL] = 1.0 if bl else 0.0
    out[O_F_TIMEOUT] = 1.0 if f & F_TIMEOUT else 0.0
    out[O_F_CHECKSUM] = 1.0 if f & F_CHECKSUM else 0.0
    out[O_F_COUNTER] = 1.0 if f & F_COUNTER else 0.0
    out[O_F_OOR] = 1.0 if f & F_OOR else 0.0
    out[O_F_OVR] = 1.0 if ov else 0.0
    out[O_F_BATT] = 1.0 if bl else 0.0
    out[O_FAULTS] = float((f & 15) | (16 if ov else 0) | (32 if bl else 0))


@njit(nogil=True)
def node_rx(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring, vals, out,
            buf, init, flt, dq_meta, dq_data, rx_meta, rx_data, nrx, now, k, overran):
    """Phases 1 and 2 of :func:`~bevhil.node.kernel.node_cycle`: the faults due at *k*
    started or ended, every received frame checked and applied, the monitor at *now*, the
    plant's inputs ``u`` in *buf* set."""
    if overran:
        s[S_OVR_LATCH] = 1.0
    nact, fev = fk.faults_tick(flt, buf, k)
    s[S_NFACT] = nact
    if fev:
        s[S_EVENTS] = float(int(s[S_EVENTS]) | EV_FAULT)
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
        if nact > 0 and fk.active_on(flt, fk.RX_IGNORE, m):
            rx_meta[i, R_REASON] = IGNORED
            n[N_FX_RX_IGNORED] += 1
            continue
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
            buf, init, flt, dq_meta, dq_data, k, skipped, late, stepped, pos0, tx_meta, tx_data):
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
    if s[S_NDQ] > 0.0:  # delayed frames due now go first
        ntx = _emit_delayed(s, n, ms, dq_meta, dq_data, k, tx_meta, tx_data)
    faults = s[S_NFACT] > 0.0
    cap = tx_meta.shape[0]
    filled = False
    for m in range(msg.shape[0]):
        if msg[m, M_ROLE] != ROLE_TX:
            continue
        every = msg[m, M_EVERY]
        ph = msg[m, M_PHASE]
        if (k - ph) // every == (k - skipped - 1 - ph) // every:
            continue
        if faults and fk.active_on(flt, fk.MSG_STOP, m):  # the sender is silent: no frame, no counter
            continue
        if ntx >= cap:
            n[N_FX_TX_FULL] += 1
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
        counter = ms[m, MS_COUNTER]
        mux = muxv[msg[m, M_MUX0] + ms[m, MS_MUX]] if msg[m, M_NMUX] > 0 else -1
        n[N_TX_CLAMPED] += encode_message(msg, bind, bindf, enum, muxv, e2e_rows, ms, m, out,
                                          tx_data[ntx])
        tx_meta[ntx, R_BUS] = msg[m, M_BUS]
        tx_meta[ntx, R_ID] = msg[m, M_ID]
        tx_meta[ntx, R_FLAGS] = msg[m, M_FLAGS]
        tx_meta[ntx, R_LEN] = msg[m, M_LEN]
        tx_meta[ntx, R_MSG] = m
        if faults:
            n[N_TX_CLAMPED] += apply_tx_faults(flt, msg, bind, bindf, enum, e2e_rows, ms, m,
                                               out, tx_data[ntx], counter, mux, k, par[P_PERIOD])
            ntx = message_faults(flt, msg, e2e_rows, s, n, ms, m, k, tx_meta, tx_data, ntx,
                                 dq_meta, dq_data)
        else:
            ms[m, MS_SENT] += 1
            ntx += 1
    return ntx


# ---------------------------------------------------------------- faults in the tx phase


@njit
def apply_tx_faults(flt, msg, bind, bindf, enum, e2e_rows, ms, m, out, data, counter, mux, k,
                    period):
    """Signal and counter faults on the frame of tx message *m* just encoded into *data*
    with alive counter *counter* and multiplexer value *mux* (-1: none); the counter and
    checksum are written again over changed bytes. Returns the number of clamped signals.
    Values are in the signal's physical unit (the DBC's), then clamped to its range."""
    clamped = 0
    touched = False
    b0 = msg[m, M_B0]
    nb = msg[m, M_NB]
    for r in range(flt.shape[0]):
        if flt[r, fk.FT_STATE] != fk.ST_ACTIVE or flt[r, fk.FT_MSG] != m:
            continue
        kind = int(flt[r, fk.FT_KIND])
        if kind >= fk.MSG_DROP:
            if kind == fk.MSG_COUNTER_FROZEN and msg[m, M_CTRB] >= 0:
                ms[m, MS_COUNTER] = counter
            elif kind == fk.MSG_COUNTER_SKIP and msg[m, M_CTRB] >= 0:
                ms[m, MS_COUNTER] = (counter + 1 + np.int64(flt[r, fk.FT_A])) % msg[m, M_CTRMOD]
            continue
        b = int(flt[r, fk.FT_BIND])
        if b < b0 or b >= b0 + nb:
            continue
        bm = bind[b, B_MUX]
        if bm >= 0 and bm != mux:  # not in this frame's multiplexed page
            continue
        touched = True
        if kind == fk.SIG_RAW:
            raw = np.int64(flt[r, fk.FT_A])
            if bind[b, B_SIGNED] != 0:
                set_raw(data, bind[b, B_START], bind[b, B_LEN], bind[b, B_BE] != 0,
                        from_signed(raw, bind[b, B_LEN]))
            else:
                set_raw(data, bind[b, B_START], bind[b, B_LEN], bind[b, B_BE] != 0,
                        np.uint64(raw))
            continue
        if bind[b, B_KIND] != K_QTY:
            continue
        v = _to_phys(bind, bindf, b, out[bind[b, B_QTY]])
        if kind == fk.SIG_STUCK:
            v = flt[r, fk.FT_A]
        elif kind == fk.SIG_HOLD:
            if flt[r, fk.FT_HAVE] == 0.0:
                flt[r, fk.FT_HOLD] = v
                flt[r, fk.FT_HAVE] = 1.0
            v = flt[r, fk.FT_HOLD]
        elif kind == fk.SIG_OFFSET:
            v = v + flt[r, fk.FT_A]
        elif kind == fk.SIG_GAIN:
            v = v * flt[r, fk.FT_A]
        elif kind == fk.SIG_NOISE:
            v = v + flt[r, fk.FT_A] * fk.gauss(np.int64(flt[r, fk.FT_B]), np.int64(flt[r, fk.FT_N]))
            flt[r, fk.FT_N] += 1.0
        elif kind == fk.SIG_RAMP:
            v = v + flt[r, fk.FT_A] * (k - flt[r, fk.FT_KON]) * period
        clamped += _encode(bind, bindf, enum, b, data, _from_phys(bind, bindf, b, v))
    if touched:
        r = msg[m, M_E2E]
        if r >= 0:
            e2e.protect(e2e_rows[r], data, msg[m, M_LEN], msg[m, M_ID], counter)
    return clamped


@njit(inline="always")
def _to_phys(bind, bindf, b, si):
    """The physical (DBC) value of SI value *si* of binding *b* (value tables: canonical)."""
    if bind[b, B_NENUM] > 0:
        return si
    if bind[b, B_CONV] == q.CONV_TAN_PCT:
        return 100.0 * math.tan(si)
    return si * bindf[b, F_FACTOR] + bindf[b, F_ADD]


@njit(inline="always")
def _from_phys(bind, bindf, b, phys):
    if bind[b, B_NENUM] > 0:
        return phys
    if bind[b, B_CONV] == q.CONV_TAN_PCT:
        return math.atan(phys / 100.0)
    return (phys - bindf[b, F_ADD]) / bindf[b, F_FACTOR]


@njit
def message_faults(flt, msg, e2e_rows, s, n, ms, m, k, tx_meta, tx_data, ntx, dq_meta, dq_data):
    """What leaves the node of the frame of message *m* encoded in slot *ntx*: checksum,
    length and id changed in place; lost, delayed or sent twice. Returns the new frame
    count."""
    data = tx_data[ntx]
    emit = True
    dup = False
    delay = 0
    for r in range(flt.shape[0]):
        if flt[r, fk.FT_STATE] != fk.ST_ACTIVE or flt[r, fk.FT_MSG] != m:
            continue
        kind = int(flt[r, fk.FT_KIND])
        if kind == fk.MSG_BAD_CHECKSUM:
            fk.corrupt_checksum(msg, e2e_rows, m, data)
        elif kind == fk.MSG_LENGTH:
            ln = int(flt[r, fk.FT_A])
            for i in range(tx_meta[ntx, R_LEN], ln):
                data[i] = 0
            tx_meta[ntx, R_LEN] = ln
        elif kind == fk.MSG_ID:
            tx_meta[ntx, R_ID] = np.int64(flt[r, fk.FT_A])
            if flt[r, fk.FT_B] != 0.0:
                tx_meta[ntx, R_FLAGS] |= FL_EXT
            else:
                tx_meta[ntx, R_FLAGS] &= ~FL_EXT
        elif kind == fk.MSG_DROP:
            emit = False
        elif kind == fk.MSG_DROP_NTH:
            flt[r, fk.FT_N] += 1.0
            if flt[r, fk.FT_N] % flt[r, fk.FT_A] == 0.0:
                emit = False
        elif kind == fk.MSG_BURST:
            flt[r, fk.FT_N] += 1.0
            emit = False
            if flt[r, fk.FT_N] >= flt[r, fk.FT_A]:
                flt[r, fk.FT_K1] = k + 1  # ends at the next cycle
        elif kind == fk.MSG_DELAY:
            delay = int(flt[r, fk.FT_A])
        elif kind == fk.MSG_DUPLICATE:
            dup = True
    if not emit:
        n[N_FX_DROPPED] += 1
        return ntx
    copies = 2 if dup else 1
    if dup:
        n[N_FX_DUPLICATED] += 1
    if delay > 0:
        for _ in range(copies):
            _delay(s, n, dq_meta, dq_data, tx_meta[ntx], data, k + delay)
        return ntx
    for c in range(copies):
        if ntx >= tx_meta.shape[0]:
            n[N_FX_TX_FULL] += 1
            break
        if c > 0:
            for j in range(RC):
                tx_meta[ntx, j] = tx_meta[ntx - 1, j]
            tx_data[ntx, :] = tx_data[ntx - 1, :]
        ms[m, MS_SENT] += 1
        ntx += 1
    return ntx


@njit(inline="always")
def _delay(s, n, dq_meta, dq_data, meta, data, due):
    for i in range(dq_meta.shape[0]):
        if dq_meta[i, fk.DQ_DUE] < 0:
            dq_meta[i, fk.DQ_BUS] = meta[R_BUS]
            dq_meta[i, fk.DQ_ID] = meta[R_ID]
            dq_meta[i, fk.DQ_FLAGS] = meta[R_FLAGS]
            dq_meta[i, fk.DQ_LEN] = meta[R_LEN]
            dq_meta[i, fk.DQ_MSG] = meta[R_MSG]
            dq_meta[i, fk.DQ_DUE] = due
            dq_data[i, :] = data
            s[S_NDQ] += 1.0
            n[N_FX_DELAYED] += 1
            return
    n[N_FX_DELAY_FULL] += 1  # the delay line is full: the frame is lost (counted)


@njit
def _emit_delayed(s, n, ms, dq_meta, dq_data, k, tx_meta, tx_data):
    """The delayed frames due at *k*, oldest due first, into ``tx_*`` from slot 0."""
    ntx = 0
    cap = tx_meta.shape[0]
    while True:
        best = -1
        for i in range(dq_meta.shape[0]):
            due = dq_meta[i, fk.DQ_DUE]
            if 0 <= due <= k and (best < 0 or due < dq_meta[best, fk.DQ_DUE]):
                best = i
        if best < 0 or ntx >= cap:
            return ntx
        tx_meta[ntx, R_BUS] = dq_meta[best, fk.DQ_BUS]
        tx_meta[ntx, R_ID] = dq_meta[best, fk.DQ_ID]
        tx_meta[ntx, R_FLAGS] = dq_meta[best, fk.DQ_FLAGS]
        tx_meta[ntx, R_LEN] = dq_meta[best, fk.DQ_LEN]
        tx_meta[ntx, R_MSG] = dq_meta[best, fk.DQ_MSG]
        tx_meta[ntx, R_REASON] = 0
        tx_data[ntx, :] = dq_data[best, :]
        ms[dq_meta[best, fk.DQ_MSG], MS_SENT] += 1
        dq_meta[best, fk.DQ_DUE] = -1
        s[S_NDQ] -= 1.0
        ntx += 1


@njit(nogil=True)
def node_cycle(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring, vals, out,
               buf, init, flt, dq_meta, dq_data, rx_meta, rx_data, nrx, now, k, skipped, late,
               overran, tx_meta, tx_data):
    """One cycle of the plant node. Returns the number of frames written to ``tx_*``.

    *now* is the wake time (s, the clock the monitor runs on), *k* the deadline index,
    *skipped* the deadlines the scheduler dropped before it (each steps the plant once
    more, at most ``par[P_MAX_CATCHUP]``), *late* the wake lateness (s), *overran* 1 when
    the previous cycle overran. Phases 1-2 (:func:`node_rx`), the built-in plant's steps,
    phases 3-4 (:func:`node_tx`); a plant stepped from Python runs the same two phases
    around its own step (:mod:`bevhil.node.phases`).
    """
    node_rx(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring, vals, out,
            buf, init, flt, dq_meta, dq_data, rx_meta, rx_data, nrx, now, k, overran)
    # 3. the plant: once, plus once per dropped deadline (bounded)
    stepped = s[S_PAUSED] == 0.0
    pos0 = buf[OFF_X + ix.X_POS]
    if stepped:
        steps = skipped
        if steps > par[P_MAX_CATCHUP]:
            s[S_LOST_T] += (steps - par[P_MAX_CATCHUP]) * par[P_PERIOD]
            steps = int(par[P_MAX_CATCHUP])
        h = par[P_STEP]
        nsub = int(par[P_NSUB])
        ngrade = int(par[P_NGRADE])
        for _ in range(steps + 1):
            status = plant_step_packed(s[S_T], h, nsub, ngrade, buf)
            s[S_T] += h
            if status != STEP_OK:
                n[N_NONFINITE_STEPS] += 1
                if s[S_FAULT] == 0.0:
                    s[S_EVENTS] = float(int(s[S_EVENTS]) | EV_NONFINITE)
                s[S_FAULT] = 1.0
                s[S_STATE] = FAULT
                break
    return node_tx(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring,
                   vals, out, buf, init, flt, dq_meta, dq_data, k, skipped, late, stepped, pos0,
                   tx_meta, tx_data)


@njit(nogil=True)
def warm(s, par, buf, scratch):
    """A dry plant step on *scratch* (a copy of *buf*, the result thrown away): the code
    and data of the next cycle in the caches before its deadline (the raw path calls it in
    the spin window). Changes nothing of the node's state."""
    scratch[:] = buf
    plant_step_packed(s[S_T], par[P_STEP], int(par[P_NSUB]), int(par[P_NGRADE]), scratch)


@njit
def tx_failed(s, msg, m):
    """A frame of message *m* could not be sent: its latched flags go out with the next."""
    if msg[m, M_FAULTS] != 0:
        s[S_CARRY_F] = float(int(s[S_CARRY_F]) | int(s[S_SENT_F]))
        s[S_CARRY_OV] = max(s[S_CARRY_OV], s[S_SENT_OV])
        s[S_CARRY_BL] = max(s[S_CARRY_BL], s[S_SENT_BL])
