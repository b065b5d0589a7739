"""``EcuNode``: the reference ECU, an external CAN node that drives the plant.

It plays driver and vehicle controller. It knows only the DBC, the bus and its own
calibration (the config's ``[driver]`` gains and the ``[vehicle]`` gear ratio and tyre
radius); it never touches the plant's objects, so it is the template of an external ECU.

Phases (see docs/ecu.md):

1. **Wait**: listen until a PlantStatus arrives whose PlantState is Ready, Running or
   SafeState (a plant nobody commands sits in SafeState with CommandTimeout: that is its
   idle state, the ECU's frames recover it). Init keeps waiting; Fault, or nothing within
   ``start_timeout_s``, ends the run with an error.
2. **Engage / run**: every ``period_s`` (10 ms, the DBC cycle of MotorCommand) on absolute
   deadlines (``due += period``; the clock is ``time.perf_counter_ns`` based and injectable)
   sample the drive cycle and the measured speed, run the speed PID, derate for the
   BatteryLimits, send MotorCommand (Torque, Enable 1, AliveCounter +1 mod 16, CRC by the
   Codec), and record the row. Scenario time 0 is the first command. The plant is engaged
   at the first PlantStatus that says Running; until then (at most ``engage_timeout_s``)
   SafeState and Ready are tolerated, after it SafeState or Fault end the run with an
   error. No PlantStatus for ``lost_timeout_s`` is an error too.
3. **End**: at the scenario's end send ``disable_frames`` commands with Enable 0 and zero
   torque, then return the :class:`EcuSummary`.

Measured speed: MotorStatus.MotorSpeed (rpm) x 2 pi / 60 x tyre radius / gear ratio. It is
the quantity the offline driver feeds its PID (motor speed through the gear, no wheel slip
in the model), it is sent every 10 ms (VehicleStatus every 20 ms) and its LSB, 0.5 rpm, is
0.0019 m/s here (VehicleSpeed: 0.01 km/h = 0.0028 m/s). VehicleStatus is used only until
the first MotorStatus has arrived.

The PID is :func:`bevhil.sim.driver.driver_update` with :func:`~bevhil.sim.driver.driver_gains`
of the config, its sample time set to ``period_s``: the very controller ``bevhil simulate``
runs, so the closed loop over CAN reproduces the offline run. This is controller code, not
plant internals; a real ECU would carry its own copy (docs/ecu.md).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from dataclasses import dataclass, field

import can
import numpy as np

from bevhil.canio.codec import Codec
from bevhil.config import Config
from bevhil.errors import BevhilError, ScenarioError
from bevhil.sim.driver import D_KAW, D_PERIOD, NS, S_INT, driver_gains, driver_update
from bevhil.sim.scenarios import KIND_SPEED, Scenario, get_scenario

from bevhil.ecu.recorder import ECU_COL, ECU_COLUMNS, EcuRecorder

__all__ = ["EcuError", "EcuNode", "EcuSummary", "derate_factor", "FAULT_FLAGS"]

log = logging.getLogger(__name__)

_RAD_S_PER_RPM = 2.0 * math.pi / 60.0
_COUNTER_MOD = 16
#: PlantStatus fault flags the summary counts (frames with the flag set).
_STATUS_MESSAGES = ("MotorStatus", "BatteryStatus", "VehicleStatus", "BatteryLimits",
                    "PlantStatus")
FAULT_FLAGS = ("CommandTimeout", "ChecksumError", "CounterError", "OutOfRange", "Overrun",
               "BatteryLimit")
#: Below these, the pack-current prediction of :func:`derate_factor` is not trusted.
MIN_TORQUE_NM = 1.0
MIN_CURRENT_A = 1.0


class EcuError(BevhilError):
    """The reference ECU could not finish its scenario: the plant never appeared, went to
    SafeState or Fault, or stopped sending PlantStatus."""


def derate_factor(torque_req_nm: float, pack_current_a: float, motor_torque_nm: float,
                  max_discharge_a: float, max_charge_a: float) -> float:
    """Factor in [0, 1] for the torque request so the pack current stays within the limits.

    The pack current is predicted linear in torque at the present speed, from the latest
    pair of measurements: ``I_pred = I_pack * T_req / T_motor`` (BatteryStatus.PackCurrent,
    MotorStatus.MotorTorque). If ``I_pred`` exceeds ``max_discharge_a`` (positive,
    discharge) or ``-max_charge_a`` (negative, charge), the factor is ``limit / |I_pred|``,
    else 1. With ``|T_motor| < MIN_TORQUE_NM`` or ``|I_pack| < MIN_CURRENT_A`` the ratio is
    not trusted: the factor is 1 unless the measured current itself is over its limit, then
    ``limit / |I_pack|``. NaN limits (none received yet) mean no derating.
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
    final_soc_pct: float = math.nan   # last BatteryStatus.SOC
    initial_soc_pct: float = math.nan
    rms_speed_error_m_s: float = math.nan
    max_speed_error_m_s: float = math.nan
    commands_sent: int = 0            # MotorCommand frames, disable frames included
    disable_frames: int = 0
    echoes: int = 0                   # commands whose AliveCounter came back in an echo
    echo_latency_mean_cycles: float = math.nan
    echo_latency_max_cycles: int = 0
    derated_cycles: int = 0
    late_cycles: int = 0              # cycles that woke after the next deadline had passed
    skipped_cycles: int = 0           # deadlines dropped after a late wake
    send_errors: int = 0
    plant_states_seen: dict = field(default_factory=dict)   # PlantStatus frames per state
    plant_faults: dict = field(default_factory=dict)        # PlantStatus frames per flag
    frames_received: int = 0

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
    """Latest decoded plant statuses (physical DBC units), updated frame by frame."""

    __slots__ = ("motor_speed_rpm", "motor_torque_nm", "echo", "pack_v", "pack_i", "soc",
                 "vehicle_speed_kmh", "max_dis", "max_chg", "state", "sim_time", "flags",
                 "have_motor", "have_vehicle", "status_time", "status_frames")

    def __init__(self):
        self.motor_speed_rpm = 0.0
        self.motor_torque_nm = 0.0
        self.echo = -1
        self.pack_v = math.nan
        self.pack_i = math.nan
        self.soc = math.nan
        self.vehicle_speed_kmh = 0.0
        self.max_dis = math.nan
        self.max_chg = math.nan
        self.state = -1
        self.sim_time = math.nan
        self.flags = ()
        self.have_motor = False
        self.have_vehicle = False
        self.status_time = math.nan  # clock time of the last PlantStatus
        self.status_frames = 0


