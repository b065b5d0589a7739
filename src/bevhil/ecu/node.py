"""``EcuNode``: the reference ECU, an external CAN node that drives the plant.

It plays driver and vehicle controller. It knows only the bus, a **mapping** (which
message and signal of the DBC carries each plant input and output, :mod:`bevhil.node.mapping`;
default: bevhil's own mapping of the config's DBC) and its own calibration (the config's
``[driver]`` gains and the ``[vehicle]`` gear ratio and tyre radius); it never touches the
plant's objects, so it is the template of an external ECU. Frames are encoded and checked
by :class:`bevhil.node.codec.TableCodec`, the tables the plant itself runs on, so the node
talks to a plant on any mapping.

Phases (see docs/ecu.md):
1. **Wait**: listen until a frame carrying ``plant_state`` (bevhil's DBC: PlantStatus)
   says Ready, Running or SafeState (a plant nobody commands sits in SafeState with
   CommandTimeout: that is its idle state, the ECU's frames recover it). Init keeps
   waiting; Fault, or nothing within ``start_timeout_s``, ends the run with an error.
2. **Engage / run**: every ``period_s`` (default the DBC cycle of the mapping's command
   message, 10 ms for MotorCommand; 10 ms if the DBC gives none) on absolute deadlines
   (``due += period``; the clock is ``time.perf_counter_ns`` based and injectable) sample
   the drive cycle and the measured speed, run the speed PID, derate for the battery
   limits, send the command (mode torque, enable 1, torque_request in N*m; counter +1 and
   checksum filled in by the TableCodec), and record the row. Scenario time 0 is the first
   command. The plant is engaged at the first plant_state Running; until then (at most
   ``engage_timeout_s``) SafeState and Ready are tolerated, after it SafeState or Fault end
   the run with an error. No plant_state frame for ``lost_timeout_s`` is an error too.
3. **End**: at the scenario's end send ``disable_frames`` commands with enable 0 and zero
   torque, then return the :class:`EcuSummary`.

What it reads, from whichever tx messages of the mapping carry it (SI units): measured
speed ``motor_speed`` (rad/s) x tyre radius / gear ratio if mapped, else ``vehicle_speed``
(m/s; also used until the first motor_speed has arrived); ``plant_state`` and the six fault
flags (or ``faults``) for supervision; ``pack_current``, ``motor_torque``,
``max_discharge_current`` / ``max_charge_current`` for the derating (not mapped: no
derating); ``soc``, ``pack_voltage``, ``sim_time`` for the record; ``command_counter_echo``
for the echo latency (not mapped: no echoes). Motor speed is the quantity the offline driver
feeds its PID (no wheel slip in the model); on bevhil's DBC it is sent every 10 ms
(VehicleStatus every 20 ms) and its LSB, 0.5 rpm, is 0.0019 m/s here (VehicleSpeed: 0.01
km/h = 0.0028 m/s). Only frames whose checks pass (length, checksum, reserved bits, range:
``TableCodec.check``) are used; the others are counted by reason in
``EcuSummary.status_rejected``. The node reads and sends on the mapping's ``main`` bus only.

The PID is :func:`bevhil.sim.driver.driver_update` with :func:`~bevhil.sim.driver.driver_gains`
of the config, its sample time set to ``period_s``: the very controller ``bevhil simulate``
runs, so the closed loop over CAN reproduces the offline run. This is controller code, not
plant internals; a real ECU would carry its own copy (docs/ecu.md).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import threading
from dataclasses import dataclass, field

import can
import numpy as np

from bevhil.canio.dbc import load_dbc
from bevhil.config import Config
from bevhil.ecu.runlog import ECU_COL, ECU_COLUMNS, EcuRunLog
from bevhil.errors import BevhilError, ConfigError, ScenarioError
from bevhil.node import e2e as e2e_mod
from bevhil.node import quantities as q
from bevhil.node.codec import TableCodec
from bevhil.node.mapping import DEFAULT_BUS, Mapping, mapping_for
from bevhil.node.tables import B_LEN, FL_BRS, M_CTRB, M_E2E, M_FLAGS
from bevhil.rt.clock import Clock, MonotonicClock
from bevhil.sim.driver import D_KAW, D_PERIOD, NS, S_INT, driver_gains, driver_update
from bevhil.sim.scenarios import KIND_SPEED, Scenario, get_scenario

__all__ = ["EcuError", "EcuNode", "EcuSummary", "derate_factor", "FAULT_FLAGS", "STATE_NAMES"]

log = logging.getLogger(__name__)

#: Fault flags the summary counts (frames with the flag set), by their bevhil DBC names ...
FAULT_FLAGS = ("CommandTimeout", "ChecksumError", "CounterError", "OutOfRange", "Overrun",
               "BatteryLimit")
#: ... and the outputs that carry them (``faults`` carries all six as bits 0..5).
_FLAG_OUTPUTS = ("command_timeout", "checksum_error", "counter_error", "out_of_range",
                 "overrun", "battery_limit")
#: Display names of the plant states (canonical index = :data:`bevhil.node.quantities.PLANT_STATES`).
STATE_NAMES = ("Init", "Ready", "Running", "SafeState", "Fault")
S_INIT, S_READY, S_RUNNING, S_SAFE, S_FAULT = range(5)
_MODE_TORQUE = float(q.MODES.index("torque"))
#: Command period when the DBC gives the command message no GenMsgCycleTime, s.
DEFAULT_PERIOD_S = 0.010
#: Below these, the pack-current prediction of :func:`derate_factor` is not trusted.
MIN_TORQUE_NM = 1.0
MIN_CURRENT_A = 1.0


class EcuError(BevhilError):
    """The reference ECU could not finish its scenario: the plant never appeared, went to
    SafeState or Fault, or stopped sending its state."""


def derate_factor(torque_req_nm: float, pack_current_a: float, motor_torque_nm: float,
                  max_discharge_a: float, max_charge_a: float) -> float:
    """Factor in [0, 1] for the torque request so the pack current stays within the limits.

    The pack current is predicted linear in torque at the present speed, from the latest
    pair of measurements: ``I_pred = I_pack * T_req / T_motor`` (outputs pack_current, A,
    positive = discharge, and motor_torque, N*m). If ``I_pred`` exceeds ``max_discharge_a``
    (positive, discharge) or ``-max_charge_a`` (negative, charge), the factor is
    ``limit / |I_pred|``, else 1. With ``|T_motor| < MIN_TORQUE_NM`` or
    ``|I_pack| < MIN_CURRENT_A`` the ratio is not trusted: the factor is 1 unless the
    measured current itself is over its limit, then ``limit / |I_pack|``. NaN limits (none
    received yet, or not mapped) mean no derating.
    """
    i = pack_current_a
    if not math.isfinite(i):
        return 1.0
    if abs(motor_torque_nm) >= MIN_TORQUE_NM and abs(i) >= MIN_CURRENT_A:
        i_pred = i * torque_req_nm / motor_torque_nm
    else:
        i_pred = i
    if i_pred > 0.0:
        limit = max_discharge_a
    elif i_pred < 0.0:
        limit = max_charge_a
    else:
        return 1.0
    if not math.isfinite(limit):
        return 1.0
    mag = abs(i_pred)
    if mag <= limit:
        return 1.0
    return max(0.0, limit) / mag


@dataclass
class EcuSummary:
    """What one ECU run did. ``ok`` is False when it ended with :attr:`error`."""

    scenario: str = ""
    ok: bool = False
    error: str | None = None
    end_reason: str = ""              # "scenario end", "stopped", or the error's kind
    scenario_time_s: float = 0.0      # scenario time reached
    final_soc_pct: float = math.nan   # last soc received, percent (NaN: soc not mapped)
    initial_soc_pct: float = math.nan
    rms_speed_error_m_s: float = math.nan
    max_speed_error_m_s: float = math.nan
    commands_sent: int = 0            # command frames, disable frames included
    disable_frames: int = 0
    echoes: int = 0                   # commands whose counter came back in an echo
    echo_latency_mean_cycles: float = math.nan
    echo_latency_max_cycles: int = 0
    derated_cycles: int = 0
    late_cycles: int = 0              # cycles that woke after the next deadline had passed
    skipped_cycles: int = 0           # deadlines dropped after a late wake
    send_errors: int = 0
    plant_states_seen: dict = field(default_factory=dict)   # plant_state frames per state
    plant_faults: dict = field(default_factory=dict)        # frames per flag set
    frames_received: int = 0
    status_rejected: dict = field(default_factory=dict)     # plant frames failing checks, by reason

    @property
    def exit_code(self) -> int:
        return 0 if self.ok else 1

    @property
    def faults_total(self) -> int:
        return sum(self.plant_faults.values())

    def line(self) -> str:
        """One-line summary (the CLI prints it)."""
        faults = ", ".join(f"{k} {v}" for k, v in self.plant_faults.items() if v) or "none"
        lat = (f"{self.echo_latency_mean_cycles:.2f} mean / {self.echo_latency_max_cycles} max"
               if self.echoes else "-")
        return (f"{self.scenario}: {self.end_reason} at t = {self.scenario_time_s:.2f} s; "
                f"final SOC {self.final_soc_pct:.4f} %; RMS speed error "
                f"{self.rms_speed_error_m_s:.4f} m/s; commands {self.commands_sent}; "
                f"echoes {self.echoes} (latency {lat} cycles); derated "
                f"{self.derated_cycles}; late {self.late_cycles}; plant faults seen: {faults}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["exit_code"] = self.exit_code
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in d.items()}

    def raise_for_error(self) -> EcuSummary:
        if self.error:
            raise EcuError(self.error)
        return self


class _PlantView:
    """Latest decoded plant outputs (SI units; soc in percent), updated frame by frame."""

    __slots__ = ("motor_speed", "motor_torque_nm", "echo", "pack_v", "pack_i", "soc",
                 "vehicle_speed", "max_dis", "max_chg", "state", "sim_time", "flags",
                 "have_motor", "have_vehicle", "status_time", "status_frames")

    def __init__(self):
        self.motor_speed = 0.0       # rad/s
        self.motor_torque_nm = 0.0
        self.echo = -1
        self.pack_v = math.nan
        self.pack_i = math.nan
        self.soc = math.nan          # percent
        self.vehicle_speed = 0.0     # m/s
        self.max_dis = math.nan
        self.max_chg = math.nan
        self.state = -1              # canonical plant state (-1: none yet)
        self.sim_time = math.nan
        self.flags = [False] * len(FAULT_FLAGS)
        self.have_motor = False
        self.have_vehicle = False
        self.status_time = math.nan  # clock time of the last plant_state frame
        self.status_frames = 0


def _default_clock():
    return MonotonicClock()


@dataclass(frozen=True)
class _Plan:
    """What the node sends and reads, resolved from a mapping (see :func:`_plan`)."""

    command: str
    extended: bool
    fd: bool
    brs: bool
    state_message: str       # the first tx message carrying plant_state
    state_signal: str
    state_cycle_ms: float
    reads: tuple[str, ...]   # outputs mapped on the main bus


def _plan(mapping: Mapping) -> _Plan:
    """Check that *mapping* gives the ECU what it needs; ConfigError (one line) if not."""
    src = mapping.source
    cmd = mapping.command
    if cmd.bus != DEFAULT_BUS:
        raise ConfigError(f"{src}: command {cmd.name}.bus: expected {DEFAULT_BUS} (the ECU "
                          f"sends on the main bus only), but got {cmd.bus}")
    kinds = {b.quantity: b for b in cmd.bindings if b.quantity}
    tq = kinds.get("torque_request")
    if tq is None or tq.kind != "quantity":
        raise ConfigError(f"{src}: command {cmd.name}.signals.torque_request: expected a "
                          f"signal (the ECU commands torque), but got "
                          f"{'none' if tq is None else 'a constant'}")
    mode = kinds.get("mode")
    if mode is not None:
        torque = int(_MODE_TORQUE)
        ok = (mode.const == torque if mode.kind == "const"
              else any(c == torque for c, _ in mode.enum))
        if not ok:
            raise ConfigError(f"{src}: command {cmd.name}.signals.mode: expected a value for "
                              f"mode torque (the ECU commands torque), but got none")
    reads: list[str] = []
    state = None
    for m in mapping.tx:
        if m.bus != DEFAULT_BUS:
            continue
        for b in m.bindings:
            if b.kind != "quantity":
                continue
            if b.quantity not in reads:
                reads.append(b.quantity)
            if b.quantity == "plant_state" and state is None:
                state = (m.name, b.field.name, m.cycle_ms)
    if state is None:
        raise ConfigError(f"{src}: tx: expected a message on bus {DEFAULT_BUS} carrying "
                          f"plant_state (the ECU supervises the plant), but got none")
    if "motor_speed" not in reads and "vehicle_speed" not in reads:
        raise ConfigError(f"{src}: tx: expected a message on bus {DEFAULT_BUS} carrying "
                          f"motor_speed or vehicle_speed (the ECU's measured speed), but "
                          f"got none")
    return _Plan(cmd.name, cmd.extended, cmd.fd, cmd.brs, state[0], state[1], state[2],
                 tuple(reads))


def _command_period_s(mapping: Mapping) -> float:
    """The DBC's GenMsgCycleTime of the command message in s (:data:`DEFAULT_PERIOD_S` if none)."""

    try:
        ct = load_dbc(mapping.dbc_path).get_message_by_name(mapping.command.name).cycle_time
    except KeyError:  # pragma: no cover - the mapping was checked against this DBC
        ct = None
    return ct / 1000.0 if ct and ct > 0 and math.isfinite(ct) else DEFAULT_PERIOD_S


