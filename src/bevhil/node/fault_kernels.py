"""The fault table and the compiled code that applies it inside the node's cycle.

A fault is one row of ``flt`` (float64, ``NFAULT`` rows, columns ``FT_*``). Python
(:mod:`bevhil.faults.engine`) fills a free row and arms it by writing ``FT_STATE`` last;
the cycle (:func:`faults_tick`, once per cycle at the deadline index ``k``) starts it at
``FT_K0`` and ends it at ``FT_K1`` or when ``FT_CLEAR`` is set, and the tx and rx phases
apply the active rows: signal faults rewrite a binding of a tx frame before its counter and
checksum are written (so the ECU sees a well-formed frame with a lying value), message
faults change what leaves the node (dropped, stopped, delayed, duplicated, wrong counter,
checksum, length or id), rx faults hide a received message, plant faults set the plant's
fault parameters (``bevhil.plant.indices.P_CONTACTOR_OPEN`` ...) or its grade input.

Ownership: a row in ``ST_FREE`` belongs to Python; in ``ST_PENDING``/``ST_ACTIVE`` to the
cycle (Python writes only ``FT_CLEAR``); in ``ST_DONE`` to Python again, which logs its
events (``FT_EV_ON``/``FT_EV_OFF``: the cycle writes 1, Python writes 0) and frees it. On
the raw path the cycle runs on another thread; x86-64 keeps stores in order, and the
cycle reads ``FT_STATE`` before the rest of a row.

Times are deadline indices (cycles of the loop): a fault starts at the first cycle with
``k >= FT_K0`` and ends at the first with ``k >= FT_K1``. ``FT_K0 = -1`` starts it at the
next cycle, and then ``FT_K1`` is ``k + FT_DUR``.
"""

from __future__ import annotations

import math

import numpy as np

from bevhil._jit import njit
from bevhil.integrate.rk4 import packed_layout
from bevhil.node import e2e
from bevhil.node.bits import get_raw, set_raw
from bevhil.node.tables import M_E2E
from bevhil.plant import indices as ix

#: rows of the fault table (faults pending or active at once; a scenario may hold more:
#: the engine loads its rows as earlier ones end)
NFAULT = 64
#: frames the delay line holds (delayed frames in flight at once)
NDELAY = 64

# ---- columns of flt ----
(FT_KIND, FT_STATE, FT_MSG, FT_BIND, FT_K0, FT_K1, FT_DUR, FT_A, FT_B, FT_C, FT_SAVE,
 FT_SAVE2, FT_HOLD, FT_HAVE, FT_CLEAR, FT_KON, FT_KOFF, FT_EV_ON, FT_EV_OFF, FT_N,
 FT_ID) = range(21)
FTC = 21
# ---- row states ----
ST_FREE, ST_PENDING, ST_ACTIVE, ST_DONE = range(4)

# ---- kinds (stable codes; bevhil.faults.spec.KINDS has the names) ----
# signal faults on a tx binding (FT_MSG, FT_BIND); values in the signal's physical unit
SIG_STUCK = 1  # the value A
SIG_HOLD = 2  # the value at the fault's first frame
SIG_OFFSET = 3  # value + A
SIG_GAIN = 4  # value * A
SIG_NOISE = 5  # value + Gaussian noise of standard deviation A, seed B
SIG_RAMP = 6  # value + A * (seconds since the fault started): a drift
SIG_RAW = 7  # the raw value A (SNA/invalid values, value-table entries)
# message faults on a tx message (FT_MSG)
MSG_DROP = 20  # every frame lost on the wire (the counter goes on)
MSG_DROP_NTH = 21  # every A-th frame lost
MSG_BURST = 22  # the next A frames lost, then the fault ends
MSG_STOP = 23  # the sender stops (no frame, the counter halts), resumes after
MSG_DELAY = 24  # each frame sent A cycles later
MSG_DUPLICATE = 25  # each frame sent twice
MSG_COUNTER_FROZEN = 26  # the alive counter repeats
MSG_COUNTER_SKIP = 27  # the alive counter jumps A extra steps a frame
MSG_BAD_CHECKSUM = 28  # the checksum is wrong (one bit flipped)
MSG_LENGTH = 29  # sent with A data bytes (cut or zero-padded)
MSG_ID = 30  # sent with id A (B: 1 = 29-bit)
# rx faults on a received message (FT_MSG: 0 command, 1 PlantControl)
RX_IGNORE = 40  # its frames are not seen (as if lost)
# plant faults
PL_CONTACTOR = 60  # the main contactor opens
PL_WEAK_STRING = 61  # capacity fade A, resistance rise B (fractions of the pack's)
PL_MOTOR_DERATE = 62  # motor current capped at A (A)
PL_CONV_DERATE = 63  # converter pack-side current capped at A (A)
PL_BRAKE = 64  # a brake stuck with force A (N)
PL_GRADE = 65  # the grade is A (rad)

