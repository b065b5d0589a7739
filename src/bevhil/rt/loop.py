"""``HilLoop``: the plant on a CAN bus in soft real time.

Lifecycle: **Init** (build codec, monitor and status senders; open the recorder; compile
the numba kernels with ``Plant.warm_up``) -> real-time settings -> ``READY=1`` to systemd ->
cycles until the duration is over or :meth:`HilLoop.request_stop` -> ``STOPPING=1``, the
recorder flushed and closed. The bus is opened by the caller (``canio.bus.open_bus``) and
handed in, so tests pass python-can's ``virtual`` bus or a fake one.

One cycle (deadline index ``k``, see :mod:`bevhil.rt.schedule`):

1. wait for the deadline (sleep, then spin ``loop.spin_s``); the previous cycle's timing
   row is completed with what the wait found (overrun, skipped) and committed;
2. drain received frames without blocking, at most ``loop.max_rx_per_cycle``: every one is
   logged; MotorCommand -> ``CommandMonitor.on_frame``; PlantControl -> applied only when
   ``control.plant_control_enabled`` (else counted in ``control_rejected``); any other id
   counted in ``rx_other``;
3. ``monitor.update(now)``; the effective command goes to the plant: in Running the last
   accepted command, in Ready, SafeState and Fault mode Off at zero torque;
4. ``plant.step()`` (not while paused); a rolled-back non-finite step enters **Fault**;
5. the status messages due on ``k`` (:mod:`bevhil.canio.tx`); the trace row when due;
   watchdog ping and ``STATUS=`` line; the recorder's flush tick;
6. the timing row (lateness, compute time, frames in/out, state).

PlantState: Init before the loop runs (nothing is sent then); Ready / Running / SafeState
from the command monitor (see docs/can-interface.md); Fault after a non-finite plant step
(zero torque, statuses keep being sent). The only way out of Fault is a PlantControl Reset
(with ``control.plant_control_enabled``), or restarting bevhil.

PlantStatus: the monitor's fault flags (``read_faults`` once per frame: latched events of
the window and the active CommandTimeout), Overrun latched since the previous PlantStatus,
BatteryLimit if ``plant flags & FLAG_BATTERY_ANY`` in any cycle since the previous
PlantStatus, LatenessMax = the largest wake lateness over the last ``loop.status_window_s``
of executed cycles in us (saturating at 65535), SimTime = plant time (s).

Bus faults (the interface goes down, is deleted, or its transmit queue is full) never stop
the loop. A failed receive, or a send failing with ENETDOWN, ENODEV, ENXIO or EBADF, marks
the bus **lost**: one error is logged, the cycles go on (the plant keeps integrating; with
no commands the monitor enters SafeState at the command timeout, so PlantStatus shows
SafeState and CommandTimeout once frames flow again), and every ``BUS_RETRY_S`` the bus is
opened again with the same settings and kernel filters (``canio.bus.reopener``; a deleted
interface unbinds a SocketCAN socket for good). ``BUS_OK_SENDS`` consecutive successful
sends end the loss (one warning; a lone success while the kernel takes an interface down,
or a frame left in the receive queue, does not). Other send errors (ENOBUFS: the queue is full;
python-can's "Transmit buffer full") are only counted. A PlantStatus that could not be sent
hands its latched flags to the next one, so each event still reaches the bus. meta.json
``loop``: ``bus_errors`` (failed receives by errno name), ``tx_errors`` and
``tx_errors_by_errno``, ``bus_faults`` (times lost), ``bus_reopens`` /
``bus_reopen_failures``, ``bus_lost_s``.
"""

from __future__ import annotations

import enum
import errno
import logging
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field

import can
import numpy as np

from bevhil.canio.codec import Codec
from bevhil.canio.command import CommandMonitor, Fault, MonitorState
from bevhil.canio.dbc import load_and_check
from bevhil.canio.dbcpath import resolve_dbc_path
from bevhil.canio.tx import TxScheduler, TxStatus, plant_providers
from bevhil.config import Config
from bevhil.plant import indices as ix
from bevhil.plant.plant import Plant
from bevhil.rt.clock import MonotonicClock
from bevhil.rt.realtime import RealtimeRequest, RealtimeResult, apply_realtime, restore
from bevhil.rt.schedule import Scheduler
from bevhil.rt.sdnotify import LoopStatus, Notifier, WatchdogPinger
from bevhil.sim.trace import NCOL, fill_trace_row

