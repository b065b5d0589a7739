"""``PlantHarness``: a live bevhil plant on a CAN bus, for tests and demos.

It runs the real HIL loop (:class:`bevhil.rt.loop.HilLoop`, real time, real CAN frames
encoded from the DBC) on its own thread on python-can's ``virtual`` bus (default, one
process) or on SocketCAN (``vcan0``), and gives the test a second bus handle of its own to
act as the ECU: send commands (counter and checksum done), run a controller, read the
latest decoded status messages, set grade or SOC and pause/reset through PlantControl,
inject malformed frames, and read the recorded run afterwards. It speaks the config's
mapping (``[bus] mapping``, else bevhil's own DBC): it encodes and decodes through the same
tables the plant node uses (:class:`bevhil.node.codec.TableCodec`).
"""

from __future__ import annotations

import csv
import itertools
import logging
import math
import socket
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypedDict, Unpack

import can
import numpy as np

from bevhil.canio.bus import BusSettings, open_bus, resolve_bus_settings
from bevhil.canio.dbc import load_dbc
from bevhil.canio.seqpacket import SeqpacketBus, socket_pair
from bevhil.config import Config, as_config, with_overrides
from bevhil.errors import BevhilError
from bevhil.faults.engine import FaultHandle
from bevhil.node import quantities as q
from bevhil.node.bits import field_bytes
from bevhil.node.codec import TableCodec
from bevhil.node.mapping import Mapping, mapping_for
from bevhil.node.tables import build_tables
from bevhil.rt.loop import HilLoop, LoopResult
from bevhil.rt.rawio import RawSocket
from bevhil.rt.recorder import Recorder
from bevhil.sim.plant import Plant
from bevhil.sim.scenarios import get_scenario
from bevhil.units import RAD_S_PER_RPM

log = logging.getLogger(__name__)

__all__ = ["PlantHarness", "HarnessError"]

_channel_ids = itertools.count()
#: the interface name of the in-process pair: the plant on the compiled raw path
#: (:mod:`bevhil.rt.rawio`) over an AF_UNIX pair, bridged to a virtual channel
PAIR = "pair"


class CommandFields(TypedDict, total=False):
    """The keyword arguments of :meth:`PlantHarness.send_command` after the torque (also
    those of :meth:`~PlantHarness.hold_command` and :meth:`~PlantHarness.run_controller`)."""

    speed_rpm: float
    mode: str
    enable: bool
    counter: int | None


class HarnessError(BevhilError):
    """The harness's plant did not start, stopped with an error, or a wait timed out."""


