"""``PlantHarness``: a live bevhil plant on a CAN bus, for tests and demos.

It runs the real HIL loop (:class:`bevhil.rt.loop.HilLoop`, real time, real CAN frames
encoded from the DBC) on its own thread on python-can's ``virtual`` bus (default, one
process) or on SocketCAN (``vcan0``), and gives the test a second bus handle of its own to
act as the ECU: send MotorCommands (counter and checksum done), run a controller, read the
latest decoded status messages, set grade or SOC and pause/reset through PlantControl,
inject malformed frames, and read the recorded run afterwards.
"""

from __future__ import annotations

import csv
import itertools
import logging
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import numpy as np

from bevhil.canio.bus import BusSettings, open_bus, resolve_bus_settings
from bevhil.canio.codec import Codec
from bevhil.canio.dbc import load_and_check
from bevhil.canio.dbcpath import resolve_dbc_path
from bevhil.config import Config, as_config, with_overrides
from bevhil.errors import BevhilError

log = logging.getLogger(__name__)

__all__ = ["PlantHarness", "HarnessError"]

_channel_ids = itertools.count()
MODES = {"off": 0, "torque": 1, "speed": 2}
CONTROL = {"noop": 0, "set_grade": 1, "release_grade": 2, "set_soc": 3, "reset": 4,
           "pause": 5, "resume": 6}


class HarnessError(BevhilError):
    """The harness's plant did not start, stopped with an error, or a wait timed out."""


