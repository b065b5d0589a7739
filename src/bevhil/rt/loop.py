"""``HilLoop``: the plant on a CAN bus in soft real time.

Lifecycle: **Init** (the mapping's tables and the plant node; open the recorder; compile
or load the numba kernels) -> real-time settings -> ``READY=1`` to systemd -> cycles until
the duration is over or :meth:`HilLoop.request_stop` -> ``STOPPING=1``, the recorder
flushed and closed. The bus is opened by the caller (``canio.bus.open_bus``) and handed
in, so tests pass python-can's ``virtual`` bus, a fake one or a raw socket.

One cycle (deadline index ``k``, see :mod:`bevhil.rt.schedule`), on every path (the
compiled loop of :mod:`bevhil.rt.rawio`, for raw sockets and behind
:mod:`bevhil.canio.bridge`; :meth:`HilLoop._cycle` inline):
1. wait for the deadline (sleep, then spin ``loop.spin_s``); the previous cycle's timing
   row is completed with what the wait found (overrun, skipped);
2. drain received frames without blocking, at most ``loop.max_rx_per_cycle``, into the
   node's frame records (every one is logged);
3. :func:`bevhil.node.kernel.node_cycle`: frame checks and E2E of each received frame
   (commands to the monitor, PlantControl applied only with
   ``control.plant_control_enabled``, other ids counted in ``rx_other``), the monitor's
   update, the plant step (not while paused; a rolled-back non-finite step enters
   **Fault**), the faults of the fault table, the status messages due on ``k``;
4. send them; the trace row when due; watchdog ping and ``STATUS=`` line; the recorder's
   flush tick (the shell thread, per ring set, on the compiled paths);
5. the timing row (lateness, compute time, frames in/out, state).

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

import logging
import math
import os
import platform
import sys
import threading
import time
from collections.abc import Callable
from collections.abc import Mapping as AbcMapping
from dataclasses import asdict, dataclass, field
from importlib.metadata import version
from typing import TYPE_CHECKING, Any, cast

import can
import cantools
import numba
import numpy as np

from bevhil.canio.bridge import PythonCanBridge
from bevhil.canio.bus import reopener
from bevhil.config import Config
from bevhil.config.load import to_dict
from bevhil.errors import ConfigError
from bevhil.faults.engine import FaultEngine
from bevhil.faults.scenario import read_scenario, resolve_scenario_path
from bevhil.faults.server import FaultServer
from bevhil.fmi.plant import open_fmu_plant
from bevhil.node import kernel as kn
from bevhil.node.mapping import Mapping, mapping_for
from bevhil.node.node import PlantNode
from bevhil.node.phases import ExternalPlantCycle
from bevhil.node.quantities import ControlCommand, PlantState
from bevhil.node.tables import FL_BRS, FL_ERR, FL_EXT, FL_FD, FL_RTR, build_tables
from bevhil.plant import indices as ix
from bevhil.rt import rawio
from bevhil.rt.buslink import BUS_OK_SENDS, BUS_RETRY_S, BusLink, errno_name, errno_of  # noqa: F401 (re-exported)
from bevhil.rt.clock import Clock, MonotonicClock
from bevhil.rt.realtime import RealtimeRequest, RealtimeResult, apply_realtime, restore
from bevhil.rt.schedule import Scheduler
from bevhil.rt.sdnotify import LoopStatus, Notifier, WatchdogPinger
from bevhil.rt.timing import TC
from bevhil.sim.plant import Plant
from bevhil.sim.trace import NCOL, fill_trace_row

if TYPE_CHECKING:  # annotations only
    from bevhil.rt.recorder import Recorder

log = logging.getLogger(__name__)

__all__ = ["HilLoop", "LoopResult", "PlantState", "ControlCommand", "machine_facts"]


_STATES = tuple(PlantState)



#: Plant steps a cycle may add for deadlines the "skip" policy dropped (0.1 s at 1 kHz);
#: beyond that the plant's time falls behind the wall clock (``sim_time_lost_s``).
MAX_CATCHUP_STEPS = 100
_T_CYCLE, _T_DUE, _T_LATE, _T_COMPUTE, _T_RX, _T_TX, _T_OVERRUN, _T_SKIPPED, _T_STATE = (
    TC[c] for c in ("cycle", "due_s", "late_s", "compute_s", "rx", "tx", "overrun", "skipped",
                    "state"))


@dataclass
class LoopResult:
    """What a run did (also the ``loop`` part of meta.json)."""

    cycles: int = 0
    last_cycle: int = -1
    overruns: int = 0
    skipped: int = 0
    rx_frames: int = 0
    rx_other: int = 0
    rx_error_frames: int = 0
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
    control_reasons: dict = field(default_factory=dict)
    tx_clamped: int = 0
    nonfinite_steps: int = 0
    final_state: str = "INIT"
    sim_time_s: float = 0.0
    sim_time_lost_s: float = 0.0
    stop_reason: str = ""
    realtime: dict = field(default_factory=dict)
    #: every fault of the run (bevhil.faults): kind, target, parameters, start and end
    faults: list = field(default_factory=list)
    #: what the faults did to frames: dropped, delayed, duplicated, rx ignored, ...
    fault_effects: dict = field(default_factory=dict)
    #: python-can buses behind the bridge (bevhil.canio.bridge), per bus: frames moved,
    #: invalid frames, the threads' CPU time (s); empty on the raw path and inline
    bridge: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def machine_facts() -> dict:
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


class _MonitorView:
    """The command monitor's figures, read from the node's state (the monitor itself is
    compiled: :mod:`bevhil.node.kernel`)."""

    def __init__(self, node: PlantNode, timeout_s: float):
        self._node = node
        self.timeout_s = timeout_s

    @property
    def counts(self) -> dict[str, int]:
        return self._node.counts

    @property
    def faults(self) -> int:
        return self._node.faults

    @property
    def last_counter(self) -> int:
        return self._node.last_counter


class HilLoop:
    """The real-time HIL loop: a Python shell around the compiled plant node.

    Parameters: ``cfg`` (validated :class:`Config`); ``bus`` (an open python-can bus; not
    closed here); keyword-only: ``clock`` (default :class:`MonotonicClock`), ``mapping``
    (default :func:`bevhil.node.mapping.mapping_for` ``cfg``: ``bus.mapping``, else bevhil's
    own mapping of ``bus.dbc``; the node encodes and checks through its tables), ``plant`` (default
    ``Plant(cfg, 1/rate_hz)``), ``buses`` (``{name: bus}`` for the mapping's other buses),
    ``recorder`` (a :class:`bevhil.rt.recorder.Recorder`, or None for no recording),
    ``notifier`` (default disabled), ``realtime`` (:class:`RealtimeRequest`; default from
    ``cfg.loop``), ``rate_hz`` (overrides ``loop.rate_hz``), ``duration_s`` (None: until
    :meth:`request_stop`), ``on_cycle`` (called as ``on_cycle(loop)``: on the inline
    python-can path at the end of each cycle's work, before its compute time is measured
    (tests use it to advance a manual clock or to inject frames); on the raw path and behind
    the bridge once per drained ring set (~10 ms), on the shell thread while the loop runs
    on), ``meta`` (extra entries for meta.json), ``reopen`` (a
    zero-argument callable that opens the bus again after a bus fault; default
    :func:`bevhil.canio.bus.reopener` of ``bus``, None for a bus ``open_bus`` did not open:
    then the loop waits for the same bus to work again).

    Which path runs: raw sockets (:class:`bevhil.rt.rawio.RawSocket`) -> the compiled loop;
    python-can buses -> the compiled loop behind a :class:`bevhil.canio.bridge.PythonCanBridge`
    each (``loop.python_can_path = "bridge"``, the default), or the cycle in Python
    (``"inline"``; always for an FMU plant and under a clock other than
    :class:`~bevhil.rt.clock.MonotonicClock`).
    """

    def __init__(self, cfg: Config, bus: can.BusABC | rawio.RawSocket, *, clock: Clock | None = None,
                 mapping: Mapping | None = None,
                 plant: Plant | None = None,
                 buses: AbcMapping[str, can.BusABC | rawio.RawSocket] | None = None,
                 recorder: Recorder | None = None, notifier: Notifier | None = None,
                 realtime: RealtimeRequest | None = None, rate_hz: float | None = None,
                 duration_s: float | None = None, on_cycle: Callable[[HilLoop], object] | None = None,
                 meta: dict | None = None,
                 reopen: Callable[[], can.BusABC | rawio.RawSocket] | None = None):
        self.cfg = cfg
        #: the bus in use (a new one after a reopen): python-can's, or a RawSocket
        self.bus: can.BusABC | rawio.RawSocket = bus
        self._bus_given = bus
        if reopen is None:
            reopen = bus.reopen if isinstance(bus, rawio.RawSocket) else reopener(bus)
        self._reopen = reopen
        self.clock = clock if clock is not None else MonotonicClock()
        lp = cfg.loop
        self.rate_hz = float(rate_hz if rate_hz is not None else lp.rate_hz)
        if not (math.isfinite(self.rate_hz) and 100.0 <= self.rate_hz <= 10000.0):
            raise ConfigError(f"loop rate: expected 100..10000 Hz, but got {self.rate_hz:g}")
        self.period = 1.0 / self.rate_hz
        self.mapping = mapping if mapping is not None else mapping_for(cfg)
        self.tables = build_tables(self.mapping, self.period)
        names = self.tables.bus_names
        extra = dict(buses or {})
        missing = [n for n in names[1:] if n not in extra]
        if missing:
            raise ConfigError(f"{self.mapping.source}: buses: expected an open bus for "
                              f"{', '.join(missing)}, but none was given")
        #: the buses in the mapping's order (index = the frame records' bus column): the
        #: python-can buses on the inline path, RawSockets on the compiled loop (the raw
        #: path's, or the bridges' ends of their pairs)
        self.bus_list: list[Any] = [bus] + [extra[n] for n in names[1:]]
        self._own_plant = plant is None
        self.plant = plant if plant is not None else _default_plant(cfg, self.period)
        #: a plant stepped from Python (an FMU plant, docs/fmi.md): the node's phases run
        #: around its step (bevhil.node.phases), on the python-can path only
        self.external = bool(getattr(self.plant, "external", False))
        self.recorder = recorder
        self.notifier = notifier if notifier is not None else Notifier.disabled()
        self.realtime_request = realtime if realtime is not None else RealtimeRequest(
            fifo_priority=lp.sched_fifo_priority, cpus=tuple(lp.cpu_affinity),
            lock_memory=lp.lock_memory, freeze_gc=lp.freeze_gc)
        self.duration_s = duration_s
        self.on_cycle = on_cycle
        self.extra_meta = dict(meta or {})
        w = max(1, int(round(lp.status_window_s * self.rate_hz)))
        self.node = PlantNode(self.tables, self.plant, cfg, max_rx=lp.max_rx_per_cycle,
                              max_catchup_steps=MAX_CATCHUP_STEPS, status_window_cycles=w)
        self.monitor = _MonitorView(self.node, float(self.node.par[kn.P_TIMEOUT]))
        #: the faults of this run (docs/faults.md): a scenario from the config is loaded
        #: here, PlantHarness.fault and the control socket apply through it
        self.faults = FaultEngine(self.node.flt, self.tables, self.mapping, self.period,
                                  recorder=recorder, external_plant=self.external)
        self._fault_server: FaultServer | None = None
        if cfg.faults.scenario:
            self._load_scenario(cfg.faults.scenario)
        self._node_cycle = ExternalPlantCycle(self.node) if self.external else self.node.cycle
        self.sched = Scheduler(self.clock, self.period, lp.spin_s, lp.overrun_policy)
        # Scheduler.warm (a dry plant step in the spin window) stays off on the python-can
        # path: its cold start is Python's own state, and the A/B in bench/bench_node.py
        # showed no gain for ~5,000 more instructions a cycle (docs/performance.md)
        self.max_rx = self.node.max_rx
        cmd = self.mapping.command
        self.cmd_id = cmd.frame_id
        self.ctrl_id = self.mapping.control.frame_id if self.mapping.control else None
        self.rx_ids = tuple(i for i in (self.cmd_id, self.ctrl_id) if i is not None)
        self.state = PlantState.INIT
        self.result = LoopResult()
        after_back = (f"; commands are accepted after {lp.recover_count} consecutive valid "
                      f"frames")
        #: python-can buses on the compiled loop (bevhil.canio.bridge): one bridge a bus;
        #: empty on the raw path and on the inline python-can path
        self.bridges: list[PythonCanBridge] = []
        if self._bridged(lp.python_can_path):
            # _bridged: python-can buses only, so reopen (theirs or the caller's) opens one
            pycan = cast("list[can.BusABC]", self.bus_list)
            reopen_main = cast("Callable[[], can.BusABC] | None", reopen)
            for i, b in enumerate(pycan):
                self.bridges.append(PythonCanBridge(
                    b, names[i], self.result, reopen=reopen_main if i == 0 else reopener(b),
                    describe_loss=self._loss_text, after_back=after_back,
                    on_new_bus=self._bridged_new_bus if i == 0 else None, recorder=recorder))
            self.bus_list = [br.loop_end for br in self.bridges]
            # the loop's end of the pair never fails: bus loss is the bridge's (its link)
            self.link = BusLink(self.bus_list[0], None, self.result, name=f"{names[0]} (pair)")
        else:
            self.link = BusLink(bus, reopen, self.result, on_new_bus=self._new_bus,
                                describe_loss=self._loss_text)
            self.link.after_back = after_back
        self._stop = False
        self._prepared = False
        rec_rate = cfg.recording.trace_rate_hz
        self.trace_every = max(1, int(round(self.rate_hz / rec_rate)))
        self._trace_k = 0
        self._row_open = False
        self._time = time.time
        self._pinger: WatchdogPinger | None = None
        self._status: LoopStatus | None = None
        self.rt: RealtimeResult | None = None
        self._end_k = math.inf
        # numpy's stubs give ndarray __buffer__ on Python 3.12+ only; it has the buffer protocol
        self._rx_view = memoryview(self.node.rx_data.reshape(-1))  # type: ignore[arg-type]
        self._tx_sent = 0
        #: set to a list to collect each cycle's thread CPU time (s, CLOCK_THREAD_CPUTIME_ID,
        #: from the wake-up to the end of the cycle's work; benchmarks)
        self.cycle_cpu: list | None = None
        #: the raw fast path: every bus is a raw socket (bevhil.rt.rawio)
        self.raw = all(isinstance(b, rawio.RawSocket) for b in self.bus_list)
        if self.raw and self.external:
            raise ConfigError("plant.fmu: expected a python-can bus for an FMU plant (it steps "
                              "from Python), but got raw SocketCAN sockets: use --python-can")
        if self.raw:
            self._raw_setup()
        log.info("I/O path: %s (%d bus%s)", self.io_path, len(self.bus_list),
                 "es" if len(self.bus_list) > 1 else "")
        #: frames the last cycle took in (their records: node.rx_meta[:last_nrx], with the
        #: message index and the reason each got, bevhil.node.kernel.R_MSG / R_REASON)
        self.last_nrx = 0

    def _bridged(self, mode: str) -> bool:
        """python-can buses go behind bridges: with ``loop.python_can_path = "bridge"``, a
        plant of the built-in kind and the wall clock (the compiled loop reads
        CLOCK_MONOTONIC itself; a ManualClock's cycles run in Python)."""
        if mode != "bridge" or self.external or type(self.clock) is not MonotonicClock:
            return False
        return not any(isinstance(b, rawio.RawSocket) for b in self.bus_list)

    @property
    def io_path(self) -> str:
        """Which path moves the frames: ``"raw"``, ``"python-can bridge"`` or
        ``"python-can inline"`` (meta.json ``bus.path``)."""
        if self.bridges:
            return "python-can bridge"
        return "raw" if self.raw else "python-can inline"

    @property
    def bus_links(self) -> list[BusLink]:
        """The link of each bus (loss, recovery, counters): the bridges' behind a bridge."""
        return [br.link for br in self.bridges] if self.bridges else [self.link]

    def _bridged_new_bus(self, new: can.BusABC) -> None:
        self.bus = new

    def _load_scenario(self, name: str) -> None:
        path = resolve_scenario_path(name, self.cfg.source)
        specs = read_scenario(path)
        defs = [self.faults.define(f, where=f"{path}: fault[{i}]") for i, f in enumerate(specs)]
        self.faults.load_scenario(defs)
        log.info("fault scenario %s: %d faults", path, len(defs))

    def _raw_setup(self) -> None:
        nb = len(self.bus_list)
        self._rxbuf = np.zeros((nb, rawio.CANFD_MTU), dtype=np.uint8)
        self._ctlbuf = np.zeros((nb, 64), dtype=np.uint8)
        for i, b in enumerate(self.bus_list):
            b.attach(self._rxbuf[i], self._ctlbuf[i])
        self._fds = np.array([b.fileno() for b in self.bus_list], dtype=np.int64)
        self._hdrs = np.array([b.hdr_addr for b in self.bus_list], dtype=np.int64)
        self._txbuf = np.zeros(rawio.CANFD_MTU, dtype=np.uint8)
        self._ts = np.zeros(2, dtype=np.int64)
        self._ctl = np.zeros(rawio.NCTL, dtype=np.int64)
        self._rings = rawio.new_ring_sets(self.max_rx)
        self._hand = np.zeros((rawio.NSETS, rawio.NH), dtype=np.int64)
        self._scratch = np.zeros_like(self.plant.buf)
        #: a dry plant step in the spin window before each deadline (warm caches;
        #: bevhil.node.kernel.warm); only where there is a spin window
        self.raw_warm = self.sched.spin_s > 0.0
        self._packed = np.zeros(rawio.FRAME_RING * 84, dtype=np.uint8)
        self._chan_index = np.zeros(nb, dtype=np.int64)

        #: cycles per ring set: about 10 ms (how often the shell gets a set to drain)
        self.raw_chunk = max(1, int(round(0.01 * self.rate_hz)))
        #: CPU time of the shell thread per drained set (s; None: not kept; benchmarks)
        self.shell_cpu: list | None = None

    def _new_bus(self, new: can.BusABC | rawio.RawSocket) -> None:
        self.bus = new
        self.bus_list[0] = new
        if self.raw and isinstance(new, rawio.RawSocket):  # the raw path reopens RawSockets
            new.attach(self._rxbuf[0], self._ctlbuf[0])
            self._fds[0] = new.fileno()
            self._hdrs[0] = new.hdr_addr

    def _loss_text(self) -> str:
        return (f" at t = {self.node.s[kn.S_T]:.3f} s: the plant keeps integrating, safe state after "
                f"the command timeout ({self.monitor.timeout_s:g} s)")

    @property
    def fault(self) -> bool:
        return self.node.fault

    @property
    def paused(self) -> bool:
        return self.node.paused

    @property
    def late_window_max(self) -> float:
        return self.node.late_window_max

    # ---- control ----
    def request_stop(self, reason: str = "stop requested") -> None:
        """Stop after the current cycle (safe from a signal handler)."""
        if not self._stop:
            self.result.stop_reason = reason
        self._stop = True
        if self.raw:
            self._ctl[rawio.C_STOP] = 1  # the compiled loop looks at it every cycle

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
        self.node.warm_up()
        if isinstance(self._node_cycle, ExternalPlantCycle):  # self.external
            self._node_cycle.warm_up()
        if self.raw:
            self._raw_warm_up()
        fill_trace_row(np.zeros((1, NCOL)), 0, self.plant.t, self.plant.x, self.plant.u,
                       math.nan, self.plant.y)
        if self.recorder is not None:
            self.recorder.start(self._meta_start())
            # circular at module level: bevhil.replay's engine builds HilLoops
            from bevhil.replay.capture import write_start  # noqa: PLC0415

            write_start(self)  # the replay record's copies and initial state (docs/replay.md)
        self._prepared = True

    def _meta_start(self) -> dict:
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
                                       "phase": p} for n, f, e, p in self.tables.schedule()]},
                "mapping": {"source": self.mapping.source, "dbc": self.mapping.dbc_path,
                            "buses": list(self.tables.bus_names)},
                "bus": {"channel_info": str(getattr(self.bus, "channel_info", "")),
                        "class": type(self.bus).__name__,
                        "path": self.io_path},
                "machine": machine_facts(), **self.extra_meta}

    # ---- run ----
    def run(self) -> LoopResult:
        """Init, then cycles until the duration is over or a stop is requested."""
        self.prepare()
        res = self.result
        self._caller_cpus = os.sched_getaffinity(0)  # before the loop's pinning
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
        sock = self.cfg.faults.control_socket
        if sock:
            self._fault_server = FaultServer(self.faults, sock).start()
        self.notifier.ready("running")
        sched = self.sched
        try:
            sched.start()
            self.node.reset_monitor(sched.t0)
            if self.recorder is not None:
                self.recorder.replay_start(sched.t0)
                self.recorder.arm_flush(sched.t0)
            self.state = PlantState.READY
            if self.raw:
                self._raw_run()
            else:
                cycle = self._cycle
                while not self._stop:
                    cycle()
                    if sched.next_index >= self._end_k:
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
        node = self.node
        nc = node.n
        res.command_reasons = node.counts
        res.control_applied = node.control_counts
        res.control_reasons = node.control_reasons
        res.control_rejected = int(nc[kn.N_CTRL_REJECTED])
        res.rx_other = int(nc[kn.N_OTHER])
        res.rx_error_frames = int(nc[kn.N_ERRFRAMES])
        res.tx_clamped = int(nc[kn.N_TX_CLAMPED])
        res.nonfinite_steps = int(nc[kn.N_NONFINITE_STEPS])
        self.plant.nonfinite_steps = res.nonfinite_steps
        res.sim_time_lost_s = float(node.s[kn.S_LOST_T])
        res.final_state = self.state.name
        self.plant.t = float(node.s[kn.S_T])
        res.sim_time_s = self.plant.t
        res.tx_frames = self._tx_sent
        self._stop_bridges()
        self.link.finish(self.clock.now())
        if self._fault_server is not None:
            self._fault_server.stop()
            self._fault_server = None
        self.faults.service()
        res.faults = self.faults.summary()
        res.fault_effects = {name: int(nc[i]) for name, i in (
            ("tx_dropped", kn.N_FX_DROPPED), ("tx_delayed", kn.N_FX_DELAYED),
            ("tx_delay_line_full", kn.N_FX_DELAY_FULL), ("tx_duplicated", kn.N_FX_DUPLICATED),
            ("rx_ignored", kn.N_FX_RX_IGNORED), ("tx_slots_full", kn.N_FX_TX_FULL))}
        if self._own_plant and self.external:
            self.plant.close()  # type: ignore[attr-defined]  # the FMU instance this loop opened
        if self.recorder is not None:
            self.recorder.stop({"loop": res.to_dict()})

    # ---- one cycle ----
    def _cycle(self) -> None:
        sched = self.sched
        late = sched.wait()
        rec = self.recorder
        if self._row_open:  # the wait's findings belong to the previous cycle's row
            assert rec is not None  # a row is open only while recording
            tb = rec.timing
            row = tb.cur
            n = tb.n
            row[n, _T_OVERRUN] = 1.0 if sched.overran else 0.0
            row[n, _T_SKIPPED] = sched.skipped_now
            tb.commit()
            self._row_open = False
        if sched.k >= self._end_k:  # dropped deadlines reached the end: no cycle past it
            sched.cycles -= 1  # the wait counted a cycle that does not run
            return
        cpu_list = self.cycle_cpu
        if cpu_list is not None:
            cpu0 = time.thread_time_ns()
        now = sched.wake
        k = sched.k
        res = self.result
        # 1. receive: frames into the node's records (python-can path)
        node = self.node
        meta = node.rx_meta
        view = self._rx_view
        nrx = 0
        max_rx = self.max_rx
        for bi, bus in enumerate(self.bus_list):
            recv = bus.recv
            while nrx < max_rx:
                try:
                    msg = recv(0.0)
                except (can.CanError, OSError) as exc:
                    if bi == 0:
                        self.link.rx_failed(errno_of(exc), exc, now)
                    else:
                        name = errno_name(errno_of(exc))
                        res.bus_errors[name] = res.bus_errors.get(name, 0) + 1
                    break
                if msg is None:
                    break
                if rec is not None:
                    # SocketCAN flags frames made on this host as sent (on vcan that is all
                    # of them); what the loop received is received in the CAN log
                    msg.is_rx = True
                    rec.frame(msg)
                data = msg.data
                nd = len(data)
                if nd > 64:
                    nd = 64
                meta[nrx, 0] = bi
                meta[nrx, 1] = msg.arbitration_id
                meta[nrx, 2] = ((FL_EXT if msg.is_extended_id else 0) | (FL_FD if msg.is_fd else 0)
                                | (FL_BRS if msg.bitrate_switch else 0)
                                | (FL_RTR if msg.is_remote_frame else 0)
                                | (FL_ERR if msg.is_error_frame else 0))
                # a classic frame whose DLC claims more bytes than it carries is as long as
                # what it carries (WRONG_LENGTH): never bytes left in the slot by another
                meta[nrx, 3] = nd if msg.is_fd else min(msg.dlc, nd)
                if nd:
                    off = nrx * 64
                    view[off:off + nd] = data[:nd]
                nrx += 1
            else:
                res.rx_limit_hits += 1
        res.rx_frames += nrx
        self.last_nrx = nrx
        if self.link.lost:
            self.link.tick(now)
        # 2. the compiled cycle: checks, monitor, PlantControl, plant, tx encoding
        ntx = self._node_cycle(nrx, now, k, sched.skipped_now, late, sched.overran)
        if rec is not None:
            rec.replay_cycle(k, now, meta, node.rx_data, nrx)
        self.state = _STATES[node.state]
        if node.s[kn.S_EVENTS] != 0.0:
            self._log_events(now)
        # 3. send
        if ntx:
            self._send_all(ntx)
        # 4. record, notify
        plant = self.plant
        if rec is not None:
            if k >= self._trace_k:
                tr = rec.trace
                fill_trace_row(tr.cur, tr.n, plant.t, plant.x, plant.u, node.desired_speed, plant.y)
                tr.commit()
                every = self.trace_every
                self._trace_k = (k // every + 1) * every
            rec.tick(now)
        assert self._pinger is not None and self._status is not None  # made by run()
        self._pinger.tick(now)
        st = self._status
        if st.due(now):
            st.tick(now, self.state.name.lower(), plant.soc, node.late_window_max,
                    sched.overruns)
        if self.on_cycle is not None:
            self.on_cycle(self)
        if cpu_list is not None:
            cpu_list.append((time.thread_time_ns() - cpu0) * 1e-9)
        # 5. timing row (committed at the next wait, which knows about an overrun)
        if rec is not None:
            end = self.clock.now()
            tb = rec.timing
            row = tb.cur
            n = tb.n
            row[n, _T_CYCLE] = k
            row[n, _T_DUE] = sched.due - sched.t0
            row[n, _T_LATE] = late
            row[n, _T_COMPUTE] = end - now
            row[n, _T_RX] = nrx
            row[n, _T_TX] = ntx
            row[n, _T_OVERRUN] = 0.0
            row[n, _T_SKIPPED] = 0.0
            row[n, _T_STATE] = node.state
            self._row_open = True

    # ---- the raw fast path ----
    # Two threads. The loop thread (started here; it inherits the real-time settings
    # apply_realtime gave the caller) runs rawio.raw_run, which returns only for what needs
    # Python: a stop, the end, a bus error, an event to log, full rings. The caller's thread
    # becomes the shell: with normal scheduling (off the loop's CPUs where there are others)
    # it drains the ring sets the loop hands over every ~10 ms into the recorder, the
    # benchmarks' lists, systemd's watchdog and status line, and on_cycle; Python's signal
    # handlers run there too (request_stop reaches the compiled loop through ctl).
    def _raw_call(self, ncycles: int, t0: float) -> int:
        node = self.node
        frames, fdata, fts, timing, trace = self._rings
        plant = self.plant
        ran: int = rawio.raw_run(
            node._args, self._fds, len(self.bus_list), self._hdrs, self._rxbuf, self._ctlbuf,
            self._txbuf, t0, self.period, self.sched.spin_s, self.max_rx, ncycles, self._ctl,
            self._hand, frames, fdata, fts, timing, trace, node.rx_meta, node.rx_data,
            node.tx_meta, node.tx_data, self._ts, plant.x, plant.u, plant.y,
            time.time() - time.monotonic(), self._scratch)
        return ran

    def _raw_warm_up(self) -> None:
        """Compile the raw loop (or load it) without touching any state: zero cycles."""
        ctl = self._ctl
        ctl[rawio.C_END_K] = 0
        self._raw_call(0, 0.0)
        rawio.hand_over(ctl, self._hand, self._rings[3], True)
        rawio.set_free(self._hand, 0)
        ctl[:] = 0
        self._hand[:] = 0
        rawio.pack_frames(self._rings[0][0], self._rings[1][0], self._rings[2][0], 0,
                          self._chan_index, self._packed)

    def _raw_run(self) -> None:
        ctl = self._ctl
        ctl[:] = 0
        self._hand[:] = 0
        ctl[rawio.C_END_K] = self._end_k if math.isfinite(self._end_k) else 2**62
        ctl[rawio.C_TRACE_EVERY] = self.trace_every
        ctl[rawio.C_POLICY_SKIP] = 1 if self.sched.policy == "skip" else 0
        ctl[rawio.C_STOP] = 1 if self._stop else 0
        ctl[rawio.C_WARM] = 1 if self.raw_warm else 0
        rec = self.recorder
        self._channel_names = [str(getattr(b, "channel", i)) for i, b in enumerate(self.bus_list)]
        if rec is not None:
            for i, name in enumerate(self._channel_names):
                self._chan_index[i] = rec.channel_index(name)
        self._drain_si, self._drain_seq = 0, 1
        self._rt_exc: BaseException | None = None
        self._rt_done = False
        self._rt_wake = threading.Event()
        thread = threading.Thread(target=self._raw_loop_body, name="bevhil-loop", daemon=True)
        thread.start()
        self.result.realtime["loop_thread"] = thread.native_id
        if self.bridges:
            self._start_bridges()
        self._shell_scheduling()
        clean = False
        try:
            poll = min(0.005, max(0.0005, 0.5 * self.raw_chunk * self.period))
            while not self._rt_done:
                self._rt_wake.wait(poll)
                self._rt_wake.clear()
                self._raw_drain_ready()
            clean = True
        finally:
            ctl[rawio.C_STOP] = 1
            while thread.is_alive():  # a second Ctrl-C must not leave it running
                try:
                    thread.join()
                except KeyboardInterrupt:
                    continue
            if self._rt_exc is None:
                # what the loop filled last, all rows; also after a Ctrl-C in the shell
                try:
                    self._raw_drain_ready()
                    if rawio.hand_over(ctl, self._hand, self._rings[3], True):
                        self._raw_drain_ready()
                except Exception as exc:
                    if clean:
                        raise
                    log.error("loop shell: the last ring sets were not drained: %s: %s",
                              type(exc).__name__, exc)
        if self._rt_exc is not None:
            raise self._rt_exc

    def _start_bridges(self) -> None:
        """The bridges' threads: SCHED_FIFO one below the loop's priority when the loop has
        SCHED_FIFO (a frame goes out as soon as the loop hands it over), on the shell's
        CPUs when the loop is pinned and there are others."""
        rt = self.rt
        prio = 0
        cpus: tuple[int, ...] = ()
        if rt is not None:
            if rt.scheduler == "SCHED_FIFO":
                prio = max(1, self.realtime_request.fifo_priority - 1)
            if self.realtime_request.cpus:
                cpus = tuple(sorted(set(self._caller_cpus) - set(rt.cpus)))
        for br in self.bridges:
            br.start(fifo_priority=prio, cpus=cpus)
        self.result.realtime["bridge"] = {"fifo_priority": prio, "cpus": list(cpus)}

    def _stop_bridges(self) -> None:
        res = self.result
        now = self.clock.now()
        for br in self.bridges:
            br.stop()
            br.finish(now)
            res.bridge[br.name] = {"rx_frames": br.rx_frames, "tx_frames": br.tx_frames,
                                   "rx_invalid": br.rx_invalid, "tx_invalid": br.tx_invalid,
                                   "tx_failed": br.tx_failed, "rx_waits": br.rx_waits,
                                   "rx_thread_cpu_s": br.cpu_s["rx"],
                                   "tx_thread_cpu_s": br.cpu_s["tx"]}

    def _shell_scheduling(self) -> None:
        """The shell thread (this one) leaves SCHED_FIFO and the loop's CPUs to the loop."""
        rt = self.rt
        if rt is None:
            return
        if rt.scheduler == "SCHED_FIFO":
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError as exc:  # pragma: no cover - lowering is always allowed
                log.warning("loop shell: normal scheduling: %s", exc)
        if self.realtime_request.cpus:
            try:  # of the CPUs the process was given (before the loop's pinning)
                others = set(self._caller_cpus) - set(rt.cpus)
                if others:
                    os.sched_setaffinity(0, others)
                    self.result.realtime["shell_cpus"] = sorted(others)
            except OSError as exc:
                log.debug("loop shell: CPU affinity: %s", exc)

    def _raw_loop_body(self) -> None:
        if self.recorder is not None:  # the loop thread's log lines are run events too
            self.recorder.watch_thread(threading.get_ident())
        try:
            self._raw_loop()
        except BaseException as exc:  # pragma: no cover - reported by run()
            self._rt_exc = exc
        finally:
            self._rt_done = True
            self._rt_wake.set()

    def _raw_loop(self) -> None:
        """The loop thread: compiled cycles; between two calls what needs it (rare)."""
        ctl = self._ctl
        t0 = self.sched.t0
        res = self.result
        while True:
            code = self._raw_call(self.raw_chunk, t0)
            if code == rawio.EXIT_END:
                if not res.stop_reason:
                    res.stop_reason = "duration"
                return
            if code == rawio.EXIT_STOP:
                return
            if code == rawio.EXIT_RING:  # both sets full: the shell was late
                self._rt_wake.set()
                while not rawio.hand_over(ctl, self._hand, self._rings[3], False):
                    if ctl[rawio.C_STOP] or self._stop:  # the shell stopped, or failed
                        return
                    time.sleep(0.0005)
                continue
            self._raw_exit(code)  # also when a stop is pending: its errors and events count
            if self._stop:
                return
            ctl[rawio.C_EACH] = 1 if self.link.lost else 0

    def _raw_exit(self, code: int) -> None:
        """A bus error, an event, or a chunk while a bus is lost: the frames of the set being
        filled that were not looked at yet tell which sends failed and which worked."""
        ctl = self._ctl
        now = self.clock.now()
        cur = int(ctl[rawio.C_SET])
        nf = int(ctl[rawio.C_FRAMES])
        if ctl[rawio.C_TXERR] or self.link.lost:
            self._raw_tx_results(self._rings[0][cur], int(ctl[rawio.C_TXSCAN]), nf, now)
        ctl[rawio.C_TXSCAN] = nf
        if self.node.s[kn.S_EVENTS] != 0.0:
            self._log_events(now)
        if code == rawio.EXIT_RXERR:
            self._raw_rx_error(int(ctl[rawio.C_ERRBUS]), int(ctl[rawio.C_ERRNO]), now)
        if self.link.lost:
            self.link.tick(now)
        if code == rawio.EXIT_CHUNK:  # one chunk at a time while a bus is lost
            rawio.hand_over(ctl, self._hand, self._rings[3], False)

    def _raw_drain_ready(self) -> None:
        hand = self._hand
        while rawio.seq_ready(hand, self._drain_si, self._drain_seq):
            si = self._drain_si
            if self.shell_cpu is not None:
                c0 = time.thread_time()
                self._raw_drain(si)
                self.shell_cpu.append(time.thread_time() - c0)
            else:
                self._raw_drain(si)
            rawio.release_set(hand, si)  # the loop may fill it again
            self._drain_si = 1 - si
            self._drain_seq += 1

    def _raw_drain(self, si: int) -> None:
        """One handed-over set: the scheduler's figures, rings to the recorder, systemd and
        the status line."""
        h = self._hand[si]
        sched = self.sched
        node = self.node
        res = self.result
        sched.k = int(h[rawio.H_K])
        sched.next_index = int(h[rawio.H_NEXT])
        sched.cycles = int(h[rawio.H_CYCLES])
        sched.overruns = int(h[rawio.H_OVERRUNS])
        sched.skipped = int(h[rawio.H_SKIPPED])
        self.plant.t = node.s[kn.S_T]
        self.state = _STATES[node.state]
        res.rx_frames = int(h[rawio.H_RXFRAMES])
        res.rx_limit_hits = int(h[rawio.H_LIMIT_HITS])
        self._tx_sent = int(h[rawio.H_TXFRAMES])
        frames, fdata, fts, timing, trace = (r[si] for r in self._rings)
        nf = int(h[rawio.H_NF])
        now = self.clock.now()
        rec = self.recorder
        if rec is not None and nf:
            nbytes = rawio.pack_frames(frames, fdata, fts, nf, self._chan_index, self._packed)
            count = nf - int(np.count_nonzero((frames[:nf, rawio.FR_DIR] == 1)
                                              & (frames[:nf, rawio.FR_ERRNO] != 0)))
            rec.frame_records(self._packed[:nbytes].tobytes(), count, self._channel_names)
        nt = int(h[rawio.H_NT])
        if rec is not None:
            rec.replay_ring(timing, nt, frames, fdata, nf, rawio.T_NOW)
        if nt:
            if rec is not None:
                rec.timing.extend(timing[:nt])
            if self.cycle_cpu is not None:
                self.cycle_cpu.extend(timing[:nt, rawio.T_CPU].tolist())
        if rec is not None:
            ntr = int(h[rawio.H_NTR])
            if ntr:
                rec.trace.extend(trace[:ntr])
            rec.tick(now)
        assert self._pinger is not None and self._status is not None  # made by run()
        self._pinger.tick(now)
        st = self._status
        if st.due(now):
            st.tick(now, self.state.name.lower(), self.plant.soc, node.late_window_max,
                    sched.overruns)
        if self.on_cycle is not None:
            self.on_cycle(self)

    def _raw_rx_error(self, bi: int, code: int, now: float) -> None:
        exc = OSError(code, os.strerror(code))
        if bi == 0:
            self.link.rx_failed(code, exc, now)
        else:
            name = errno_name(code)
            self.result.bus_errors[name] = self.result.bus_errors.get(name, 0) + 1

    def _raw_tx_results(self, frames: np.ndarray, start: int, nf: int, now: float) -> None:
        """Send results of frames ``[start, nf)``, in order: failures counted, successes end
        a loss."""
        self._ctl[rawio.C_TXERR] = 0
        link = self.link
        res = self.result
        for i in range(start, nf):
            if frames[i, rawio.FR_DIR] != 1:
                continue
            code = int(frames[i, rawio.FR_ERRNO])
            main = frames[i, rawio.FR_BUS] == 0
            if code == 0:
                if main:
                    link.tx_ok(now)
                continue
            if main:
                link.tx_failed(code, OSError(code, os.strerror(code)), now,
                               hex(int(frames[i, rawio.FR_ID])))
            else:
                res.tx_errors += 1
                name = errno_name(code)
                res.tx_errors_by_errno[name] = res.tx_errors_by_errno.get(name, 0) + 1

    def _log_events(self, now: float) -> None:
        node = self.node
        ev = node.take_events()
        if ev & (kn.EV_TIMEOUT | kn.EV_TIMEOUT_IDLE):
            # before the first command ever, the safe state is the plant's idle state: not a
            # warning (a silent ECU after commands were flowing is)
            level = logging.WARNING if ev & kn.EV_TIMEOUT else logging.INFO
            log.log(level, "%s timeout: no valid frame for %.3f s (now %.6f s): SafeState",
                    self.mapping.command.name, self.monitor.timeout_s, now)
        if ev & kn.EV_RECOVERED:
            log.info("%s recovered after %d valid frames", self.mapping.command.name,
                     self.cfg.loop.recover_count)
        if ev & kn.EV_NONFINITE:
            log.error("plant step at t = %.6f s was non-finite and rolled back: Fault (zero "
                      "torque); PlantControl Reset leaves it", self.node.s[kn.S_T])
        if ev & kn.EV_FAULT:
            self.faults.service()
        if ev & kn.EV_CONTROL:
            action = int(node.s[kn.S_LAST_ACTION])
            log.info("PlantControl %s applied at t = %.3f s", ControlCommand(action).name,
                     self.node.s[kn.S_T])

    @property
    def _wheel(self) -> float:
        p = self.plant.p
        wheel: float = p[ix.P_RADIUS] / p[ix.P_GEAR]
        return wheel

    def _send_all(self, ntx: int) -> None:
        node = self.node
        meta = node.tx_meta
        data = node.tx_data
        stamp = self._time()
        rec = self.recorder
        buses = self.bus_list
        for j in range(ntx):
            flags = int(meta[j, 2])
            nd = int(meta[j, 3])
            fd = bool(flags & FL_FD)
            msg = can.Message(timestamp=stamp, arbitration_id=int(meta[j, 1]),
                              is_extended_id=bool(flags & FL_EXT), is_fd=fd,
                              bitrate_switch=bool(flags & FL_BRS), is_rx=False, dlc=nd,
                              data=data[j, :nd].tobytes(), check=False)
            bi = int(meta[j, 0])
            try:
                buses[bi].send(msg, 0.0)
            except (can.CanError, OSError) as exc:
                self._send_failed(int(meta[j, 4]), exc, bi)
                continue
            if bi == 0:
                self.link.tx_ok(self.sched.wake)
            self._tx_sent += 1
            if rec is not None:
                rec.frame(msg)

    def _send_failed(self, m: int, exc: BaseException, bi: int) -> None:
        self.node.tx_failed(m)  # latched flags go out with the message's next frame
        if self.recorder is not None:
            t = self.tables.msg
            self.recorder.replay_tx_failed(self.sched.k, bi, int(t[m, kn.M_ID]),
                                           int(t[m, kn.M_FLAGS]))
        code = errno_of(exc)
        if bi == 0:
            self.link.tx_failed(code, exc, self.sched.wake, self.tables.names[m])
            return
        res = self.result
        res.tx_errors += 1
        name = errno_name(code)
        by = res.tx_errors_by_errno
        by[name] = by.get(name, 0) + 1
        if by[name] == 1:
            log.warning("bus %s: send of %s failed: %s; counting further failures",
                        self.tables.bus_names[bi], self.tables.names[m], exc)

    # ---- live view (other threads may read it) ----
    def snapshot(self) -> dict:
        y = self.plant.y
        return {"state": self.state.name, "soc": self.plant.soc,
                "pack_v": float(y[ix.Y_PACK_V]), "pack_i": float(y[ix.Y_PACK_I]),
                "speed_kmh": float(y[ix.Y_SPEED]) * 3.6,
                "late_max_s": self.node.late_window_max,
                "overruns": self.sched.overruns, "k": self.sched.k}


def _default_plant(cfg: Config, period: float) -> Plant:
    """The built-in plant, or the FMU of ``plant.fmu`` (fmpy is imported only then)."""
    if cfg.plant.fmu is None:
        return Plant(cfg, period)

    return open_fmu_plant(cfg, period)


def _version() -> str:
    try:

        return version("bevhil")
    except Exception:  # pragma: no cover
        return "unknown"