log = logging.getLogger(__name__)

__all__ = ["HilLoop", "LoopResult", "PlantState", "ControlCommand", "machine_facts"]


class PlantState(enum.IntEnum):
    """PlantState of PlantStatus (DBC value table)."""

    INIT = 0
    READY = 1
    RUNNING = 2
    SAFE_STATE = 3
    FAULT = 4


class ControlCommand(enum.IntEnum):
    """Command of PlantControl (DBC value table)."""

    NOOP = 0
    SET_GRADE = 1
    RELEASE_GRADE = 2
    SET_SOC = 3
    RESET = 4
    PAUSE = 5
    RESUME = 6


_MODE = {0: ix.MODE_OFF, 1: ix.MODE_TORQUE, 2: ix.MODE_SPEED}
_TIMEOUT = int(Fault.COMMAND_TIMEOUT)
_CHECKSUM = int(Fault.CHECKSUM_ERROR)
_COUNTER = int(Fault.COUNTER_ERROR)
_OOR = int(Fault.OUT_OF_RANGE)
_RUNNING = int(MonitorState.RUNNING)
#: Plant steps a cycle may add for deadlines the "skip" policy dropped (0.1 s at 1 kHz);
#: beyond that the plant's time falls behind the wall clock (``sim_time_lost_s``).
MAX_CATCHUP_STEPS = 100
_RAD_S_PER_RPM = 2.0 * math.pi / 60.0
#: Seconds between attempts to open the bus again while it is lost.
BUS_RETRY_S = 0.5
#: Consecutive successful sends that end a bus loss (about 25 ms of status traffic).
BUS_OK_SENDS = 10
#: errno values of a send that mean the interface is gone (down, deleted, socket closed).
_LOST_ERRNOS = frozenset((errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF))


def _errno_of(exc: BaseException) -> int | None:
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    if code is None and isinstance(exc.__cause__, OSError):
        code = exc.__cause__.errno
    return code


def _errno_name(code: int | None) -> str:
    if code is None:
        return "TX_BUFFER_FULL"  # python-can socketcan: the socket was not writable
    return errno.errorcode.get(code, f"errno {code}")


@dataclass
class LoopResult:
    """What a run did (also the ``loop`` part of meta.json)."""

    cycles: int = 0
    last_cycle: int = -1
    overruns: int = 0
    skipped: int = 0
    rx_frames: int = 0
    rx_other: int = 0
    rx_limit_hits: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    tx_errors_by_errno: dict = field(default_factory=dict)
    bus_errors: dict = field(default_factory=dict)
    bus_faults: int = 0
    bus_reopens: int = 0
    bus_reopen_failures: int = 0
    bus_lost_s: float = 0.0
    command_reasons: dict = field(default_factory=dict)
    control_applied: dict = field(default_factory=dict)
    control_rejected: int = 0
    nonfinite_steps: int = 0
    final_state: str = "INIT"
    sim_time_s: float = 0.0
    sim_time_lost_s: float = 0.0
    stop_reason: str = ""
    realtime: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def machine_facts() -> dict:
    import cantools
    import numba

    u = platform.uname()
    facts = {"hostname": u.node, "kernel": u.release, "kernel_version": u.version,
             "machine": u.machine, "cpu_count": os.cpu_count(),
             "python": sys.version.split()[0], "numba": numba.__version__,
             "numpy": np.__version__, "python_can": can.__version__,
             "cantools": cantools.__version__, "pid": os.getpid()}
    try:
        facts["cpus_allowed"] = sorted(os.sched_getaffinity(0))
    except OSError:  # pragma: no cover
        pass
    for key, path in (("cmdline", "/proc/cmdline"),
                      ("realtime_kernel", "/sys/kernel/realtime")):
        try:
            facts[key] = open(path).read().strip()
        except OSError:
            pass
    return facts


