"""The raw SocketCAN fast path: waiting, receiving, the node cycle and sending in compiled code.

With ``--interface socketcan`` the loop does not go through python-can: each bus is a raw
``AF_CAN`` socket (kernel filters for the mapped ids, CAN FD frames where the mapping has
them, ``SO_TIMESTAMPNS`` receive timestamps) and :func:`raw_run`, one
``@njit(nogil=True)`` call on the loop thread, runs the cycles: ``clock_nanosleep`` to the
deadline minus the spin, spin on ``clock_gettime``, ``recvmsg`` until the queue is empty,
:func:`bevhil.node.kernel.node_cycle`, ``send`` of the due frames, the timing row. libc is
called directly (external symbols, :func:`_extern`). Frames, timing and trace rows go to
two preallocated ring sets: every ~10 ms the loop hands the one it filled to the Python
shell on another thread (an atomic release store; :func:`hand_over`), which drains it
into the recorder while the loop fills the other. The loop returns to Python only for
what is rare (a stop, the end, a bus error, an event to log).

The same code runs on any socket that carries ``struct can_frame`` (16 bytes) /
``struct canfd_frame`` (72 bytes) records: the benchmark and the host tests use an
``AF_UNIX`` ``SOCK_SEQPACKET`` pair where the kernel has no CAN.
"""

from __future__ import annotations

import ctypes
import errno as _errno
import math
import socket
import struct
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from llvmlite import ir
from numba import types
from numba.core import cgutils

from bevhil._jit import intrinsic, njit
from bevhil.errors import BusError
from bevhil.node import kernel as kn
from bevhil.node.tables import FL_BRS, FL_ERR, FL_EXT, FL_FD, FL_RTR
from bevhil.rt.timing import (
    TM_COMPUTE,
    TM_CYCLE,
    TM_DUE,
    TM_LATE,
    TM_OVERRUN,
    TM_RX,
    TM_SKIPPED,
    TM_STATE,
    TM_TX,
)
from bevhil.sim.trace import NCOL, fill_trace_row

__all__ = ["RawSocket", "raw_run", "hand_over", "new_ring_sets", "FRAME_RING", "TIMING_COLS"]

def _extern(name: str, restype: types.Type, *argtypes: types.Type) -> Any:
    """An intrinsic that calls the C function *name* of this process (libc) directly.

    The call is a plain external symbol in the compiled code, resolved when it is loaded,
    so the kernel stays cacheable (numba does not cache code that holds ctypes pointers).
    Arguments are cast to *argtypes*.
    """

    def codegen(context, builder, signature, llargs):
        fnty = ir.FunctionType(context.get_value_type(restype),
                               [context.get_value_type(t) for t in argtypes])
        fn = cgutils.get_or_insert_function(builder.module, fnty, name)
        cast = [context.cast(builder, v, t, a) for v, t, a in zip(llargs, signature.args, argtypes)]
        return builder.call(fn, cast)

    nargs = len(argtypes)
    if nargs == 0:
        def impl(typingctx):
            return restype(), codegen
    elif nargs == 3:  # one arity per variant: numba's intrinsic reads it from the signature
        def impl(typingctx, a0, a1, a2):  # type: ignore[misc]
            return restype(a0, a1, a2), codegen
    elif nargs == 2:
        def impl(typingctx, a0, a1):  # type: ignore[misc]
            return restype(a0, a1), codegen
    elif nargs == 4:
        def impl(typingctx, a0, a1, a2, a3):  # type: ignore[misc]
            return restype(a0, a1, a2, a3), codegen
    else:  # pragma: no cover
        raise ValueError(nargs)
    impl.__name__ = f"c_{name}"
    return intrinsic(impl)