def _big_send_buffer(sock: socket.socket, size: int) -> None:
    """SO_SNDBUFFORCE (root) or SO_SNDBUF up to the system's limit."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, 32, size)  # SO_SNDBUFFORCE
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, size)


class _Forward(can.Listener):
    """A bridge direction: each frame to *bus*, never blocking longer than 50 ms (a side
    that stopped reading); frames that cannot go are counted in :attr:`dropped`."""

    def __init__(self, bus):
        self.bus = bus
        self.dropped = 0

    def on_message_received(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.05)
        except can.CanError:
            self.dropped += 1


class PlantHarness:
    """A plant running in real time on a bus, and an ECU-side bus handle for the test.

    ``config``: a :class:`Config`, a TOML path, or None (the paper's car). PlantControl is
    enabled on the harness's plant (``control.plant_control_enabled``) so tests can set grade
    and SOC. ``interface``/``channel``: ``virtual`` with a unique channel by default;
    ``pair`` (the plant on the compiled raw path over an in-process AF_UNIX pair, the
    clients on a virtual channel bridged to it); ``socketcan``/``vcan0`` for vcan.
    ``record_dir``: where the run directory goes (a temporary folder by default).
    ``scenario``: a road (terrain) for the plant, e.g. ``"hill-up"``. ``mapping``: a
    :class:`~bevhil.node.mapping.Mapping` (default: the config's).
    """

    def __init__(self, config: Config | str | None = None, *, interface: str = "virtual",
                 channel: str | None = None, record_dir: str | Path | None = None,
                 can_log: str = "can.blf", rate_hz: float | None = None,
                 scenario: str | None = None, grade_index: str | None = None,
                 mapping: Mapping | None = None):
        cfg = as_config(config)
        self.cfg = with_overrides(cfg, control={"plant_control_enabled": True})
        if channel is None:
            channel = f"bevhil-test-{_channel_ids.__next__()}" if interface in ("virtual", PAIR) \
                else "vcan0"
        #: "pair": the plant on the compiled raw path over an AF_UNIX pair; the test's and
        #: every client bus are python-can virtual buses on *channel*, bridged to the pair
        self.pair = interface == PAIR
        self.settings: BusSettings = resolve_bus_settings(
            {"interface": "virtual" if self.pair else interface, "channel": channel},
            self.cfg.bus, environ={}, file_config={})
        self._tmp = None
        if record_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="bevhil-run-")
            record_dir = Path(self._tmp.name) / "run"
        self.run_dir = Path(record_dir)
        self.can_log = can_log
        self.rate_hz = rate_hz
        self.scenario = scenario
        self.grade_index = grade_index
        self.mapping = mapping if mapping is not None else mapping_for(self.cfg)
        self.dbc_path = Path(self.mapping.dbc_path)
        self.codec = TableCodec(self.mapping)
        # status() decodes with cantools (DBC units, value-table names), outputs() with the
        # plant's own tables (SI quantities)
        self._db = load_dbc(self.dbc_path)
        self._tx_keys = {(m.frame_id, m.extended): m.name for m in self.mapping.tx}
        self._cmd = self.mapping.command
        self._ctl = self.mapping.control
        self._latest: dict[str, dict] = {}
        self._outputs: dict[str, float | str] = {}
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._counter = 0
        self.loop: HilLoop | None = None
        self.result: LoopResult | None = None
        self.bus: can.BusABC | None = None  # the test's (ECU's) bus
        self._plant_bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._notifier: can.Notifier | None = None
        self._bridge: list[can.Notifier] = []
        self._bridge_buses: list = []
        self._error: BaseException | None = None

    # ---- lifecycle ----
    def start(self, timeout_s: float = 120.0) -> PlantHarness:
        """Open both buses, start the loop thread, and return once it is past Init."""

        rate = self.rate_hz or self.cfg.loop.rate_hz
        tables = build_tables(self.mapping, 1.0 / rate)
        main = tables.bus_names[0]
        fd = tables.bus_has_fd(main)
        if self.pair:
            self._plant_bus = self._open_pair()
        else:
            self._plant_bus = open_bus(self.settings, filters=tables.rx_filters(main), fd=fd)
        self.bus = open_bus(self.settings, filters=self._client_filters(), fd=fd)
        self._notifier = can.Notifier(self.bus, [self._on_frame], timeout=0.05)
        recorder = Recorder(self.run_dir, can_log=self.can_log, period_s=1.0 / rate,
                            flush_interval_s=self.cfg.recording.flush_interval_s)
        plant = None
        if self.scenario:
            road = get_scenario(self.scenario, self.grade_index or self.cfg.terrain.grade_index)
            plant = Plant(self.cfg, 1.0 / rate, terrain=road)
        self.loop = loop = HilLoop(self.cfg, self._plant_bus, mapping=self.mapping, plant=plant,
                            recorder=recorder, rate_hz=rate,
                            meta={"harness": True, "bus_settings": self.settings.to_dict(),
                                  "dbc": str(self.dbc_path)})

        def body():
            try:
                self.result = loop.run()
            except BaseException as exc:  # reported by stop() and wait_for()
                self._error = exc
                log.exception("plant loop failed")

        self._thread = threading.Thread(target=body, name="bevhil-plant", daemon=True)
        self._thread.start()
        self.wait_for(lambda h: bool(h._outputs), timeout_s, "the plant's first status frame")
        return self

    def stop(self):
        """Stop the loop, flush the run directory, close the buses; returns the LoopResult."""
        if self.loop is not None and self._thread is not None:
            self.loop.request_stop("harness stop")
            self._thread.join(30.0)
        if self._notifier is not None:
            self._notifier.stop()
            self._notifier = None
        for n in self._bridge:
            n.stop()
        for b in (self.bus, self._plant_bus, *self._bridge_buses):
            if b is not None:
                b.shutdown()
        self.bus = self._plant_bus = None
        self._bridge, self._bridge_buses = [], []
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

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _open_pair(self):
        """The plant's end of an AF_UNIX pair (raw path) and the bridge of the other end to
        the virtual channel: frames the plant sends reach every client bus, and what a
        client sends reaches the plant."""
        a, b = socket_pair()
        for sock in (a, b):  # seconds of frames queued, not 278 records, if a side lags
            _big_send_buffer(sock, 1 << 22)
        name = self.settings.channel
        peer = SeqpacketBus(b, name)
        tap = can.Bus(interface="virtual", channel=name)
        self._bridge_buses = [peer, tap]
        self._bridge = [can.Notifier(peer, [_Forward(tap)], timeout=0.05),
                        can.Notifier(tap, [_Forward(peer)], timeout=0.05)]
        return RawSocket.from_socket(a, name)

    def open_client_bus(self) -> can.BusABC:
        """Another bus handle on the plant's channel (for an ECU of your own: each handle
        receives every frame; the caller shuts it down)."""
        return open_bus(self.settings, filters=self._client_filters())

    def _client_filters(self) -> list[dict]:
        return [{"can_id": m.frame_id, "can_mask": 0x1FFFFFFF if m.extended else 0x7FF,
                 "extended": m.extended} for m in self.mapping.tx]

    # ---- receiving ----
    def _on_frame(self, msg: can.Message) -> None:
        name = self._tx_keys.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if name is None or msg.is_error_frame:
            return
        data = bytes(msg.data)
        try:
            values = self._db.get_message_by_name(name).decode(data, decode_choices=True)
        except Exception as exc:  # pragma: no cover - the plant only sends valid frames
            log.warning("harness: %s frame %s not decoded: %s", name, data.hex(), exc)
            return
        assert isinstance(values, dict)  # not decoding containers: a signal dict
        values = {k: (str(v) if not isinstance(v, (int, float)) else v) for k, v in values.items()}
        values["timestamp"] = msg.timestamp
        outputs = self.codec.decode(msg.arbitration_id, data, extended=bool(msg.is_extended_id))
        with self._lock:
            self._latest[name] = values
            self._counts[name] = self._counts.get(name, 0) + 1
            for key, v in outputs.items():
                family = q.OUTPUTS[key][0]
                self._outputs[key] = (q.ENUMS[family[5:]][int(v)] if family.startswith("enum:")
                                      else v)

    def status(self, message: str) -> dict | None:
        """The latest decoded ``message`` (e.g. "BatteryStatus") from the plant, or None:
        physical values in DBC units, value-table signals as their names (PlantState
        "Running"), plus the frame's ``timestamp``."""
        with self._lock:
            v = self._latest.get(message)
            return dict(v) if v is not None else None

    def outputs(self) -> dict[str, float | str]:
        """The latest value of every plant output the mapping carries, by quantity name in
        SI units (``vehicle_speed`` m/s, ``soc`` fraction; enumerations by member name:
        ``plant_state`` "running"), decoded through the plant's own tables."""
        with self._lock:
            return dict(self._outputs)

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
        """Send one valid command (the mapping's message: next counter, checksum) and
        return its bytes."""
        data = self._encode_next(torque_nm, speed_rpm, mode, enable, counter)
        self.send_raw(self._cmd.frame_id, data)
        return data

    def send_raw(self, frame_id: int, data: bytes, dlc: int | None = None, *,
                 extended: bool | None = None, fd: bool | None = None) -> None:
        """Send any frame (for fault injection: bad checksum, wrong length, ...). Extended
        and FD default to those of the mapped message with this id."""
        m = next((m for m in self.mapping.messages if m.frame_id == frame_id), None)
        ext = (m.extended if m is not None else False) if extended is None else extended
        is_fd = (m.fd if m is not None else False) if fd is None else fd
        if self.bus is None:
            raise HarnessError("send: expected a started plant (start() first)")
        self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=ext,
                                  is_fd=is_fd, bitrate_switch=bool(is_fd and m is not None and m.brs),
                                  dlc=len(data) if dlc is None else dlc, check=False))

    def hold_command(self, torque_nm: float = 0.0, duration_s: float = 1.0,
                     **kw: Unpack[CommandFields]) -> None:
        """Send the command every 10 ms (absolute deadlines) for ``duration_s``."""
        self.run_controller(lambda h: torque_nm, duration_s, **kw)

    def run_controller(self, controller: Callable[[PlantHarness], float], duration_s: float,
                       period_s: float = 0.010, **kw: Unpack[CommandFields]) -> None:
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
            cs = self._cmd.checksum
            if cs is None:
                raise HarnessError(f"inject_fault checksum: expected a checksum on {self._cmd.name}, "
                                   f"but the mapping has none")
            good[field_bytes(cs.start, cs.length, cs.big_endian)[0]] ^= 0xFF
            self.send_raw(self._cmd.frame_id, bytes(good))
        elif kind == "counter":
            self.send_raw(self._cmd.frame_id, bytes(good))
            self.send_raw(self._cmd.frame_id, bytes(good))
        elif kind == "length":
            self.send_raw(self._cmd.frame_id, bytes(good[:5]))
        else:
            raise ValueError(f"fault kind: expected checksum, counter, length or range, "
                             f"but got {kind!r}")

    def fault(self, kind: str, *, duration_s: float | None = None, at_s: float | None = None,
              wait_s: float = 5.0, **params: Any) -> FaultHandle:
        """Apply a fault inside the plant's cycle (docs/faults.md): *kind* and its keys,
        e.g. ``fault("stuck", message="BatteryStatus", signal="SOC", value=50.0)``.
        Starts at the next cycle (or at *at_s*, s since the loop began), lasts *duration_s*
        or until the handle's ``clear()`` (also on leaving ``with``). Waits up to *wait_s*
        for the cycle to start it (0: no wait)."""
        if self.loop is None:
            raise HarnessError("fault: expected a started plant (start() first)")
        spec = {"kind": kind, **params}
        if duration_s is not None:
            spec["duration"] = duration_s
        if at_s is not None:
            spec["at"] = at_s
        h = self.loop.faults.apply(spec)
        if wait_s > 0 and at_s is None:
            h.wait_applied(wait_s)
        return h

    @property
    def faults(self) -> list[dict]:
        """Every fault of this run so far: kind, target, parameters, start and end (s)."""
        if self.loop is None:
            return []
        self.loop.faults.service()
        return self.loop.faults.summary()

    def _encode_next(self, torque_nm: float = 0.0, speed_rpm: float = 0.0, mode: str = "torque",
                     enable: bool = True, counter: int | None = None) -> bytes:
        if counter is None:
            counter = self._counter
            width = self._cmd.counter.length if self._cmd.counter is not None else 4
            self._counter = (self._counter + 1) % (1 << width)
        return self.codec.encode(self._cmd.name, {
            "torque_request": torque_nm, "speed_request": speed_rpm * RAD_S_PER_RPM,
            "mode": mode, "enable": 1.0 if enable else 0.0}, counter=counter)

    def control(self, command: str, *, grade_percent: float = 0.0,
                soc_percent: float = 0.0) -> None:
        """Send a PlantControl frame (set_grade, release_grade, set_soc, reset, pause, resume)."""
        if self._ctl is None:
            raise HarnessError("control: expected a [control] message in the mapping, but it has none")
        if command not in q.CONTROL_ACTIONS:
            raise ValueError(f"control command: expected one of {', '.join(q.CONTROL_ACTIONS)}, "
                             f"but got {command!r}")
        data = self.codec.encode(self._ctl.name, {
            "control_command": command, "grade_value": math.atan(grade_percent / 100.0),
            "soc_value": soc_percent / 100.0})
        self.send_raw(self._ctl.frame_id, data)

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