# ---- the delay line: dq_meta (int64, NDELAY x DQC), dq_data (uint8, NDELAY x 64) ----
DQ_BUS, DQ_ID, DQ_FLAGS, DQ_LEN, DQ_MSG, DQ_DUE = range(6)
DQC = 6

_LAY = packed_layout(0)
_OFF_P = _LAY["p"][0]
_OFF_U = _LAY["u"][0]

def new_table() -> np.ndarray:
    """An empty fault table."""
    return np.zeros((NFAULT, FTC))


def new_delay_line() -> tuple[np.ndarray, np.ndarray]:
    """An empty delay line (every slot free: due -1)."""
    meta = np.zeros((NDELAY, DQC), dtype=np.int64)
    meta[:, DQ_DUE] = -1
    return meta, np.zeros((NDELAY, 64), dtype=np.uint8)


@njit(inline="always")
def _param_of(kind):
    if kind == PL_CONTACTOR:
        return ix.P_CONTACTOR_OPEN
    if kind == PL_MOTOR_DERATE:
        return ix.P_IM_CAP
    if kind == PL_CONV_DERATE:
        return ix.P_IP_CAP
    if kind == PL_BRAKE:
        return ix.P_BRAKE_STUCK
    return -1


@njit(inline="always")
def _plant_on(f, r, buf):
    kind = int(f[r, FT_KIND])
    if kind == PL_WEAK_STRING:
        f[r, FT_SAVE] = buf[_OFF_P + ix.P_CAP_FADE]
        f[r, FT_SAVE2] = buf[_OFF_P + ix.P_R_RISE]
        buf[_OFF_P + ix.P_CAP_FADE] = f[r, FT_A]
        buf[_OFF_P + ix.P_R_RISE] = f[r, FT_B]
    elif kind == PL_GRADE:
        f[r, FT_SAVE] = buf[_OFF_U + ix.U_GRADE]
        buf[_OFF_U + ix.U_GRADE] = f[r, FT_A]
    else:
        i = _param_of(kind)
        if i >= 0:
            f[r, FT_SAVE] = buf[_OFF_P + i]
            buf[_OFF_P + i] = 1.0 if kind == PL_CONTACTOR else f[r, FT_A]


@njit(inline="always")
def _plant_off(f, r, buf):
    kind = int(f[r, FT_KIND])
    if kind == PL_WEAK_STRING:
        buf[_OFF_P + ix.P_CAP_FADE] = f[r, FT_SAVE]
        buf[_OFF_P + ix.P_R_RISE] = f[r, FT_SAVE2]
    elif kind == PL_GRADE:
        # a PlantControl SetGrade/ReleaseGrade during the fault wins: restore only ours
        if buf[_OFF_U + ix.U_GRADE] == f[r, FT_A]:
            buf[_OFF_U + ix.U_GRADE] = f[r, FT_SAVE]
    else:
        i = _param_of(kind)
        if i >= 0:
            buf[_OFF_P + i] = f[r, FT_SAVE]