_i32t, _i64t, _u64t = types.int32, types.int64, types.uint64
# pointers are passed as uint64 addresses (the same bits as a void* on Linux x86-64/arm64)
c_recvmsg = _extern("recvmsg", _i64t, _i32t, _u64t, _i32t)
c_send = _extern("send", _i64t, _i32t, _u64t, _u64t, _i32t)
c_clock_gettime = _extern("clock_gettime", _i32t, _i32t, _u64t)
c_clock_nanosleep = _extern("clock_nanosleep", _i32t, _i32t, _i32t, _u64t, _u64t)
c_errno_location = _extern("__errno_location", _u64t)

CLOCK_MONOTONIC = 1
CLOCK_THREAD_CPUTIME_ID = 3
TIMER_ABSTIME = 1
MSG_DONTWAIT = 0x40
EAGAIN = _errno.EAGAIN
EINTR = _errno.EINTR

# struct can_frame / canfd_frame
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CANFD_BRS = 0x01
CANFD_FDF = 0x04
CAN_MTU = 16
CANFD_MTU = 72

# frame ring rows: timestamp (s) | then int64 columns | data
FRAME_RING = 8192
FR_DIR, FR_BUS, FR_ID, FR_FLAGS, FR_LEN, FR_ERRNO, FR_CYCLE = range(7)
FRC = 7  # FR_CYCLE: the cycle (k) that received or sent the frame (the replay record)
# timing ring rows (float64): the timing.bin columns, then the thread CPU time of the cycle
# and the wake time ``now`` node_cycle got (the replay record, bevhil.replay.record)
TIMING_RING = 2048
TIMING_COLS = 11
T_CPU = 9
T_NOW = 10
# control / status words (int64 ctl[...])
(C_STOP, C_K, C_NEXT, C_CYCLES, C_OVERRUNS, C_SKIPPED, C_FRAMES, C_TIMING, C_TRACE,
 C_EXIT, C_ERRNO, C_ERRBUS, C_RXFRAMES, C_TXFRAMES, C_LIMIT_HITS, C_END_K, C_TRACE_K,
 C_TRACE_EVERY, C_POLICY_SKIP, C_TXERR, C_SET, C_SEQ, C_EACH, C_TXSCAN, C_WARM,
 C_DONE) = range(26)
NCTL = 26
EXIT_CHUNK, EXIT_STOP, EXIT_END, EXIT_RXERR, EXIT_TXERR, EXIT_EVENT, EXIT_RING = range(7)
TRACE_RING = 512
# the pre-deadline warm-up runs only with at least this much of the spin left (s)
WARM_MIN_S = 2e-5
# the two ring sets: while the loop fills one, the shell drains the other (hand[set, H_*]:
# H_SEQ 0 = free, else the hand-over's sequence number; the rest is what the set holds and
# the loop's counters when it was handed over)
NSETS = 2
(H_SEQ, H_NF, H_NT, H_NTR, H_K, H_NEXT, H_CYCLES, H_OVERRUNS, H_SKIPPED, H_RXFRAMES,
 H_LIMIT_HITS, H_TXFRAMES) = range(12)
NH = 12


def _loader(t):
    """An intrinsic that loads the value of numba type *t* at an address (uint64)."""

    @intrinsic
    def load(typingctx, addr):
        def codegen(context, builder, signature, args):
            ptr = builder.inttoptr(args[0], context.get_value_type(types.CPointer(t)))
            return builder.load(ptr)

        return t(types.uint64), codegen

    return load


_load_i32 = _loader(types.int32)  # errno
_load_u64 = _loader(types.uint64)


@intrinsic
def _store_u64(typingctx, addr, value):
    sig = types.void(types.uint64, types.uint64)

    def codegen(context, builder, signature, args):
        ptr = builder.inttoptr(args[0], context.get_value_type(types.CPointer(types.uint64)))
        builder.store(args[1], ptr)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _load_acquire_i64(typingctx, addr):
    """An atomic load (acquire) of the int64 at *addr*: what the other thread released."""

    def codegen(context, builder, signature, args):
        ptr = builder.inttoptr(args[0], context.get_value_type(types.CPointer(types.int64)))
        return builder.load_atomic(ptr, "acquire", 8)

    return types.int64(types.uint64), codegen