class HilLoop:
    """The real-time HIL loop.

    Parameters: ``cfg`` (validated :class:`Config`); ``bus`` (an open python-can bus; not
    closed here); keyword-only: ``clock`` (default :class:`MonotonicClock`), ``codec``
    (default: built from ``cfg.bus.dbc``), ``plant`` (default ``Plant(cfg, 1/rate_hz)``),
    ``recorder`` (a :class:`bevhil.rt.recorder.Recorder`, or None for no recording),
    ``notifier`` (default disabled), ``realtime`` (:class:`RealtimeRequest`; default from
    ``cfg.loop``), ``rate_hz`` (overrides ``loop.rate_hz``), ``duration_s`` (None: until
    :meth:`request_stop`), ``on_cycle`` (called as ``on_cycle(loop)`` at the end of each
    cycle's work, before its compute time is measured: tests use it to advance a manual
    clock or to inject frames), ``meta`` (extra entries for meta.json), ``reopen`` (a
    zero-argument callable that opens the bus again after a bus fault; default
    :func:`bevhil.canio.bus.reopener` of ``bus``, None for a bus ``open_bus`` did not open:
    then the loop waits for the same bus to work again).
    """

    def __init__(self, cfg: Config, bus: can.BusABC, *, clock=None, codec: Codec | None = None,
                 plant: Plant | None = None, recorder=None, notifier: Notifier | None = None,
                 realtime: RealtimeRequest | None = None, rate_hz: float | None = None,
                 duration_s: float | None = None, on_cycle=None, meta: dict | None = None,
                 reopen=None):
        self.cfg = cfg
        self.bus = bus
        self._bus_given = bus
        if reopen is None:
            from bevhil.canio.bus import reopener
            reopen = reopener(bus)
        self._reopen = reopen
        self._bus_name = str(getattr(bus, "channel_info", "") or type(bus).__name__)
        self._bus_lost = False
        self._bus_lost_at = 0.0
        self._bus_retry_at = math.inf
        self._bus_lost_reopens = 0
        self._bus_ok_sends = 0
        self.clock = clock if clock is not None else MonotonicClock()
        lp = cfg.loop
        self.rate_hz = float(rate_hz if rate_hz is not None else lp.rate_hz)
        if not 100.0 <= self.rate_hz <= 5000.0:
            from bevhil.errors import ConfigError
            raise ConfigError(f"loop rate: expected 100..5000 Hz, but got {self.rate_hz:g}")
        self.period = 1.0 / self.rate_hz
        if codec is None:
            path = resolve_dbc_path(cfg.bus.dbc, cfg.source)
            db, _ = load_and_check(path)
            codec = Codec(db)
        self.codec = codec
        self.plant = plant if plant is not None else Plant(cfg, self.period)
        self.recorder = recorder
        self.notifier = notifier if notifier is not None else Notifier.disabled()
        self.realtime_request = realtime if realtime is not None else RealtimeRequest(
            fifo_priority=lp.sched_fifo_priority, cpus=tuple(lp.cpu_affinity),
            lock_memory=lp.lock_memory, freeze_gc=lp.freeze_gc)
        self.duration_s = duration_s
        self.on_cycle = on_cycle
        self.extra_meta = dict(meta or {})
        self.monitor = CommandMonitor(codec, timeout_s=lp.command_timeout_s,
                                      recover_count=lp.recover_count,
                                      torque_limit_nm=lp.command_torque_limit_nm,
                                      speed_limit_rpm=lp.command_speed_limit_rpm)
        self.sched = Scheduler(self.clock, self.period, lp.spin_s, lp.overrun_policy)
        self.max_rx = int(lp.max_rx_per_cycle)
        self.cmd_id = codec.command_frame_id
        ctrl = codec.decoder("PlantControl", ("Command", "GradeValue", "SOCValue"))
        self._ctrl = ctrl
        self.ctrl_id = ctrl.frame_id
        self.rx_ids = (self.cmd_id, self.ctrl_id)
        self.tx_status = TxStatus()
        providers = plant_providers(self.plant.y, self.plant.x, self.tx_status)
        providers["PlantStatus"] = self._plant_status_values
        self.tx = TxScheduler(codec, self.period, providers, self._send)
        self.state = PlantState.INIT
        self.fault = False
        self.paused = False
        self.result = LoopResult()
        self._stop = False
        self._prepared = False
        self._overrun_latch = False
        self._batt_latch = False
        # flags of a PlantStatus whose send failed, shown by the next one (a bus fault
        # must not swallow the events a PlantStatus was carrying)
        self._ps_sent_flags = (0, False, False)
        self._ps_carry = (0, False, False)
        w = max(1, int(round(lp.status_window_s * self.rate_hz)))
        self._late_ring = np.zeros(w)
        self._ri = 0
        self.late_window_max = 0.0
        rec_rate = cfg.recording.trace_rate_hz
        self.trace_every = max(1, int(round(self.rate_hz / rec_rate)))
        self._trace_k = 0
        self._desired = math.nan
        self._control_counts = {c.name: 0 for c in ControlCommand}
        self._control_counts["UNKNOWN"] = 0
        self._row_open = False
        self._tx_n = 0
        self._time = time.time
        self._pinger: WatchdogPinger | None = None
        self._status: LoopStatus | None = None
        self.rt: RealtimeResult | None = None
        self._end_k = math.inf
        self._engaged = False

    # ---- control ----
    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop after the current cycle (safe from a signal handler)."""
        if not self._stop:
            self.result.stop_reason = reason
        self._stop = True

    @property
    def stopping(self) -> bool:
        return self._stop

    # ---- Init ----
    def prepare(self) -> None:
        """Init: compile kernels (numba), warm up encoders and the trace kernel, start the
        recorder. Idempotent."""
        if self._prepared:
            return
        self.notifier.extend_timeout(300.0)
        self.plant.warm_up()
        fill_trace_row(np.zeros((1, NCOL)), 0, self.plant.t, self.plant.x, self.plant.u,
                       math.nan, self.plant.y)
        for enc, provide in self.tx.entries:
            if provide is not self._plant_status_values:
                enc.encode(provide())
        if self.recorder is not None:
            self.recorder.start(self._meta_start())
        self._prepared = True

    def _meta_start(self) -> dict:
        from bevhil.config.load import to_dict

        return {"bevhil": {"version": _version(), "started_utc":
                           time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())},
                "config_source": self.cfg.source, "config": to_dict(self.cfg),
                "loop_settings": {"rate_hz": self.rate_hz, "period_s": self.period,
                                  "overrun_policy": self.sched.policy,
                                  "spin_s": self.sched.spin_s,
                                  "trace_every_cycles": self.trace_every,
                                  "duration_s": self.duration_s,
                                  "tx_schedule": [
                                      {"message": n, "frame_id": f, "every_cycles": e,
                                       "phase": p} for n, f, e, p in self.tx.schedule]},
                "bus": {"channel_info": str(getattr(self.bus, "channel_info", "")),
                        "class": type(self.bus).__name__},
                "machine": machine_facts(), **self.extra_meta}

    # ---- run ----
    def run(self) -> LoopResult:
        """Init, then cycles until the duration is over or a stop is requested."""
        self.prepare()
        res = self.result
        self.rt = apply_realtime(self.realtime_request)
        res.realtime = self.rt.to_dict()
        rec = self.recorder
        if rec is not None and rec.native_id and self.realtime_request.cpus:
            # the writer process keeps normal scheduling (a 1 MiB pipe buffers seconds of
            # frames) and stays off the loop's CPUs when there are others
            others = set(os.sched_getaffinity(rec.native_id)) - set(self.rt.cpus)
            if others:
                try:
                    os.sched_setaffinity(rec.native_id, others)
                    res.realtime["writer_cpus"] = sorted(others)
                except OSError as exc:
                    log.warning("recorder writer process: CPU affinity %s: %s",
                                sorted(others), exc)
        if self.recorder is not None:
            self.recorder.write_meta({"realtime": res.realtime})
        self._pinger = WatchdogPinger(self.notifier)
        self._status = LoopStatus(self.notifier, period=1.0)
        if self.duration_s is not None:
            self._end_k = int(round(self.duration_s * self.rate_hz))
        self.notifier.ready("running")
        sched = self.sched
        try:
            sched.start()
            self.monitor.reset(sched.t0)
            if self.recorder is not None:
                self.recorder.arm_flush(sched.t0)
            self.state = PlantState.READY
            cycle = self._cycle
            while not self._stop:
                cycle()
                if sched._next >= self._end_k:
                    if not res.stop_reason:
                        res.stop_reason = "duration"
                    break
        finally:
            self._finish()
        return res

    def _finish(self) -> None:
        res = self.result
        sched = self.sched
        if self._row_open and self.recorder is not None:
            self.recorder.timing.commit()
            self._row_open = False
        if self.rt is not None:
            restore(self.rt)
        self.notifier.stopping()
        res.cycles = sched.cycles
        res.last_cycle = sched.k
        res.overruns = sched.overruns
        res.skipped = sched.skipped
        res.command_reasons = self.monitor.counts
        res.control_applied = dict(self._control_counts)
        res.nonfinite_steps = self.plant.nonfinite_steps
        res.final_state = self.state.name
        res.sim_time_s = self.plant.t
        res.tx_frames = sum(self.tx.sent) - res.tx_errors  # sent = attempts
        if self._bus_lost:
            res.bus_lost_s += max(0.0, self.clock.now() - self._bus_lost_at)
        if self.bus is not self._bus_given:  # opened here after a bus fault: ours to close
            try:
                self.bus.shutdown()
            except Exception as exc:  # pragma: no cover
                log.warning("bus %s: shutdown failed: %s", self._bus_name, exc)
        if self.recorder is not None:
            self.recorder.stop({"loop": res.to_dict()})

    # ---- one cycle ----
    def _cycle(self) -> None:
        sched = self.sched
        late = sched.wait()
        now = sched.wake
        k = sched.k
        res = self.result
        rec = self.recorder
        if sched.overran:
            self._overrun_latch = True
        if self._row_open:
            tb = rec.timing
            row = tb.cur
            n = tb.n
            row[n, 6] = 1.0 if sched.overran else 0.0
            row[n, 7] = sched.skipped_now
            tb.commit()
            self._row_open = False
        # 2. receive
        recv = self.bus.recv
        monitor = self.monitor
        nrx = 0
        max_rx = self.max_rx
        cmd_id = self.cmd_id
        while nrx < max_rx:
            try:
                msg = recv(0.0)
            except (can.CanError, OSError) as exc:
                code = _errno_of(exc)
                name = _errno_name(code) if code is not None else type(exc).__name__
                be = res.bus_errors
                be[name] = be.get(name, 0) + 1
                self._on_bus_lost("receive", exc, now)
                break
            if msg is None:
                break
            nrx += 1
            if rec is not None:
                # SocketCAN flags frames made on this host as sent (on vcan that is all of
                # them); what the loop received is received in the CAN log
                msg.is_rx = True
                rec.frame(msg)
            fid = msg.arbitration_id
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                res.rx_other += 1
            elif fid == cmd_id:
                monitor.on_frame(msg.data, msg.dlc, now)
            elif fid == self.ctrl_id:
                self._on_control(msg, now)
            else:
                res.rx_other += 1
        else:
            res.rx_limit_hits += 1
        res.rx_frames += nrx
        if self._bus_lost:
            self._bus_tick(now)
        # 3. command
        mstate = monitor.update(now)
        plant = self.plant
        if self.fault:
            self.state = PlantState.FAULT
            plant.command(ix.MODE_OFF, 0.0, 0.0)
            self._desired = math.nan
        else:
            self.state = PlantState(int(mstate))
            if mstate == _RUNNING:
                if not self._engaged:
                    self._engaged = True
                    plant.start_terrain_clock()
                eff = monitor.effective
                plant.command(_MODE[eff.mode], eff.torque_nm, eff.speed_rpm * _RAD_S_PER_RPM)
                self._desired = (eff.speed_rpm * _RAD_S_PER_RPM * self._wheel
                                 if eff.mode == 2 else math.nan)
            else:
                plant.command(ix.MODE_OFF, 0.0, 0.0)
                self._desired = math.nan
        self.tx_status.echo = monitor.last_counter
        # 4. plant
        if not self.paused:
            x = plant.x
            pos0 = x[ix.X_POS]
            # deadlines the "skip" policy dropped still pass in the car: step the plant
            # once for each (at most MAX_CATCHUP_STEPS) so its time keeps to the wall clock
            n = sched.skipped_now
            if n > MAX_CATCHUP_STEPS:
                res.sim_time_lost_s += (n - MAX_CATCHUP_STEPS) * self.period
                n = MAX_CATCHUP_STEPS
            for _ in range(n + 1):
                if not plant.step():
                    if not self.fault:
                        log.error("plant step at t = %.6f s was non-finite and rolled back: "
                                  "Fault (zero torque); PlantControl Reset leaves it",
                                  plant.t)
                    self.fault = True
                    self.state = PlantState.FAULT
                    break
            self.tx_status.odometer_m += abs(x[ix.X_POS] - pos0)
            if int(plant.y[ix.Y_FLAGS]) & ix.FLAG_BATTERY_ANY:
                self._batt_latch = True
        ring = self._late_ring
        ring[self._ri] = late
        self._ri = (self._ri + 1) % ring.shape[0]
        # 5. transmit, record, notify
        self._tx_n = 0
        self.tx.run(k)
        ntx = self._tx_n
        if rec is not None:
            if k >= self._trace_k:
                tr = rec.trace
                fill_trace_row(tr.cur, tr.n, plant.t, plant.x, plant.u, self._desired, plant.y)
                tr.commit()
                every = self.trace_every
                self._trace_k = (k // every + 1) * every
            rec.tick(now)
        self._pinger.tick(now)
        st = self._status
        if now >= st._due:
            st.tick(now, self.state.name.lower(), plant.soc, float(ring.max()),
                    sched.overruns)
        if self.on_cycle is not None:
            self.on_cycle(self)
        # 6. timing row (committed at the next wait, which knows about an overrun)
        if rec is not None:
            end = self.clock.now()
            tb = rec.timing
            row = tb.cur
            n = tb.n
            row[n, 0] = k
            row[n, 1] = sched.due - sched.t0
            row[n, 2] = late
            row[n, 3] = end - now
            row[n, 4] = nrx
            row[n, 5] = ntx
            row[n, 6] = 0.0
            row[n, 7] = 0.0
            row[n, 8] = self.state
            self._row_open = True

    @property
    def _wheel(self) -> float:
        p = self.plant.p
        return p[ix.P_RADIUS] / p[ix.P_GEAR]

    def _send(self, enc, data: bytes) -> None:
        msg = can.Message(timestamp=self._time(), arbitration_id=enc.frame_id,
                          is_extended_id=False, is_rx=False, dlc=enc.dlc, data=data,
                          check=False)
        try:
            self.bus.send(msg, 0.0)
        except (can.CanError, OSError) as exc:
            res = self.result
            res.tx_errors += 1
            code = _errno_of(exc)
            name = _errno_name(code)
            by = res.tx_errors_by_errno
            by[name] = by.get(name, 0) + 1
            if enc.name == "PlantStatus":  # its latched flags go out with the next one
                self._ps_carry = self._ps_sent_flags
            self._bus_ok_sends = 0
            if code in _LOST_ERRNOS:
                self._on_bus_lost("send", exc, self.sched.wake)
            elif by[name] == 1:
                log.warning("bus %s: send of %s failed: %s; counting further %s failures "
                            "(never fatal)", self._bus_name, enc.name, exc, name)
            return
        if self._bus_lost:
            self._bus_ok_sends += 1
            if self._bus_ok_sends >= BUS_OK_SENDS:
                self._bus_back(self.sched.wake)
        self._tx_n += 1
        if self.recorder is not None:
            self.recorder.frame(msg)

    # ---- bus faults ----
    def _on_bus_lost(self, what: str, exc: BaseException, now: float) -> None:
        if self._bus_lost:
            return
        res = self.result
        self._bus_lost = True
        self._bus_lost_at = now
        self._bus_retry_at = now + BUS_RETRY_S
        self._bus_lost_reopens = 0
        self._bus_ok_sends = 0
        res.bus_faults += 1
        log.error("bus %s: %s failed: %s; bus lost at t = %.3f s: the plant keeps "
                  "integrating, safe state after the command timeout (%g s); reopening "
                  "every %g s", self._bus_name, what, exc, self.plant.t,
                  self.monitor.timeout_s, BUS_RETRY_S)

    def _bus_back(self, now: float) -> None:
        self._bus_lost = False
        self._bus_retry_at = math.inf
        lost = max(0.0, now - self._bus_lost_at)
        self.result.bus_lost_s += lost
        log.warning("bus %s: working again after %.3f s (%d reopen(s)); commands are "
                    "accepted after %d consecutive valid frames", self._bus_name, lost,
                    self._bus_lost_reopens, self.cfg.loop.recover_count)

    def _bus_tick(self, now: float) -> None:
        """While the bus is lost: open it again when due (unless sends work again)."""
        if self._bus_ok_sends or now < self._bus_retry_at or self._reopen is None:
            return
        self._bus_retry_at = now + BUS_RETRY_S
        res = self.result
        try:
            new = self._reopen()
        except Exception as exc:  # BusError from open_bus: the interface is still missing
            res.bus_reopen_failures += 1
            log.debug("bus %s: reopen failed: %s", self._bus_name, exc)
            return
        old = self.bus
        self.bus = new
        res.bus_reopens += 1
        self._bus_lost_reopens += 1
        try:  # also the caller's bus: its later shutdown() is then a no-op
            old.shutdown()
        except Exception:  # pragma: no cover - a dead socket may fail to close
            pass
        log.debug("bus %s: reopened (attempt %d)", self._bus_name, self._bus_lost_reopens)

    def _plant_status_values(self) -> list:
        cf, cov, cbl = self._ps_carry
        f = int(self.monitor.read_faults()) | cf
        ov = self._overrun_latch or cov
        bl = self._batt_latch or cbl
        self._overrun_latch = False
        self._batt_latch = False
        self._ps_carry = (0, False, False)
        self._ps_sent_flags = (f, ov, bl)
        late_us = float(self._late_ring.max()) * 1e6
        self.late_window_max = late_us * 1e-6
        return [int(self.state), 1 if f & _TIMEOUT else 0, 1 if f & _CHECKSUM else 0,
                1 if f & _COUNTER else 0, 1 if f & _OOR else 0, 1 if ov else 0,
                1 if bl else 0, late_us, self.plant.t]

    def _on_control(self, msg, now: float) -> None:
        if not self.cfg.control.plant_control_enabled:
            self.result.control_rejected += 1
            return
        if msg.dlc != self._ctrl.dlc:
            self.result.control_rejected += 1
            return
        cmd, grade_pct, soc_pct = self._ctrl.decode(msg.data)
        plant = self.plant
        try:
            c = ControlCommand(int(cmd))
        except ValueError:
            self._control_counts["UNKNOWN"] += 1
            self.result.control_rejected += 1
            return
        if c == ControlCommand.SET_GRADE:
            plant.set_grade_override(math.atan(grade_pct / 100.0))
        elif c == ControlCommand.RELEASE_GRADE:
            plant.set_grade_override(None)
        elif c == ControlCommand.SET_SOC:
            plant.set_soc(min(max(soc_pct / 100.0, 0.0), 1.0))
        elif c == ControlCommand.RESET:
            plant.reset()
            self._engaged = False
            self.tx_status.odometer_m = 0.0
            self.fault = False
            self.monitor.reset(now)
        elif c == ControlCommand.PAUSE:
            self.paused = True
        elif c == ControlCommand.RESUME:
            self.paused = False
        self._control_counts[c.name] += 1
        log.info("PlantControl %s applied at t = %.3f s", c.name, plant.t)

    # ---- live view (other threads may read it) ----
    def snapshot(self) -> dict:
        y = self.plant.y
        return {"state": self.state.name, "soc": self.plant.soc,
                "pack_v": float(y[ix.Y_PACK_V]), "pack_i": float(y[ix.Y_PACK_I]),
                "speed_kmh": float(y[ix.Y_SPEED]) * 3.6,
                "late_max_s": float(self._late_ring.max()),
                "overruns": self.sched.overruns, "k": self.sched.k}


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("bevhil")
    except Exception:  # pragma: no cover
        return "unknown"