@njit
def faults_tick(f, buf, k):
    """Start and end the rows due at deadline *k*; returns (active rows, events: 1 when a
    row started or ended this cycle). Rows end before others start, so a fault that
    follows another of its kind on the same cycle restores first."""
    events = 0
    for r in range(f.shape[0]):
        if f[r, FT_STATE] == ST_ACTIVE and (f[r, FT_CLEAR] != 0.0 or k >= f[r, FT_K1]):
            _plant_off(f, r, buf)
            f[r, FT_KOFF] = k
            f[r, FT_EV_OFF] = 1.0
            f[r, FT_STATE] = ST_DONE
            events = 1
    active = 0
    for r in range(f.shape[0]):
        st = f[r, FT_STATE]
        if st == ST_PENDING:
            if f[r, FT_CLEAR] != 0.0:  # cleared before it began
                f[r, FT_KON] = -1.0
                f[r, FT_KOFF] = k
                f[r, FT_EV_OFF] = 1.0
                f[r, FT_STATE] = ST_DONE
                events = 1
                continue
            if f[r, FT_K0] < 0.0:
                f[r, FT_K0] = k
                f[r, FT_K1] = k + f[r, FT_DUR]
            if k >= f[r, FT_K0]:
                if k >= f[r, FT_K1]:  # its whole window was skipped (dropped deadlines)
                    f[r, FT_KON] = k
                    f[r, FT_KOFF] = k
                    f[r, FT_EV_ON] = 1.0
                    f[r, FT_EV_OFF] = 1.0
                    f[r, FT_STATE] = ST_DONE
                    events = 1
                    continue
                f[r, FT_KON] = k
                f[r, FT_N] = 0.0
                f[r, FT_HAVE] = 0.0
                _plant_on(f, r, buf)
                f[r, FT_EV_ON] = 1.0
                f[r, FT_STATE] = ST_ACTIVE
                events = 1
                active += 1
        elif st == ST_ACTIVE:
            active += 1
    return active, events


@njit(inline="always")
def active_on(f, kind, m):
    """True when a row of *kind* is active on message *m* (RX_IGNORE: received message *m*
    is hidden; MSG_STOP: tx message *m* is not encoded, its counter halts)."""
    for r in range(f.shape[0]):
        if f[r, FT_STATE] == ST_ACTIVE and f[r, FT_KIND] == kind and f[r, FT_MSG] == m:
            return True
    return False


def arm_row(row: np.ndarray, *, kind: float, msg: float, bind: float, a: float, b: float,
            fault_id: float, k0: float, k1: float, dur: float) -> None:
    """Fill a free fault-table *row* and arm it: ``FT_STATE`` is written last (the cycle
    takes the row from there; see the module's ownership rules)."""
    row[:] = 0.0
    row[FT_KIND] = kind
    row[FT_MSG] = msg
    row[FT_BIND] = bind
    row[FT_A] = a
    row[FT_B] = b
    row[FT_ID] = fault_id
    row[FT_DUR] = dur
    row[FT_K0] = k0
    row[FT_K1] = k1
    row[FT_STATE] = ST_PENDING


@njit(inline="always")
def _unit(x):
    """splitmix64 of *x* as a float in (0, 1): stateless, so a replay draws the same."""
    z = np.uint64(x) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return (float(z >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@njit(inline="always")
def gauss(seed, n):
    """The *n*-th standard normal draw of *seed* (Box-Muller)."""
    base = np.uint64(seed) * np.uint64(0x100000001B3) + np.uint64(2 * n)
    u1 = _unit(base)
    u2 = _unit(base + np.uint64(1))
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@njit
def corrupt_checksum(msg, e2e_rows, m, data):
    """Flip the lowest bit of tx message *m*'s checksum field in *data* (no checksum: no
    change; the engine refuses that fault for such a message)."""
    er = msg[m, M_E2E]
    if er < 0:
        return
    p = e2e_rows[er]
    if p[e2e.COL_SCHEME] == e2e.NONE:
        return
    v = get_raw(data, p[e2e.COL_CK_START], p[e2e.COL_CK_LEN], p[e2e.COL_CK_BE] != 0)
    set_raw(data, p[e2e.COL_CK_START], p[e2e.COL_CK_LEN], p[e2e.COL_CK_BE] != 0,
            v ^ np.uint64(1))