class EcuNode:
    """The reference ECU on an open python-can bus.

    ``EcuNode(cfg, scenario, bus, *, clock=None, mapping=None, codec=None, record_dir=None,
    start_timeout_s=5.0, engage_timeout_s=1.0, lost_timeout_s=1.0, period_s=None,
    disable_frames=5)``:
    - ``cfg``: :class:`Config` (``[driver]`` gains, ``[vehicle]`` gear and tyre radius,
      ``[bus]`` mapping or dbc, ``[loop] rate_hz``); ``scenario``: a :class:`Scenario` or a
      built-in name (speed cycles only); ``bus``: an open python-can bus on the mapping's
      main bus, not closed here (None is allowed until :meth:`run`: set ``node.bus``);
    - ``mapping``: a :class:`bevhil.node.mapping.Mapping` (default
      :func:`bevhil.node.mapping.mapping_for` ``cfg``: ``bus.mapping``, else bevhil's own
      mapping of ``bus.dbc``); ``codec``: a :class:`TableCodec` of it (built if None or of
      another mapping);
    - ``clock``: anything with ``now()`` and ``sleep_until(t)`` in seconds
      (:mod:`bevhil.rt.clock`; default :class:`~bevhil.rt.clock.MonotonicClock`);
    - ``period_s``: command period, default the DBC ``GenMsgCycleTime`` of the command;
    - ``record_dir``: where ``ecu.csv`` and ``ecu-summary.json`` go (None: no files; the
      in-memory :attr:`trace` is always kept).

    A mapping that lacks what the node needs (a torque_request signal, plant_state, a speed)
    raises :class:`ConfigError`. :meth:`run` blocks until the scenario is over, an error,
    or ``stop_event`` is set, and returns an :class:`EcuSummary` (errors are reported in it,
    not raised: the node can run on a thread; ``summary.raise_for_error()`` turns one into
    :class:`EcuError`).
    """

    def __init__(self, cfg: Config, scenario: Scenario | str, bus: can.BusABC | None, *,
                 clock: Clock | None = None, mapping: Mapping | None = None,
                 codec: TableCodec | None = None, record_dir: str | os.PathLike | None = None,
                 start_timeout_s: float = 5.0, engage_timeout_s: float = 1.0,
                 lost_timeout_s: float = 1.0, period_s: float | None = None,
                 disable_frames: int = 5):
        self.cfg = cfg
        sc = get_scenario(scenario, cfg.terrain.grade_index) if isinstance(scenario, str) \
            else scenario
        if sc.kind != KIND_SPEED:
            raise ScenarioError(f"scenario {sc.name!r}: expected a speed cycle for the ECU, "
                                f"but got a pack-current cycle")
        self.scenario = sc
        self.bus = bus
        self.clock = clock if clock is not None else _default_clock()
        if mapping is None:
            mapping = codec.tables.mapping if codec is not None else mapping_for(cfg)
        if codec is None or codec.tables.mapping is not mapping:
            codec = TableCodec(mapping, 1.0 / cfg.loop.rate_hz)
        self.mapping = mapping
        self.codec = codec
        self.plan = plan = _plan(mapping)
        self.period = float(period_s if period_s is not None else _command_period_s(mapping))
        if not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError(f"period_s: expected a number > 0, but got {period_s}")
        if abs(self.period - cfg.driver.period_s) > 1e-9:
            log.warning("ECU period %.4g s differs from [driver] period_s %.4g s: an offline "
                        "run needs driver_period_s=%.4g to compare", self.period,
                        cfg.driver.period_s, self.period)
        self.start_timeout_s = float(start_timeout_s)
        self.engage_timeout_s = float(engage_timeout_s)
        self.lost_timeout_s = float(lost_timeout_s)
        self.n_disable = int(disable_frames)
        self.record_dir = record_dir
        # calibration
        self.wheel_m_per_rad = cfg.vehicle.tire_radius_m / cfg.vehicle.gear_ratio
        self.gains = driver_gains(cfg)
        self.gains[D_PERIOD] = self.period
        self.pid_state = np.zeros(NS)
        self._cycle_t = np.ascontiguousarray(sc.cycle_t, dtype=np.float64)
        self._cycle_v = np.ascontiguousarray(sc.cycle_v, dtype=np.float64)
        self.n_cycles = int(math.ceil(sc.duration_s / self.period - 1e-9))
        # the command frame
        self.cmd_name = plan.command
        self.cmd_id = codec.frame_id(plan.command)
        t = codec.tables
        row = t.msg[codec.index(plan.command)]
        self.brs = bool(row[M_FLAGS] & FL_BRS)
        if row[M_CTRB] >= 0:
            mod = 1 << int(t.bind[row[M_CTRB], B_LEN])
            if row[M_E2E] >= 0 and t.e2e[row[M_E2E], e2e_mod.COL_CNT_LEN] > 0:
                mod = int(t.e2e[row[M_E2E], e2e_mod.COL_CNT_MOD])  # 15 for AUTOSAR P1
            self.has_counter = True
        else:
            mod, self.has_counter = 1, False
        self.counter_mod = mod
        self._cmd = {"torque_request": 0.0, "speed_request": 0.0, "mode": _MODE_TORQUE,
                     "enable": 1.0}
        #: the status frames read: (frame id, extended) -> message name
        self._rx = {(m.frame_id, m.extended): m.name for m in mapping.tx if m.bus == DEFAULT_BUS}
        self.rx_ids = tuple(fid for fid, _ in self._rx)
        self._reads_motor = "motor_speed" in plan.reads
        # run state
        self.view = _PlantView()
        self.counter = 0
        self._sent_k = np.full(mod, -1, dtype=np.int64)  # cycle each counter value went
        self._last_echo_k = -1
        self._echo_lat_sum = 0
        self._last_lat = -1
        self._flushed = 0
        self.trace = np.full((self.n_cycles + self.n_disable, len(ECU_COLUMNS)), np.nan)
        self.rows = 0
        self.summary = EcuSummary(scenario=sc.name)
        self._k = -1
        self._engaged = False
        self._sending = False
        # compile the kernels now (PID, encoder, frame check), not in the first cycle
        driver_update(0.0, 0.0, self.gains, np.zeros(NS))
        data = codec.encode(plan.command, {"enable": 0.0}, counter=0)
        codec.check(self.cmd_id, data, extended=plan.extended, fd=plan.fd)

    @staticmethod
    def status_ids(source: Mapping | TableCodec) -> tuple[int, ...]:
        """Frame ids the node reads: the tx messages on the main bus of a :class:`Mapping`
        or :class:`TableCodec`."""
        if isinstance(source, TableCodec):
            source = source.tables.mapping
        return tuple(m.frame_id for m in source.tx if m.bus == DEFAULT_BUS)

    @staticmethod
    def rx_filters(source: Mapping | TableCodec) -> list[dict]:
        """python-can ``can_filters`` (exact id, 11 or 29 bits) for what the node reads."""
        if isinstance(source, TableCodec):
            source = source.tables.mapping
        return [{"can_id": m.frame_id, "can_mask": 0x1FFFFFFF if m.extended else 0x7FF,
                 "extended": m.extended} for m in source.tx if m.bus == DEFAULT_BUS]

    @staticmethod
    def bus_fd(source: Mapping | TableCodec) -> bool:
        """Whether the main bus must be opened for CAN FD (a mapped FD message on it, or
        ``[buses.main] fd = true``)."""
        if isinstance(source, TableCodec):
            source = source.tables.mapping
        spec = source.buses.get(DEFAULT_BUS, {})
        if "fd" in spec:
            return bool(spec["fd"])
        return any(m.fd for m in source.messages if m.bus == DEFAULT_BUS)

    # ---- frames ----------------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        s = self.summary
        s.frames_received += 1
        if msg.is_error_frame or msg.is_remote_frame:
            return
        fid, ext = msg.arbitration_id, msg.is_extended_id
        if (fid, ext) not in self._rx:
            return
        _, reason, vals = self.codec.check(fid, msg.data, extended=ext, fd=msg.is_fd)
        if reason != "OK":
            s.status_rejected[reason] = s.status_rejected.get(reason, 0) + 1
            return
        v = self.view
        get = vals.get
        x = get("motor_speed")
        if x is not None:
            v.motor_speed = x
            v.have_motor = True
        x = get("vehicle_speed")
        if x is not None:
            v.vehicle_speed = x
            v.have_vehicle = True
        x = get("motor_torque")
        if x is not None:
            v.motor_torque_nm = x
        x = get("pack_voltage")
        if x is not None:
            v.pack_v = x
        x = get("pack_current")
        if x is not None:
            v.pack_i = x
        x = get("soc")
        if x is not None:
            v.soc = 100.0 * x
        x = get("max_discharge_current")
        if x is not None:
            v.max_dis = x
        x = get("max_charge_current")
        if x is not None:
            v.max_chg = x
        x = get("sim_time")
        if x is not None:
            v.sim_time = x
        x = get("command_counter_echo")
        if x is not None:
            v.echo = int(x)
            self._on_echo(v.echo)
        self._on_flags(vals)
        x = get("plant_state")
        if x is not None:
            v.state = int(x)
            v.status_time = self.clock.now()
            v.status_frames += 1
            name = self._state_name(v.state)
            s.plant_states_seen[name] = s.plant_states_seen.get(name, 0) + 1

    def _on_flags(self, vals: dict) -> None:
        """Latest fault flags; while sending, count the frames that carry each one set."""
        flags = self.view.flags
        seen = False
        bits = vals.get("faults")
        if bits is not None:
            b = int(bits)
            flags[:] = [bool(b >> i & 1) for i in range(len(FAULT_FLAGS))]
            seen = True
        for i, name in enumerate(_FLAG_OUTPUTS):
            x = vals.get(name)
            if x is not None:
                flags[i] = x != 0.0
                seen = True
        if not (seen and self._sending):
            return
        faults = self.summary.plant_faults
        for flag, on in zip(FAULT_FLAGS, flags):
            # CommandTimeout is the idle plant's normal flag until it is engaged
            if on and (self._engaged or flag != "CommandTimeout"):
                faults[flag] = faults.get(flag, 0) + 1

    @staticmethod
    def _state_name(state: int) -> str:
        return STATE_NAMES[state] if 0 <= state < len(STATE_NAMES) else str(state)

    def _on_echo(self, echo: int) -> None:
        """Map the echoed counter to the most recent cycle that sent it (latency below the
        counter's modulus)."""
        if not self._sending or not self.has_counter or not 0 <= echo < self.counter_mod:
            return
        k_sent = int(self._sent_k[echo])
        if k_sent < 0 or k_sent <= self._last_echo_k:
            return
        lat = self._k + 1 - k_sent  # arrived while waiting for cycle _k + 1
        self._last_echo_k = k_sent
        s = self.summary
        s.echoes += 1
        self._echo_lat_sum += lat
        if lat > s.echo_latency_max_cycles:
            s.echo_latency_max_cycles = lat
        self._last_lat = lat

    def _wait_until(self, due: float) -> None:
        """Receive and handle frames until ``due`` (absolute clock time)."""
        assert self.bus is not None  # given, or set before run() (bevhil ecu)
        clock, recv, on_frame = self.clock, self.bus.recv, self._on_frame
        while True:
            left = due - clock.now()
            if left <= 0.0:
                return
            msg = recv(left)
            if msg is None:
                clock.sleep_until(due)  # wall clock: the rest of a rounding; manual: jump
            else:
                on_frame(msg)

    def _drain(self) -> None:
        assert self.bus is not None  # given, or set before run() (bevhil ecu)
        recv = self.bus.recv
        while (msg := recv(0.0)) is not None:
            self._on_frame(msg)

    # ---- sending -----------------------------------------------------------------------
    def _send(self, torque: float, enable: int) -> int:
        counter = self.counter
        cmd = self._cmd
        cmd["torque_request"] = torque
        cmd["enable"] = float(enable)
        p = self.plan
        data = self.codec.encode(p.command, cmd, counter=counter)
        msg = can.Message(arbitration_id=self.cmd_id, data=data, is_extended_id=p.extended,
                          is_fd=p.fd, bitrate_switch=self.brs, dlc=len(data))
        assert self.bus is not None  # given, or set before run() (bevhil ecu)
        try:
            self.bus.send(msg, 0.005)
        except Exception as exc:  # can.CanError and backend errors: count, keep the cycle
            self.summary.send_errors += 1
            if self.summary.send_errors == 1:
                log.warning("%s send failed: %s; counting further failures", p.command, exc)
        self._sent_k[counter] = self._k
        self.counter = (counter + 1) % self.counter_mod
        self.summary.commands_sent += 1
        return counter

    # ---- run ---------------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None) -> EcuSummary:
        """Wait for the plant, run the scenario, disable, and return the summary."""
        rec = EcuRunLog(self.record_dir) if self.record_dir is not None else None
        s = self.summary
        try:
            err = self._wait_for_plant(stop_event)
            if err is None and not (stop_event is not None and stop_event.is_set()):
                err = self._run_cycles(stop_event, rec)
            elif err is None:
                s.end_reason = "stopped"
            if self._sending:
                self._disable(rec)
            if err is not None:
                s.error = err
                s.ok = False
            else:
                s.ok = True
        finally:
            self._finish(rec)
        return s

    def _fail(self, kind: str, message: str) -> str:
        self.summary.end_reason = kind
        log.info("%s", message)  # the caller reports it (the CLI as its one error line)
        return message

    def _wait_for_plant(self, stop_event: threading.Event | None) -> str | None:
        clock = self.clock
        v = self.view
        p = self.plan
        deadline = clock.now() + self.start_timeout_s
        ok = (S_READY, S_RUNNING, S_SAFE)
        while True:
            now = clock.now()
            if v.state in ok:
                log.info("plant present: %s %s, SimTime %.3f s", p.state_signal,
                         self._state_name(v.state), v.sim_time)
                return None
            if v.state == S_FAULT:
                return self._fail("plant fault", f"plant: expected {p.state_signal} Ready, "
                                  f"Running or SafeState before starting, but got Fault")
            if now >= deadline or (stop_event is not None and stop_event.is_set()):
                if stop_event is not None and stop_event.is_set():
                    return None
                got = (f"no {p.state_message} frame" if v.status_frames == 0 else
                       f"{p.state_signal} {self._state_name(v.state)}")
                return self._fail("no plant", f"plant: expected {p.state_message} with "
                                  f"{p.state_signal} Ready, Running or SafeState within "
                                  f"{self.start_timeout_s:g} s, but got {got}")
            self._wait_until(min(deadline, now + 0.05))

    def _run_cycles(self, stop_event: threading.Event | None, rec: EcuRunLog | None) -> str | None:
        clock = self.clock
        v = self.view
        s = self.summary
        p = self.plan
        T = self.trace
        C = ECU_COL
        period = self.period
        gains, pstate = self.gains, self.pid_state
        kaw, dt = gains[D_KAW], gains[D_PERIOD]
        ct, cv = self._cycle_t, self._cycle_v
        wheel = self.wheel_m_per_rad
        n = self.n_cycles
        self._sending = True
        self._drain()
        t0 = clock.now()
        due = t0
        k = 0
        err_sq = 0.0
        err_max = 0.0
        n_err = 0
        flushed = self._flushed
        s.initial_soc_pct = v.soc
        while k < n:
            self._wait_until(due)
            now = clock.now()
            late = now - due
            if late >= period:  # a stall: drop the deadlines that passed, keep the grid
                skip = int(late // period)
                s.late_cycles += 1
                s.skipped_cycles += skip
                k += skip
                due += skip * period
                if k >= n:
                    break
            self._k = k
            t = k * period
            # supervision
            st = v.state
            if st == S_RUNNING and not self._engaged:
                self._engaged = True
                log.info("plant engaged (Running) at t = %.3f s", t)
            if st == S_FAULT:
                return self._fail("plant fault", f"plant: expected {p.state_signal} Running, "
                                  f"but got Fault at t = {t:.2f} s")
            if self._engaged and st == S_SAFE:
                flags = [f for f, on in zip(FAULT_FLAGS, v.flags) if on]
                return self._fail("plant safe state", f"plant: expected {p.state_signal} "
                                  f"Running, but got SafeState at t = {t:.2f} s (flags: "
                                  f"{', '.join(flags) or 'none'})")
            if not self._engaged and t >= self.engage_timeout_s:
                return self._fail("plant not engaged", f"plant: expected {p.state_signal} "
                                  f"Running within {self.engage_timeout_s:g} s of the first "
                                  f"{p.command}, but got {self._state_name(st)}")
            if now - v.status_time > self.lost_timeout_s:
                return self._fail("plant lost", f"plant: expected {p.state_message} every "
                                  f"{p.state_cycle_ms:g} ms, but got none for "
                                  f"{now - v.status_time:.2f} s at t = {t:.2f} s")
            if stop_event is not None and stop_event.is_set():
                s.end_reason = "stopped"
                s.scenario_time_s = t
                return None
            # control
            v_des = float(np.interp(t, ct, cv))
            if v.have_motor:
                v_meas = v.motor_speed * wheel
            elif v.have_vehicle:
                v_meas = v.vehicle_speed
            else:
                v_meas = 0.0
            u = driver_update(v_des, v_meas, gains, pstate)
            f = derate_factor(u, v.pack_i, v.motor_torque_nm, v.max_dis, v.max_chg)
            u_cmd = u * f
            if f < 1.0:
                s.derated_cycles += 1
                # back-calculation for the derating too: the integral does not wind up
                pstate[S_INT] += dt * kaw * (u_cmd - u)
            counter = self._send(u_cmd, 1)
            e = v_des - v_meas
            err_sq += e * e
            err_max = max(err_max, abs(e))
            n_err += 1
            r = self.rows
            row = T[r]
            row[C["t_s"]] = t
            row[C["desired_speed_m_s"]] = v_des
            row[C["measured_speed_m_s"]] = v_meas
            row[C["torque_pid_nm"]] = u
            row[C["torque_request_nm"]] = u_cmd
            row[C["derate"]] = f
            row[C["enable"]] = 1
            row[C["alive_counter"]] = counter if self.has_counter else math.nan
            self._fill_view(row, late)
            self.rows = r + 1
            if rec is not None and self.rows - flushed >= 100:
                rec.write_rows(T[flushed:self.rows])
                flushed = self.rows
            self._flushed = flushed
            k += 1
            due += period
        self._flushed = flushed
        s.scenario_time_s = n * period
        s.end_reason = "scenario end"
        if n_err:
            s.rms_speed_error_m_s = math.sqrt(err_sq / n_err)
            s.max_speed_error_m_s = err_max
        # the SOC at the end of the scenario: statuses that arrive during the last period
        self._wait_until(due)
        s.final_soc_pct = v.soc
        return None

    def _fill_view(self, row: np.ndarray, late: float) -> None:
        v, C = self.view, ECU_COL
        row[C["pack_voltage_v"]] = v.pack_v
        row[C["pack_current_a"]] = v.pack_i
        row[C["soc_pct"]] = v.soc
        row[C["max_discharge_a"]] = v.max_dis
        row[C["max_charge_a"]] = v.max_chg
        row[C["motor_torque_nm"]] = v.motor_torque_nm
        row[C["plant_state"]] = v.state
        row[C["plant_sim_time_s"]] = v.sim_time
        row[C["echo"]] = v.echo
        row[C["echo_latency_cycles"]] = self._last_lat
        row[C["late_s"]] = late

    def _disable(self, rec: EcuRunLog | None) -> None:
        """``disable_frames`` commands with enable 0 and zero torque, on the same grid."""
        clock = self.clock
        due = clock.now()
        T, C = self.trace, ECU_COL
        for _ in range(self.n_disable):
            self._wait_until(due)
            self._k += 1
            counter = self._send(0.0, 0)
            self.summary.disable_frames += 1
            if self.rows < T.shape[0]:
                row = T[self.rows]
                row[C["t_s"]] = self._k * self.period
                row[C["torque_pid_nm"]] = 0.0
                row[C["torque_request_nm"]] = 0.0
                row[C["derate"]] = 1.0
                row[C["enable"]] = 0
                row[C["alive_counter"]] = counter if self.has_counter else math.nan
                self._fill_view(row, clock.now() - due)
                self.rows += 1
            due += self.period
        self._drain()
        if not math.isfinite(self.summary.final_soc_pct):
            self.summary.final_soc_pct = self.view.soc

    def _finish(self, rec: EcuRunLog | None) -> None:
        s = self.summary
        if s.echoes:
            s.echo_latency_mean_cycles = self._echo_lat_sum / s.echoes
        if not math.isfinite(s.final_soc_pct):
            s.final_soc_pct = self.view.soc
        if rec is not None:
            flushed = self._flushed
            if self.rows > flushed:
                rec.write_rows(self.trace[flushed:self.rows])
            rec.close(s.to_dict())

    # ---- results -----------------------------------------------------------------------
    def column(self, name: str) -> np.ndarray:
        """One column of the recorded rows (:data:`bevhil.ecu.runlog.ECU_COLUMNS`)."""
        return self.trace[:self.rows, ECU_COL[name]]
