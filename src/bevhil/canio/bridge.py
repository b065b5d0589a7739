"""``PythonCanBridge``: the compiled loop on any python-can interface.

The raw fast path (:mod:`bevhil.rt.rawio`) waits, receives, runs the node cycle and sends
in one compiled ``nogil`` function on record sockets. For an interface that only
python-can can open (``virtual``, ``pcan``, ``kvaser``, ``udp_multicast``, socketcan with
``--python-can``, ...) the bridge gives the loop one end of an ``AF_UNIX``
``SOCK_SEQPACKET`` pair per bus and moves the frames between the other end and the
python-can bus on two threads of its own:

* **receive**: ``bus.recv`` -> one ``struct can_frame`` / ``canfd_frame`` record into the
  pair (the loop's receive timestamp is when the record was queued: the bridge's receive
  instant, microseconds after python-can's);
* **send**: a record from the pair -> ``can.Message`` -> ``bus.send(msg, 0.0)``.

So the loop thread never runs Python or takes the GIL; python-can's cost (a ``Message``
per frame, the virtual bus's ``deepcopy`` per receiver) is on the bridge's threads, and a
frame reaches the bus when the send thread gets the GIL (tens of microseconds on an idle
interpreter). The pair's kernel buffers are a few MiB: seconds of frames if a side lags.

Bus loss lives here (issue "The plant node", item 3): a failed receive or a send failing
with ENETDOWN/ENODEV/ENXIO/EBADF marks the bus lost in the bridge's
:class:`~bevhil.rt.buslink.BusLink` (the loop's counters, the same rules and log lines as
the python-can cycle); the receive thread opens the bus again every ``BUS_RETRY_S``
through *reopen* and both threads carry on with the new bus. The loop meanwhile runs on:
without commands its monitor reaches SafeState at the command timeout.

What differs from the in-Python cycle: the CAN log records frames as the loop handed them
to the bridge (the loop's order and times, as replay compares them; the bridge's hop is
not in it); a send the interface refused is counted (``tx_errors``,
``tx_errors_by_errno``; the first of each kind logged) but stays in the log, and the
node's "failed PlantStatus hands its latched flags on" does not see it. So that the log
cannot be read as if they went out, each run of consecutive failures (same errno) becomes
one event in events.jsonl at the end: bus, errno, count, first and last frame time
(:attr:`PythonCanBridge.tx_failed_runs`). A classic frame
that carries more than 8 data bytes (only a python-can ``Message`` built with
``check=False`` can) cannot be a ``struct can_frame``: it is counted in
:attr:`PythonCanBridge.rx_invalid` and not handed to the loop.
"""

from __future__ import annotations

import logging
import os
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

import can

from bevhil.rt.buslink import BusLink, errno_name, errno_of
from bevhil.rt.rawio import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_MTU,
    CAN_RTR_FLAG,
    CANFD_BRS,
    CANFD_FDF,
    CANFD_MTU,
    RawSocket,
)

if TYPE_CHECKING:  # annotations only: the loop imports this module
    from bevhil.rt.loop import LoopResult
    from bevhil.rt.recorder import Recorder

log = logging.getLogger(__name__)

__all__ = ["PythonCanBridge"]

#: seconds a bridge thread blocks at most before it looks at its stop flag
POLL_S = 0.05
#: kernel buffer of each end of the pair (bytes; SO_SNDBUFFORCE as root)
PAIR_BUFFER = 1 << 22
_HEAD = struct.Struct("=IBBBB")


def _big_buffers(sock: socket.socket, size: int) -> None:
    for force, plain in ((32, socket.SO_SNDBUF), (33, socket.SO_RCVBUF)):  # SO_*BUFFORCE
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, size)
        except OSError:
            try:
                sock.setsockopt(socket.SOL_SOCKET, plain, size)
            except OSError:  # pragma: no cover - the system's limit applies
                pass