@intrinsic
def _store_release_i64(typingctx, addr, value):
    """An atomic store (release) of int64 *value* at *addr*: every store before it is
    visible to a thread that sees this one."""
    sig = types.void(types.uint64, types.int64)

    def codegen(context, builder, signature, args):
        ptr = builder.inttoptr(args[0], context.get_value_type(types.CPointer(types.int64)))
        builder.store_atomic(args[1], ptr, "release", 8)
        return context.get_dummy_value()

    return sig, codegen


# offset of msg_controllen in struct msghdr (x86-64 / arm64 Linux)
_CONTROLLEN = 40
_CTLBUF = 64


@njit(inline="always")
def _now(ts):
    c_clock_gettime(CLOCK_MONOTONIC, ts.ctypes.data)
    return ts[0] + ts[1] * 1e-9


@njit(inline="always")
def _cpu(ts):
    c_clock_gettime(CLOCK_THREAD_CPUTIME_ID, ts.ctypes.data)
    return ts[0] + ts[1] * 1e-9


@njit(inline="always")
def _last_errno():
    return np.int64(_load_i32(c_errno_location()))


@njit(inline="always")
def _ring_frame(frames, fi, direction, b, fid, flags, ln, k):
    """Row *fi* of the frame ring: direction (0 received, 1 sent), bus, id, flags, length,
    errno 0 (a failed send sets it after) and the cycle."""
    frames[fi, FR_DIR] = direction
    frames[fi, FR_BUS] = b
    frames[fi, FR_ID] = fid
    frames[fi, FR_FLAGS] = flags
    frames[fi, FR_LEN] = ln
    frames[fi, FR_ERRNO] = 0
    frames[fi, FR_CYCLE] = k


@njit(nogil=True)
def set_free(hand, si):
    """Whether ring set *si* is free (its last hand-over was drained)."""
    return _load_acquire_i64(np.uint64(hand.ctypes.data + (si * NH + H_SEQ) * 8)) == 0


@njit(nogil=True)
def seq_ready(hand, si, seq):
    """Whether set *si* holds hand-over *seq* (acquire: its contents are then visible)."""
    return _load_acquire_i64(np.uint64(hand.ctypes.data + (si * NH + H_SEQ) * 8)) == seq


@njit(nogil=True)
def release_set(hand, si):
    """The shell is done with set *si* (release: its reads come before the loop's writes)."""
    _store_release_i64(np.uint64(hand.ctypes.data + (si * NH + H_SEQ) * 8), np.int64(0))


@njit(nogil=True)
def hand_over(ctl, hand, timing2, final):
    """Hand the set being filled (``ctl[C_SET]``) to the shell and go on in the other one;
    False (nothing changed) while the other set is not drained yet.

    The last timing row stays open for the next wait's overrun and skipped columns: it moves
    to row 0 of the next set, unless *final* (the run is over).
    """
    cur = ctl[C_SET]
    other = 1 - cur
    if not set_free(hand, other):
        return False
    nt = ctl[C_TIMING]
    keep = 1 if nt > 0 and not final else 0
    hand[cur, H_NF] = ctl[C_FRAMES]
    hand[cur, H_NT] = nt - keep
    hand[cur, H_NTR] = ctl[C_TRACE]
    hand[cur, H_K] = ctl[C_K]
    hand[cur, H_NEXT] = ctl[C_NEXT]
    hand[cur, H_CYCLES] = ctl[C_CYCLES]
    hand[cur, H_OVERRUNS] = ctl[C_OVERRUNS]
    hand[cur, H_SKIPPED] = ctl[C_SKIPPED]
    hand[cur, H_RXFRAMES] = ctl[C_RXFRAMES]
    hand[cur, H_LIMIT_HITS] = ctl[C_LIMIT_HITS]
    hand[cur, H_TXFRAMES] = ctl[C_TXFRAMES]
    if keep:
        for c in range(TIMING_COLS):
            timing2[other, 0, c] = timing2[cur, nt - 1, c]
    ctl[C_TIMING] = keep
    ctl[C_FRAMES] = 0
    ctl[C_TRACE] = 0
    ctl[C_TXSCAN] = 0
    ctl[C_DONE] = 0
    ctl[C_SEQ] += 1
    _store_release_i64(np.uint64(hand.ctypes.data + (cur * NH + H_SEQ) * 8), ctl[C_SEQ])
    ctl[C_SET] = other
    return True