def _default_clock():
    from bevhil.rt.clock import MonotonicClock

    return MonotonicClock()


class EcuNode:
    """The reference ECU on an open python-can bus.

    ``EcuNode(cfg, scenario, bus, *, clock=None, codec=None, record_dir=None,
    start_timeout_s=5.0, engage_timeout_s=1.0, lost_timeout_s=1.0, period_s=None,
    disable_frames=5)``:

    - ``cfg``: :class:`Config` (``[driver]`` gains, ``[vehicle]`` gear and tyre radius,
      ``[bus] dbc``); ``scenario``: a :class:`Scenario` or a built-in name (speed cycles
      only); ``bus``: an open python-can bus, not closed here;
    - ``clock``: anything with ``now()`` and ``sleep_until(t)`` in seconds
      (:mod:`bevhil.rt.clock`; default :class:`~bevhil.rt.clock.MonotonicClock`);
    - ``period_s``: command period, default the DBC ``GenMsgCycleTime`` of MotorCommand;
    - ``record_dir``: where ``ecu.csv`` and ``ecu-summary.json`` go (None: no files; the
      in-memory :attr:`trace` is always kept).

    :meth:`run` blocks until the scenario is over, an error, or ``stop_event`` is set, and
    returns an :class:`EcuSummary` (errors are reported in it, not raised: the node can run
    on a thread; call ``summary.raise_for_error()`` to turn one into :class:`EcuError`).
    """

    def __init__(self, cfg: Config, scenario: Scenario | str, bus, *, clock=None,
                 codec: Codec | None = None, record_dir=None, start_timeout_s: float = 5.0,
                 engage_timeout_s: float = 1.0, lost_timeout_s: float = 1.0,
                 period_s: float | None = None, disable_frames: int = 5):
        self.cfg = cfg
        sc = get_scenario(scenario, cfg.terrain.grade_index) if isinstance(scenario, str) \
            else scenario
        if sc.kind != KIND_SPEED:
            raise ScenarioError(f"scenario {sc.name!r}: expected a speed cycle for the ECU, "
                                f"but got a pack-current cycle")
        self.scenario = sc
        self.bus = bus
        self.clock = clock if clock is not None else _default_clock()
        if codec is None:
            from bevhil.canio.dbcpath import resolve_dbc_path

            codec = Codec.from_file(resolve_dbc_path(cfg.bus.dbc, cfg.source))
        self.codec = codec
        cyc = codec.cycle_times_ms.get("MotorCommand", 10)
        self.period = float(period_s if period_s is not None else cyc / 1000.0)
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
        # DBC tables, built once
        self.enc = codec.encoder("MotorCommand", ("TorqueRequest", "SpeedRequest",
                                                  "ControlMode", "Enable", "AliveCounter"))
        self.cmd_id = self.enc.frame_id
        dec = {name: codec.decoder(name, sigs) for name, sigs in (
            ("MotorStatus", ("MotorSpeed", "MotorTorque", "CommandCounterEcho")),
            ("BatteryStatus", ("PackVoltage", "PackCurrent", "SOC")),
            ("VehicleStatus", ("VehicleSpeed",)),
            ("BatteryLimits", ("MaxDischargeCurrent", "MaxChargeCurrent")),
            ("PlantStatus", ("PlantState", "SimTime") + FAULT_FLAGS),
        )}
        self._dec = dec
        self.rx_ids = tuple(d.frame_id for d in dec.values())
        self._id_motor = dec["MotorStatus"].frame_id
        self._id_batt = dec["BatteryStatus"].frame_id
        self._id_veh = dec["VehicleStatus"].frame_id
        self._id_lim = dec["BatteryLimits"].frame_id
        self._id_stat = dec["PlantStatus"].frame_id
        states = {label: int(v) for v, label in
                  dec["PlantStatus"].choices.get("PlantState", {}).items()}
        self._state_names = {v: k for k, v in states.items()}
        mode_of = {label: int(v) for v, label in
                   codec.command.choices.get("ControlMode", {}).items()}
        self.mode_torque = mode_of.get("Torque", 1)
        self.S_INIT = states.get("Init", 0)
        self.S_READY = states.get("Ready", 1)
        self.S_RUNNING = states.get("Running", 2)
        self.S_SAFE = states.get("SafeState", 3)
        self.S_FAULT = states.get("Fault", 4)
        # run state
        self.view = _PlantView()
        self.counter = 0
        self._sent_k = np.full(_COUNTER_MOD, -1, dtype=np.int64)  # cycle each counter went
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
        self._t_first_cmd = math.nan
        # compile the PID kernel now, not in the first cycle
        driver_update(0.0, 0.0, self.gains, np.zeros(NS))

    @staticmethod
    def status_ids(codec: Codec) -> tuple[int, ...]:
        """Frame ids the node reads (kernel receive filters on socketcan)."""
        return tuple(codec.decoder(n).frame_id for n in _STATUS_MESSAGES)

    # ---- frames ----------------------------------------------------------------------
    def _on_frame(self, msg) -> None:
        s = self.summary
        s.frames_received += 1
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return
        fid = msg.arbitration_id
        v = self.view
        if fid == self._id_motor:
            v.motor_speed_rpm, v.motor_torque_nm, echo = self._dec["MotorStatus"].decode(msg.data)
            v.have_motor = True
            v.echo = echo
            self._on_echo(int(echo))
        elif fid == self._id_batt:
            v.pack_v, v.pack_i, v.soc = self._dec["BatteryStatus"].decode(msg.data)
        elif fid == self._id_veh:
            v.vehicle_speed_kmh = self._dec["VehicleStatus"].decode(msg.data)[0]
            v.have_vehicle = True
        elif fid == self._id_lim:
            v.max_dis, v.max_chg = self._dec["BatteryLimits"].decode(msg.data)
        elif fid == self._id_stat:
            vals = self._dec["PlantStatus"].decode(msg.data)
            v.state = int(vals[0])
            v.sim_time = vals[1]
            v.flags = vals[2:]
            v.status_time = self.clock.now()
            v.status_frames += 1
            name = self._state_names.get(v.state, str(v.state))
            s.plant_states_seen[name] = s.plant_states_seen.get(name, 0) + 1
            if self._sending:
                for flag, on in zip(FAULT_FLAGS, v.flags):
                    # CommandTimeout is the idle plant's normal flag until it is engaged
                    if on and (self._engaged or flag != "CommandTimeout"):
                        s.plant_faults[flag] = s.plant_faults.get(flag, 0) + 1

    def _on_echo(self, echo: int) -> None:
        """Map the echoed counter to the most recent cycle that sent it (latency <= 15)."""
        if not self._sending or not 0 <= echo < _COUNTER_MOD:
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
        recv = self.bus.recv
        while (msg := recv(0.0)) is not None:
            self._on_frame(msg)

    # ---- sending -----------------------------------------------------------------------
    def _send(self, torque: float, enable: int) -> int:
        counter = self.counter
        data = self.enc.encode([torque, 0.0, self.mode_torque, enable, counter])
        msg = can.Message(arbitration_id=self.cmd_id, data=data, is_extended_id=False,
                          dlc=len(data))
        try:
            self.bus.send(msg, 0.005)
        except Exception as exc:  # can.CanError and backend errors: count, keep the cycle
            self.summary.send_errors += 1
            if self.summary.send_errors == 1:
                log.warning("MotorCommand send failed: %s; counting further failures", exc)
        self._sent_k[counter] = self._k
        self.counter = (counter + 1) % _COUNTER_MOD
        self.summary.commands_sent += 1
        return counter

    # ---- run ---------------------------------------------------------------------------
    def run(self, stop_event: threading.Event | None = None) -> EcuSummary:
        """Wait for the plant, run the scenario, disable, and return the summary."""
        rec = EcuRecorder(self.record_dir) if self.record_dir is not None else None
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

    def _wait_for_plant(self, stop_event) -> str | None:
        clock = self.clock
        v = self.view
        deadline = clock.now() + self.start_timeout_s
        ok = (self.S_READY, self.S_RUNNING, self.S_SAFE)
        while True:
            now = clock.now()
            if v.state in ok:
                log.info("plant present: PlantState %s, SimTime %.3f s",
                         self._state_names.get(v.state, v.state), v.sim_time)
                return None
            if v.state == self.S_FAULT:
                return self._fail("plant fault", "plant: expected PlantState Ready, Running "
                                  "or SafeState before starting, but got Fault")
            if now >= deadline or (stop_event is not None and stop_event.is_set()):
                if stop_event is not None and stop_event.is_set():
                    return None
                got = ("no PlantStatus frame" if v.status_frames == 0 else
                       f"PlantState {self._state_names.get(v.state, v.state)}")
                return self._fail("no plant", f"plant: expected PlantStatus with PlantState "
                                  f"Ready, Running or SafeState within "
                                  f"{self.start_timeout_s:g} s, but got {got}")
            self._wait_until(min(deadline, now + 0.05))

    def _run_cycles(self, stop_event, rec) -> str | None:
        clock = self.clock
        v = self.view
        s = self.summary
        T = self.trace
        C = ECU_COL
        period = self.period
        gains, pstate = self.gains, self.pid_state
        kaw, dt = gains[D_KAW], gains[D_PERIOD]
        ct, cv = self._cycle_t, self._cycle_v
        wheel = self.wheel_m_per_rad * _RAD_S_PER_RPM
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
            if st == self.S_RUNNING and not self._engaged:
                self._engaged = True
                log.info("plant engaged (Running) at t = %.3f s", t)
            if st == self.S_FAULT:
                return self._fail("plant fault", f"plant: expected PlantState Running, but "
                                  f"got Fault at t = {t:.2f} s")
            if self._engaged and st == self.S_SAFE:
                flags = [f for f, on in zip(FAULT_FLAGS, v.flags) if on]
                return self._fail("plant safe state", f"plant: expected PlantState Running, "
                                  f"but got SafeState at t = {t:.2f} s (flags: "
                                  f"{', '.join(flags) or 'none'})")
            if not self._engaged and t >= self.engage_timeout_s:
                return self._fail("plant not engaged", f"plant: expected PlantState Running "
                                  f"within {self.engage_timeout_s:g} s of the first "
                                  f"MotorCommand, but got "
                                  f"{self._state_names.get(st, st)}")
            if now - v.status_time > self.lost_timeout_s:
                return self._fail("plant lost", f"plant: expected PlantStatus every 100 ms, "
                                  f"but got none for {now - v.status_time:.2f} s at "
                                  f"t = {t:.2f} s")
            if stop_event is not None and stop_event.is_set():
                s.end_reason = "stopped"
                s.scenario_time_s = t
                return None
            # control
            v_des = float(np.interp(t, ct, cv))
            if v.have_motor:
                v_meas = v.motor_speed_rpm * wheel
            elif v.have_vehicle:
                v_meas = v.vehicle_speed_kmh / 3.6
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
            row[C["alive_counter"]] = counter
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

    def _fill_view(self, row, late: float) -> None:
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

    def _disable(self, rec) -> None:
        """``disable_frames`` commands with Enable 0 and zero torque, on the same grid."""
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
                row[C["alive_counter"]] = counter
                self._fill_view(row, clock.now() - due)
                self.rows += 1
            due += self.period
        self._drain()
        if not math.isfinite(self.summary.final_soc_pct):
            self.summary.final_soc_pct = self.view.soc

    def _finish(self, rec) -> None:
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
        """One column of the recorded rows (:data:`bevhil.ecu.recorder.ECU_COLUMNS`)."""
        return self.trace[:self.rows, ECU_COL[name]]