class PythonCanBridge:
    """Moves frames between python-can *bus* and :attr:`loop_end`, the loop's socket.

    *name*: the bus's name in logs and in the loop's records; *result*: the loop's
    :class:`~bevhil.rt.loop.LoopResult` (counters); *reopen*: a zero-argument callable
    opening the bus again (:func:`bevhil.canio.bus.reopener`), None to wait for the same
    bus; *describe_loss*: what the plant does while the bus is lost (log text);
    *on_new_bus*: called with the new bus after a reopen. :meth:`start` starts the two
    threads, :meth:`stop` sends what the loop left in the pair and joins them.
    """

    def __init__(self, bus: can.BusABC, name: str, result: LoopResult, *,
                 reopen: Callable[[], can.BusABC] | None = None,
                 describe_loss: Callable[[], str] = lambda: "",
                 on_new_bus: Callable[[can.BusABC], object] | None = None, after_back: str = "",
                 recorder: Recorder | None = None):
        self.name = name
        self.recorder = recorder
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for s in (a, b):
            _big_buffers(s, PAIR_BUFFER)
        #: the loop's end (the compiled loop receives from and sends to it)
        self.loop_end = RawSocket.from_socket(a, name)
        self._sock = b
        #: the bus's loss, recovery and counters; ``link.bus`` is the bus in use (a new one
        #: after a reopen)
        self.link: BusLink[can.BusABC] = BusLink(
            bus, reopen, result, name=str(getattr(bus, "channel_info", "") or name),
            on_new_bus=on_new_bus, describe_loss=describe_loss)
        self.link.after_back = after_back
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        #: frames moved: received from the bus into the pair, sent from the pair to the bus
        self.rx_frames = 0
        self.tx_frames = 0
        #: classic frames with more than 8 data bytes (not handed to the loop)
        self.rx_invalid = 0
        #: times a received frame waited POLL_S for room in the pair (the loop behind)
        self.rx_waits = 0
        #: records from the loop that were not a frame record (16 or 72 bytes); 0 unless a
        #: third party writes into the pair
        self.tx_invalid = 0
        #: runs of consecutive failed sends: [errno name, count, first, last wall time (s)]
        self.tx_failed_runs: list[list] = []
        self._last_failed = False
        #: CPU time of each thread (s, CLOCK_THREAD_CPUTIME_ID), set when it ends
        self.cpu_s = {"rx": 0.0, "tx": 0.0}
        #: scheduling the threads take (:meth:`start`): SCHED_FIFO priority, CPUs
        self.fifo_priority = 0
        self.cpus: tuple[int, ...] = ()

    # ---- lifecycle ----
    def start(self, *, fifo_priority: int = 0, cpus: Iterable[int] = ()) -> PythonCanBridge:
        """Start the receive and send threads; with *fifo_priority* > 0 they run
        SCHED_FIFO at that priority (below the loop's), on *cpus* if given."""
        self.fifo_priority = int(fifo_priority)
        self.cpus = tuple(cpus)
        for role, body in (("rx", self._rx_body), ("tx", self._tx_body)):
            t = threading.Thread(target=body, name=f"bevhil-bridge-{role}-{self.name}",
                                 daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop both threads (the send thread first sends every record the loop left in
        the pair), close the pair. The bus is not closed (its owner does that), except
        one the bridge opened again after a loss (:meth:`finish`)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout_s)
            if t.is_alive():  # pragma: no cover - a python-can send that never returns
                log.error("bus %s: bridge thread %s did not stop within %g s", self.name,
                          t.name, timeout_s)
        self._threads = []
        self._sock.close()
        self.loop_end.shutdown()

    def finish(self, now: float) -> None:
        """The bus link's end of run (time lost, a reopened bus closed); the failed sends
        as events of the run (one a run of failures)."""
        with self._lock:
            self.link.finish(now)
        rec = self.recorder
        if rec is None:
            return
        for name, count, first, last in self.tx_failed_runs:
            rec.event(f"bus {self.name}: {count} frame(s) the plant sent could not be sent "
                      f"({name}) from {first:.6f} to {last:.6f}; the CAN log has them as the "
                      f"plant sent them", level="WARNING", source="bridge", t=last,
                      bridge={"bus": self.name, "errno": name, "frames": count,
                              "first_t": first, "last_t": last})

    @property
    def tx_failed(self) -> int:
        """Frames the bus refused (all runs)."""
        return sum(r[1] for r in self.tx_failed_runs)

    @property
    def bus(self) -> can.BusABC:
        """The python-can bus the threads use now (the link's: a new one after a reopen)."""
        return self.link.bus

    def _scheduling(self) -> None:
        if self.recorder is not None:  # this thread's log lines are run events too
            self.recorder.watch_thread(threading.get_ident())
        if self.fifo_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo_priority))
            except OSError as exc:
                log.debug("bus %s bridge: SCHED_FIFO %d: %s", self.name, self.fifo_priority, exc)
        if self.cpus:
            try:
                os.sched_setaffinity(0, self.cpus)
            except OSError as exc:
                log.debug("bus %s bridge: CPU affinity %s: %s", self.name, self.cpus, exc)

    # ---- receive: bus -> pair ----
    def _rx_body(self) -> None:
        self._scheduling()
        rec = bytearray(CANFD_MTU)
        view = memoryview(rec)
        sock = self._sock
        link = self.link
        stop = self._stop
        clock = time.monotonic
        try:
            while not stop.is_set():
                if link.lost:
                    with self._lock:
                        link.tick(clock())
                bus = self.bus
                try:
                    msg = bus.recv(POLL_S)
                except (can.CanError, OSError, ValueError) as exc:
                    # ValueError: a python-can bus whose socket was closed under it
                    with self._lock:
                        link.rx_failed(errno_of(exc), exc, clock())
                    stop.wait(min(POLL_S, 0.01))
                    continue
                if msg is None:
                    continue
                n = self._pack(msg, rec)
                if n == 0:
                    continue
                if not self._hand_over(sock, view[:n]):
                    return
                self.rx_frames += 1
        finally:
            self.cpu_s["rx"] = time.thread_time()

    def _hand_over(self, sock: socket.socket, rec: memoryview) -> bool:
        """One record into the pair; False when the run is over (the loop's end closed).
        A full pair (the loop more than seconds behind) keeps the frame and waits: the
        send times out every POLL_S (the send thread's timeout is the socket's) and is
        tried again until it goes or the bridge stops."""
        while True:
            try:
                sock.send(rec)
                return True
            except TimeoutError:
                self.rx_waits += 1
                if self._stop.is_set():
                    return False
            except OSError as exc:
                if not self._stop.is_set():
                    log.error("bus %s bridge: hand-over to the loop failed: %s", self.name, exc)
                return False

    def _pack(self, msg: can.Message, rec: bytearray) -> int:
        """*msg* as a frame record in *rec*; its size, 0 when it cannot be one."""
        data = msg.data
        nd = len(data)
        cid = msg.arbitration_id & (CAN_EFF_MASK if msg.is_extended_id else 0x7FF)
        if msg.is_extended_id:
            cid |= CAN_EFF_FLAG
        if msg.is_remote_frame:
            cid |= CAN_RTR_FLAG
        if msg.is_error_frame:
            cid |= CAN_ERR_FLAG
        if msg.is_fd:
            nd = min(nd, 64)
            _HEAD.pack_into(rec, 0, cid, nd, CANFD_FDF | (CANFD_BRS if msg.bitrate_switch else 0),
                            0, 0)
            size = CANFD_MTU
        else:
            if nd > 8:
                self.rx_invalid += 1
                if self.rx_invalid == 1:
                    log.warning("bus %s: a classic frame 0x%X with %d data bytes (expected at "
                                "most 8) was not handed to the plant; counting further ones",
                                self.name, msg.arbitration_id, nd)
                return 0
            # a DLC that claims more bytes than the frame carries: as long as what it
            # carries (the loop then counts WRONG_LENGTH), never stale bytes
            ln = min(msg.dlc, nd) if msg.dlc is not None else nd
            _HEAD.pack_into(rec, 0, cid, ln, 0, 0, 0)
            nd = ln
            size = CAN_MTU
        rec[8:8 + nd] = data[:nd]
        rec[8 + nd:size] = bytes(size - 8 - nd)
        return size

    # ---- send: pair -> bus ----
    def _tx_body(self) -> None:
        self._scheduling()
        buf = bytearray(CANFD_MTU + 1)
        sock = self._sock
        sock.settimeout(POLL_S)  # a blocking receive (GIL released), the stop flag each POLL_S
        recv_into = sock.recv_into
        stop = self._stop
        try:
            while True:
                try:
                    n = recv_into(buf)
                except TimeoutError:
                    if stop.is_set():
                        break
                    continue
                except OSError:  # the pair closed
                    return
                if n == 0:
                    return
                self._send(buf, n)
            # the loop has ended: what it left in the pair still goes out
            sock.setblocking(False)
            while True:
                try:
                    n = recv_into(buf)
                except OSError:  # empty (EAGAIN) or closed
                    return
                if n == 0:
                    return
                self._send(buf, n)
        finally:
            self.cpu_s["tx"] = time.thread_time()

    def _send(self, buf: bytearray, n: int) -> None:
        if n not in (CAN_MTU, CANFD_MTU):
            self.tx_invalid += 1
            return
        cid, ln, flags, _, _ = _HEAD.unpack_from(buf)
        ext = bool(cid & CAN_EFF_FLAG)
        fd = n == CANFD_MTU
        ln = min(ln, 64 if fd else 8)
        msg = can.Message(timestamp=time.time(),
                          arbitration_id=cid & (CAN_EFF_MASK if ext else 0x7FF),
                          is_extended_id=ext, is_fd=fd,
                          bitrate_switch=fd and bool(flags & CANFD_BRS), is_rx=False, dlc=ln,
                          data=bytes(buf[8:8 + ln]), check=False)
        now = time.monotonic()
        try:
            self.bus.send(msg, 0.0)
        except (can.CanError, OSError, ValueError) as exc:
            code = errno_of(exc)
            with self._lock:
                self.link.tx_failed(code, exc, now, hex(msg.arbitration_id))
            name = errno_name(code)
            runs = self.tx_failed_runs
            if runs and runs[-1][0] == name and self._last_failed:
                runs[-1][1] += 1
                runs[-1][3] = msg.timestamp
            else:
                runs.append([name, 1, msg.timestamp, msg.timestamp])
            self._last_failed = True
            return
        self._last_failed = False
        self.tx_frames += 1
        if self.link.lost:
            with self._lock:
                self.link.tx_ok(now)