@njit(nogil=True)
def raw_run(node_args, fds, nfds, hdr_addr, rxbuf, ctl_buf, txbuf, t0, period, spin,
            max_rx, chunk, ctl, hand, frames2, fdata2, fts2, timing2, trace2, rx_meta, rx_data,
            tx_meta, tx_data, ts, plant_x, plant_u, plant_y, rt_offset, scratch):
    """Cycles on raw sockets until something needs the Python shell; returns the exit
    reason (``EXIT_*``).

    *node_args* is the tuple of the node's fixed kernel arguments; *fds* the bus sockets
    (bus index order); *hdr_addr[i]* the address of bus i's prebuilt ``struct msghdr``
    whose iovec points at ``rxbuf[i]`` (72 bytes) and whose control buffer at
    ``ctl_buf[i]``; *ctl* the control words (``C_*``). The rings come in two sets (leading
    axis): *frames2*/*fdata2*/*fts2* (every frame received and sent; timestamps on the wall
    clock: the kernel's receive stamp, else ``now + rt_offset``), *timing2* (one row per
    cycle), *trace2* (plant rows). Every *chunk* cycles the set being filled goes to the
    shell (:func:`hand_over`), which drains it from another thread while this fills the
    other; while the other is not drained yet this one fills on, and ``EXIT_RING`` comes
    only when it is full. With ``ctl[C_EACH]`` set every chunk returns ``EXIT_CHUNK`` (the
    shell looks at each chunk while a bus is lost). With ``ctl[C_WARM]`` set the wait does
    a dry plant step on *scratch* (:func:`bevhil.node.kernel.warm`) when it wakes for the
    spin, so the cycle after a long sleep does not start with cold caches.
    """
    (msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring, vals, out, buf,
     init, flt, dq_meta, dq_data) = node_args
    cur = ctl[C_SET]
    frames, fdata, fts, timing, trace = frames2[cur], fdata2[cur], fts2[cur], timing2[cur], trace2[cur]
    nf = frames.shape[0]
    ntm = timing.shape[0]
    ntr = trace.shape[0]
    skip_policy = ctl[C_POLICY_SKIP] != 0
    while True:
        if ctl[C_STOP] != 0:
            return EXIT_STOP
        k = ctl[C_NEXT]
        if k >= ctl[C_END_K]:
            return EXIT_END
        full = ctl[C_FRAMES] + max_rx + 256 > nf or ctl[C_TIMING] + 2 > ntm or ctl[C_TRACE] + 2 > ntr
        # cycles in this set so far: ctl[C_DONE] (kept across returns: a bus error every
        # cycle must not keep the set from being handed over)
        if ctl[C_DONE] >= chunk or full:
            if ctl[C_EACH] != 0 and not full:
                return EXIT_CHUNK
            if hand_over(ctl, hand, timing2, False):
                cur = ctl[C_SET]
                frames, fdata, fts, timing, trace = (frames2[cur], fdata2[cur], fts2[cur],
                                                     timing2[cur], trace2[cur])
            elif full:
                return EXIT_RING
        ctl[C_DONE] += 1
        # ---- wait for the deadline (absolute; bevhil.rt.schedule's rules) ----
        due = t0 + k * period
        now = _now(ts)
        overran = False
        skipped = 0
        if now > due and k > 0:
            overran = True
            ctl[C_OVERRUNS] += 1
            if skip_policy:
                nsk = int((now - due) // period) + 1
                due = t0 + (k + nsk) * period
                if due <= now:
                    nsk += 1
                    due = t0 + (k + nsk) * period
                k += nsk
                ctl[C_SKIPPED] += nsk
                skipped = nsk
        if now < due:
            wake_at = due - spin
            if now < wake_at:
                sec = math.floor(wake_at)
                ts[0] = np.int64(sec)
                ts[1] = np.int64((wake_at - sec) * 1e9)
                while c_clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ts.ctypes.data, 0) == EINTR:
                    pass
                if ctl[C_WARM] != 0 and due - _now(ts) > WARM_MIN_S:  # not on a late wake
                    kn.warm(s, par, buf, scratch)
            now = _now(ts)
            while now < due:
                now = _now(ts)
        if ctl[C_TIMING] > 0:  # the wait's findings belong to the previous cycle's row
            timing[ctl[C_TIMING] - 1, TM_OVERRUN] = 1.0 if overran else 0.0
            timing[ctl[C_TIMING] - 1, TM_SKIPPED] = skipped
        if k >= ctl[C_END_K]:  # dropped deadlines reached the end: no cycle past it
            ctl[C_NEXT] = k
            return EXIT_END
        cpu0 = _cpu(ts)
        late = now - due
        if late < 0.0:
            late = 0.0
        ctl[C_K] = k
        ctl[C_NEXT] = k + 1
        ctl[C_CYCLES] += 1
        # ---- receive ----
        nrx = 0
        exit_code = EXIT_CHUNK
        for b in range(nfds):
            while nrx < max_rx:
                _store_u64(np.uint64(hdr_addr[b] + _CONTROLLEN), np.uint64(_CTLBUF))
                got = c_recvmsg(fds[b], np.uint64(hdr_addr[b]), MSG_DONTWAIT)
                if got < 0:
                    e = _last_errno()
                    if e != EAGAIN:
                        ctl[C_ERRNO] = e
                        ctl[C_ERRBUS] = b
                        exit_code = EXIT_RXERR
                    break
                rb = rxbuf[b]
                cid = np.int64(rb[0]) | (np.int64(rb[1]) << 8) | (np.int64(rb[2]) << 16) | (np.int64(rb[3]) << 24)
                ln = np.int64(rb[4])
                flags = 0
                if cid & CAN_EFF_FLAG:
                    flags |= FL_EXT
                    fid = cid & CAN_EFF_MASK
                else:
                    fid = cid & 0x7FF
                if cid & CAN_RTR_FLAG:
                    flags |= FL_RTR
                if cid & CAN_ERR_FLAG:
                    flags |= FL_ERR
                if got == CANFD_MTU:
                    flags |= FL_FD
                    if rb[5] & CANFD_BRS:
                        flags |= FL_BRS
                    if ln > 64:
                        ln = np.int64(64)
                elif ln > 8:
                    ln = np.int64(8)
                rx_meta[nrx, 0] = b
                rx_meta[nrx, 1] = fid
                rx_meta[nrx, 2] = flags
                rx_meta[nrx, 3] = ln
                for i in range(ln):
                    rx_data[nrx, i] = rb[8 + i]
                # the kernel's receive timestamp (SO_TIMESTAMPNS control message), else now
                cb = ctl_buf[b]
                stamp = now + rt_offset
                got_ctl = _load_u64(np.uint64(hdr_addr[b] + _CONTROLLEN))
                if got_ctl >= 32 and cb[8] == 1 and cb[12] == 35:  # SOL_SOCKET, SCM_TIMESTAMPNS
                    sec = np.int64(0)
                    nsec = np.int64(0)
                    for i in range(8):
                        sec |= np.int64(cb[16 + i]) << (8 * i)
                        nsec |= np.int64(cb[24 + i]) << (8 * i)
                    stamp = sec + nsec * 1e-9
                fi = ctl[C_FRAMES]
                _ring_frame(frames, fi, 0, b, fid, flags, ln, k)
                fts[fi] = stamp
                for i in range(ln):
                    fdata[fi, i] = rb[8 + i]
                ctl[C_FRAMES] = fi + 1
                nrx += 1
            if nrx >= max_rx:
                ctl[C_LIMIT_HITS] += 1
        ctl[C_RXFRAMES] += nrx
        # ---- the node ----
        ntx = kn.node_cycle(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring,
                            vals, out, buf, init, flt, dq_meta, dq_data, rx_meta, rx_data, nrx,
                            now, k, skipped, late, overran, tx_meta, tx_data)
        # ---- send ----
        sent = 0
        for j in range(ntx):
            b = tx_meta[j, 0]
            fid = tx_meta[j, 1]
            flags = tx_meta[j, 2]
            ln = tx_meta[j, 3]
            cid = fid | CAN_EFF_FLAG if flags & FL_EXT else fid
            for i in range(4):
                txbuf[i] = (cid >> (8 * i)) & 0xFF
            txbuf[4] = ln
            txbuf[5] = 0
            size = CAN_MTU
            if flags & FL_FD:
                size = CANFD_MTU
                txbuf[5] = CANFD_FDF | (CANFD_BRS if flags & FL_BRS else 0)
            txbuf[6] = 0
            txbuf[7] = 0
            for i in range(ln):
                txbuf[8 + i] = tx_data[j, i]
            for i in range(ln, size - 8):
                txbuf[8 + i] = 0
            rc = c_send(fds[b], txbuf.ctypes.data, np.uint64(size), MSG_DONTWAIT)
            fi = ctl[C_FRAMES]
            _ring_frame(frames, fi, 1, b, fid, flags, ln, k)
            if rc < 0:
                e = _last_errno()
                frames[fi, FR_ERRNO] = e if e > 0 else 1
                kn.tx_failed(s, msg, tx_meta[j, 4])
                ctl[C_TXERR] += 1
                exit_code = EXIT_TXERR
            else:
                sent += 1
            fts[fi] = now + rt_offset
            for i in range(ln):
                fdata[fi, i] = tx_data[j, i]
            ctl[C_FRAMES] = fi + 1
        ctl[C_TXFRAMES] += sent
        # ---- trace and timing ----
        if k >= ctl[C_TRACE_K]:
            ti = ctl[C_TRACE]
            fill_trace_row(trace, ti, s[kn.S_T], plant_x, plant_u, s[kn.S_DESIRED], plant_y)
            ctl[C_TRACE] = ti + 1
            every = ctl[C_TRACE_EVERY]
            ctl[C_TRACE_K] = (k // every + 1) * every
        end = _now(ts)
        cpu1 = _cpu(ts)
        ri = ctl[C_TIMING]
        timing[ri, TM_CYCLE] = k
        timing[ri, TM_DUE] = due - t0
        timing[ri, TM_LATE] = late
        timing[ri, TM_COMPUTE] = end - now
        timing[ri, TM_RX] = nrx
        timing[ri, TM_TX] = ntx
        timing[ri, TM_OVERRUN] = 0.0  # filled in by the next wait
        timing[ri, TM_SKIPPED] = 0.0
        timing[ri, TM_STATE] = s[kn.S_STATE]
        timing[ri, T_CPU] = cpu1 - cpu0
        timing[ri, T_NOW] = now
        ctl[C_TIMING] = ri + 1
        if exit_code != EXIT_CHUNK:
            return exit_code
        if s[kn.S_EVENTS] != 0.0:
            return EXIT_EVENT


def new_ring_sets(max_rx: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(frames, fdata, fts, timing, trace) ring arrays, two sets each (leading axis)."""
    return (np.zeros((NSETS, FRAME_RING, FRC), dtype=np.int64),
            np.zeros((NSETS, FRAME_RING, 64), dtype=np.uint8), np.zeros((NSETS, FRAME_RING)),
            np.zeros((NSETS, TIMING_RING, TIMING_COLS)), np.zeros((NSETS, TRACE_RING, NCOL)))


# ---------------------------------------------------------------- the sockets (Python)

#: What to do where the kernel has no CAN (errno 97, EAFNOSUPPORT).
_NO_CAN_HINT = ("; this kernel has no CAN: run it under `bevhil vcan-run -- bevhil run ...` "
                "(docs/vcan.md), or use --interface virtual")

SOL_CAN_RAW = 101
CAN_RAW_FILTER = 1
CAN_RAW_FD_FRAMES = 5
SO_TIMESTAMPNS = 35


class _Iovec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.c_void_p),
                ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p),
                ("controllen", ctypes.c_size_t), ("flags", ctypes.c_int)]


class RawSocket:
    """A bus as a non-blocking socket carrying CAN frame records, with its recvmsg header.

    :meth:`open_can` opens a raw ``AF_CAN`` socket on *channel* with exact-id kernel
    filters, FD frames if asked and receive timestamps; :meth:`from_socket` wraps any
    connected record socket (the AF_UNIX pair of the benchmark and host tests).
    """

    def __init__(self, sock: socket.socket, channel: str, filters: Iterable[Mapping[str, Any]] = (),
                 fd: bool = False):
        self.sock = sock
        self.channel = channel
        self.filters = tuple(dict(f) for f in filters)
        self.fd = fd
        sock.setblocking(False)
        self.attach(np.zeros(CANFD_MTU, dtype=np.uint8), np.zeros(_CTLBUF, dtype=np.uint8))
        is_can = sock.family == getattr(socket, "AF_CAN", -1)
        self.channel_info = f"raw socketcan channel '{channel}'" if is_can else f"raw record socket {channel}"

    def attach(self, rxrow: np.ndarray, ctlrow: np.ndarray) -> None:
        """Receive into *rxrow* (72 bytes) with control messages in *ctlrow* (64 bytes):
        rows of the loop's arrays, which the caller keeps alive."""
        self.rxbuf, self.ctlbuf = rxrow, ctlrow
        self._iov = _Iovec(rxrow.ctypes.data, CANFD_MTU)
        self._hdr = _Msghdr(None, 0, ctypes.addressof(self._iov), 1, ctlrow.ctypes.data, _CTLBUF, 0)
        self.hdr_addr = ctypes.addressof(self._hdr)

    def fileno(self) -> int:
        return self.sock.fileno()

    @classmethod
    def open_can(cls, channel: str, filters: Iterable[Mapping[str, Any]] = (), fd: bool = False,
                 rcvbuf: int = 1 << 20) -> RawSocket:
        if not hasattr(socket, "AF_CAN"):
            raise BusError("bus socketcan: expected a Python with socket.AF_CAN, but this one has none")
        try:
            sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        except OSError as exc:
            hint = _NO_CAN_HINT if exc.errno == _errno.EAFNOSUPPORT else ""
            raise BusError(f"bus socketcan:{channel}: expected to open the interface, but got a raw "
                           f"CAN socket refused: {exc.strerror or exc}{hint}") from exc
        try:
            if filters:
                packed = b"".join(
                    struct.pack("=II", (f["can_id"] | (CAN_EFF_FLAG if f.get("extended") else 0)),
                                (f["can_mask"] | CAN_EFF_FLAG | CAN_RTR_FLAG) if not f.get("extended")
                                else (f["can_mask"] | CAN_EFF_FLAG))
                    for f in filters)
            else:
                packed = b""
            sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, packed)
            if fd:
                sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FD_FRAMES, 1)
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.bind((channel,))
        except OSError as exc:
            sock.close()
            raise BusError(f"bus socketcan:{channel}: expected to open the interface, but got "
                           f"{exc.strerror or exc}") from exc
        return cls(sock, channel, filters, fd)

    @classmethod
    def from_socket(cls, sock: socket.socket, name: str = "socketpair") -> RawSocket:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:
            pass
        return cls(sock, name)

    def reopen(self) -> RawSocket:
        """A new socket with the same settings (a deleted interface unbinds the old one)."""
        if self.sock.family != getattr(socket, "AF_CAN", -1):
            raise OSError(_errno.ENOTSUP, "only AF_CAN sockets can be reopened")
        socket.if_nametoindex(self.channel)  # OSError while the interface is missing
        return RawSocket.open_can(self.channel, self.filters, self.fd)

    def shutdown(self) -> None:
        try:
            self.sock.close()
        except OSError:  # pragma: no cover
            pass