class PlantHarness:
    """A plant running in real time on a bus, and an ECU-side bus handle for the test.

    ``config``: a :class:`Config`, a TOML path, or None (the paper's car). PlantControl is
    enabled on the harness's plant (``control.plant_control_enabled``) so tests can set grade
    and SOC. ``interface``/``channel``: ``virtual`` with a unique channel by default;
    ``socketcan``/``vcan0`` for vcan. ``record_dir``: where the run directory goes (a
    temporary folder by default). ``scenario``: a road (terrain) for the plant, e.g.
    ``"hill-up"``.
    """

    def __init__(self, config: Config | str | None = None, *, interface: str = "virtual",
                 channel: str | None = None, record_dir: str | Path | None = None,
                 can_log: str = "can.blf", rate_hz: float | None = None,
                 scenario: str | None = None, grade_index: str | None = None):
        cfg = as_config(config)
        self.cfg = with_overrides(cfg, control={"plant_control_enabled": True})
        if channel is None:
            channel = f"bevhil-test-{_channel_ids.__next__()}" if interface == "virtual" \
                else "vcan0"
        self.settings: BusSettings = resolve_bus_settings(
            {"interface": interface, "channel": channel}, self.cfg.bus, environ={},
            file_config={})
        self._tmp = None
        if record_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="bevhil-run-")
            record_dir = Path(self._tmp.name) / "run"
        self.run_dir = Path(record_dir)
        self.can_log = can_log
        self.rate_hz = rate_hz
        self.scenario = scenario
        self.grade_index = grade_index
        dbc = resolve_dbc_path(self.cfg.bus.dbc, self.cfg.source)
        self.dbc_path = dbc
        db = load_and_check(dbc)[0]
        self.codec = Codec(db)
        # value tables (PlantState: Init/Ready/Running/SafeState/Fault) decode to names
        self._choices = {(m.name, sig.name): {int(k): str(v) for k, v in sig.choices.items()}
                         for m in db.messages for sig in m.signals if sig.choices}
        self._cmd = self.codec.encoder("MotorCommand")
        self._ctl = self.codec.encoder("PlantControl")
        self._decoders = {self.codec.decoder(n).frame_id: self.codec.decoder(n)
                          for n in ("BatteryStatus", "BatteryLimits", "MotorStatus",
                                    "VehicleStatus", "PlantStatus")}
        self._latest: dict[str, dict] = {}
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._counter = 0
        self.loop = None
        self.result = None
        self.bus: can.BusABC | None = None  # the test's (ECU's) bus
        self._plant_bus = None
        self._thread: threading.Thread | None = None
        self._notifier: can.Notifier | None = None
        self._error: BaseException | None = None

    # ---- lifecycle ----
    def start(self, timeout_s: float = 120.0) -> PlantHarness:
        """Open both buses, start the loop thread, and return once it is past Init."""
        from bevhil.plant.plant import Plant
        from bevhil.rt.loop import HilLoop
        from bevhil.rt.recorder import Recorder
        from bevhil.sim.scenarios import get_scenario

        rate = self.rate_hz or self.cfg.loop.rate_hz
        rx_ids = (self.codec.command_frame_id, self._ctl.frame_id)
        self._plant_bus = open_bus(self.settings, rx_ids)
        self.bus = open_bus(self.settings, tuple(self._decoders))
        self._notifier = can.Notifier(self.bus, [self._on_frame], timeout=0.05)
        recorder = Recorder(self.run_dir, can_log=self.can_log, period_s=1.0 / rate,
                            flush_interval_s=self.cfg.recording.flush_interval_s)
        plant = None
        if self.scenario:
            road = get_scenario(self.scenario, self.grade_index or self.cfg.terrain.grade_index)
            plant = Plant(self.cfg, 1.0 / rate, terrain=road)
        self.loop = HilLoop(self.cfg, self._plant_bus, codec=self.codec, plant=plant,
                            recorder=recorder, rate_hz=rate,
                            meta={"harness": True, "bus_settings": self.settings.to_dict(),
                                  "dbc": str(self.dbc_path)})

        def body():
            try:
                self.result = self.loop.run()
            except BaseException as exc:  # reported by stop() and wait_for()
                self._error = exc
                log.exception("plant loop failed")

        self._thread = threading.Thread(target=body, name="bevhil-plant", daemon=True)
        self._thread.start()
        self.wait_for(lambda h: h.status("PlantStatus") is not None, timeout_s,
                      "the plant's first PlantStatus")
        return self

    def stop(self):
        """Stop the loop, flush the run directory, close the buses; returns the LoopResult."""
        if self.loop is not None and self._thread is not None:
            self.loop.request_stop("harness stop")
            self._thread.join(30.0)
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        for b in (self.bus, self._plant_bus):
            if b is not None:
                b.shutdown()
        self.bus = self._plant_bus = None
        if self._error is not None:
            raise HarnessError(f"plant loop: expected a clean run, but it failed with "
                               f"{type(self._error).__name__}: {self._error}") from self._error
        return self.result

    def close(self) -> None:
        self.stop()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> PlantHarness:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def open_client_bus(self) -> can.BusABC:
        """Another bus handle on the plant's channel (for an ECU of your own: each handle
        receives every frame; the caller shuts it down)."""
        return open_bus(self.settings, tuple(self._decoders))

    # ---- receiving ----
    def _on_frame(self, msg: can.Message) -> None:
        dec = self._decoders.get(msg.arbitration_id)
        if dec is None or msg.is_error_frame:
            return
        try:
            values = dec.decode_dict(bytes(msg.data))
        except Exception:  # pragma: no cover - the plant only sends valid frames
            return
        for key, v in list(values.items()):
            names = self._choices.get((dec.name, key))
            if names is not None:
                values[key] = names.get(int(v), int(v))
        values["timestamp"] = msg.timestamp
        with self._lock:
            self._latest[dec.name] = values
            self._counts[dec.name] = self._counts.get(dec.name, 0) + 1

    def status(self, message: str) -> dict | None:
        """The latest decoded ``message`` (e.g. "BatteryStatus") from the plant, or None:
        physical values in DBC units, value-table signals as their names (PlantState
        "Running"), plus the frame's ``timestamp``."""
        with self._lock:
            v = self._latest.get(message)
            return dict(v) if v is not None else None

    def received(self, message: str) -> int:
        """How many ``message`` frames the test's bus has received."""
        with self._lock:
            return self._counts.get(message, 0)

    def wait_for(self, predicate: Callable[[PlantHarness], bool], timeout_s: float = 5.0,
                 what: str = "the condition") -> None:
        """Poll ``predicate(harness)`` every 5 ms until true; HarnessError after the timeout."""
        end = time.monotonic() + timeout_s
        while True:
            if self._error is not None:
                raise HarnessError(f"plant loop failed while waiting for {what}: "
                                   f"{self._error}")
            if predicate(self):
                return
            if time.monotonic() > end:
                raise HarnessError(f"{what}: expected within {timeout_s:g} s, but it did "
                                   f"not happen")
            time.sleep(0.005)

    # ---- sending ----
    def send_command(self, torque_nm: float = 0.0, *, speed_rpm: float = 0.0,
                     mode: str = "torque", enable: bool = True,
                     counter: int | None = None) -> bytes:
        """Send one valid MotorCommand (next AliveCounter, CRC-8 checksum) and return it."""
        if counter is None:
            counter = self._counter
            self._counter = (self._counter + 1) % 16
        vals = {"TorqueRequest": torque_nm, "SpeedRequest": speed_rpm,
                "ControlMode": MODES[mode], "Enable": 1 if enable else 0,
                "AliveCounter": counter}
        data = self._cmd.encode([vals[s] for s in self._cmd.signal_names])
        self.send_raw(self._cmd.frame_id, data)
        return data

    def send_raw(self, frame_id: int, data: bytes, dlc: int | None = None) -> None:
        """Send any frame (for fault injection: bad checksum, wrong length, ...)."""
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                                  dlc=len(data) if dlc is None else dlc, check=False))

    def hold_command(self, torque_nm: float = 0.0, duration_s: float = 1.0, **kw) -> None:
        """Send the command every 10 ms (absolute deadlines) for ``duration_s``."""
        self.run_controller(lambda h: torque_nm, duration_s, **kw)

    def run_controller(self, controller: Callable[[PlantHarness], float], duration_s: float,
                       period_s: float = 0.010, **kw) -> None:
        """Call ``controller(harness) -> torque N*m`` every ``period_s`` and send it."""
        due = time.perf_counter()
        end = due + duration_s
        while due < end:
            self.send_command(float(controller(self)), **kw)
            due += period_s
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)

    def inject_fault(self, kind: str) -> None:
        """Send a malformed MotorCommand: ``"checksum"`` (CRC byte flipped), ``"counter"``
        (the same AliveCounter twice), ``"length"`` (5 bytes), ``"range"`` (a valid frame
        asking for more torque than the plant accepts)."""
        if kind == "range":
            self.send_command(2.0 * self.cfg.loop.command_torque_limit_nm)
            return
        good = bytearray(self._encode_next())
        if kind == "checksum":
            good[7] ^= 0xFF
            self.send_raw(self._cmd.frame_id, bytes(good))
        elif kind == "counter":
            self.send_raw(self._cmd.frame_id, bytes(good))
            self.send_raw(self._cmd.frame_id, bytes(good))
        elif kind == "length":
            self.send_raw(self._cmd.frame_id, bytes(good[:5]))
        else:
            raise ValueError(f"fault kind: expected checksum, counter, length or range, "
                             f"but got {kind!r}")

    def _encode_next(self, torque_nm: float = 0.0) -> bytes:
        counter = self._counter
        self._counter = (self._counter + 1) % 16
        vals = {"TorqueRequest": torque_nm, "SpeedRequest": 0.0, "ControlMode": 1,
                "Enable": 1, "AliveCounter": counter}
        return self._cmd.encode([vals[s] for s in self._cmd.signal_names])

    def control(self, command: str, *, grade_percent: float = 0.0,
                soc_percent: float = 0.0) -> None:
        """Send a PlantControl frame (set_grade, release_grade, set_soc, reset, pause, resume)."""
        vals = {"Command": CONTROL[command], "GradeValue": grade_percent,
                "SOCValue": soc_percent}
        self.send_raw(self._ctl.frame_id, self._ctl.encode([vals[s] for s in
                                                            self._ctl.signal_names]))

    def set_grade(self, percent: float | None) -> None:
        self.control("release_grade" if percent is None else "set_grade",
                     grade_percent=percent or 0.0)

    def set_soc(self, percent: float) -> None:
        self.control("set_soc", soc_percent=percent)

    # ---- after the run ----
    def trace(self) -> dict[str, np.ndarray]:
        """The recorded plant trace (trace.csv) as columns; call after :meth:`stop`."""
        path = self.run_dir / "trace.csv"
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
        head, body = rows[0], rows[1:]
        arr = np.array([[float(v) for v in r] for r in body if len(r) == len(head)])
        return {name: arr[:, i] if arr.size else np.zeros(0) for i, name in enumerate(head)}

    def counts(self) -> dict:
        """The plant's rejection counters by reason (live)."""
        return dict(self.loop.monitor.counts) if self.loop is not None else {}