def pack_frame(frame_id: int, data: bytes, *, extended: bool = False, fd: bool = False,
               brs: bool = False, rtr: bool = False) -> bytes:
    """A ``struct can_frame`` (16 bytes) or ``canfd_frame`` (72 bytes) record."""
    cid = frame_id | (CAN_EFF_FLAG if extended else 0) | (CAN_RTR_FLAG if rtr else 0)
    if fd:
        head = struct.pack("=IBBBB", cid, len(data), CANFD_FDF | (CANFD_BRS if brs else 0), 0, 0)
        return head + bytes(data).ljust(64, b"\0")
    return struct.pack("=IBBBB", cid, len(data), 0, 0, 0) + bytes(data).ljust(8, b"\0")


def unpack_frame(rec: bytes) -> tuple[int, bool, bool, bytes]:
    """(id, extended, fd, data) of a frame record."""
    cid, ln = struct.unpack_from("=IB", rec)
    ext = bool(cid & CAN_EFF_FLAG)
    fid = cid & (CAN_EFF_MASK if ext else 0x7FF)
    return fid, ext, len(rec) == CANFD_MTU, rec[8:8 + ln]



# the log writer's FRAME record (bevhil.rt.logwriter): HEAD <BI, FRAME_HEAD <dIBBB, data
_LW_FRAME = 1
_LW_EXT, _LW_RTR, _LW_ERR, _LW_FD, _LW_BRS, _LW_RX = 1, 2, 4, 8, 16, 64


@njit(nogil=True)
def pack_frames(frames, fdata, fts, count, chan_index, out):
    """Pack ring frames ``[0, count)`` as the log writer's FRAME records into *out*
    (uint8); returns the bytes written. Frames whose send failed are left out."""
    pos = 0
    written = 0
    stamps = fts.view(np.uint64)
    for i in range(count):
        if frames[i, FR_DIR] == 1 and frames[i, FR_ERRNO] != 0:
            continue
        ln = frames[i, FR_LEN]
        fl = frames[i, FR_FLAGS]
        lf = 0
        if fl & FL_EXT:
            lf |= _LW_EXT
        if fl & FL_RTR:
            lf |= _LW_RTR
        if fl & FL_ERR:
            lf |= _LW_ERR
        if fl & FL_FD:
            lf |= _LW_FD
        if fl & FL_BRS:
            lf |= _LW_BRS
        if frames[i, FR_DIR] == 0:
            lf |= _LW_RX
        body = 8 + 4 + 3 + ln
        out[pos] = _LW_FRAME
        for j in range(4):
            out[pos + 1 + j] = (body >> (8 * j)) & 0xFF
        bits = stamps[i]
        for j in range(8):
            out[pos + 5 + j] = (bits >> np.uint64(8 * j)) & np.uint64(0xFF)
        fid = frames[i, FR_ID]
        for j in range(4):
            out[pos + 13 + j] = (fid >> (8 * j)) & 0xFF
        out[pos + 17] = lf
        out[pos + 18] = chan_index[frames[i, FR_BUS]]
        out[pos + 19] = ln
        for j in range(ln):
            out[pos + 20 + j] = fdata[i, j]
        pos += 20 + ln
        written += 1
    return pos
