"""Fixtures of the reference-ECU tests: a scripted fake plant that speaks the DBC.

The fake plant integrates a 1-D vehicle, ``v' = K * T`` (K = 1 / 58.4 m/s^2 per N*m, the
paper car's ``R / (rho m_eq)``, config comment in configs/paper-2010.toml), a pack at a fixed
voltage whose current is the motor power over that voltage (``I = T omega / V``), and a
PlantState that follows the MotorCommands (Ready -> Running on Enable=1, 100 ms timeout ->
SafeState) unless a test forces one. Every frame it sends is encoded with cantools
(``Dbc`` of tests/rt/conftest.py), on the DBC's cycle times. It runs two ways:

- ``plant_thread(...)``: a thread on python-can's ``virtual`` bus (unique channel per
  test), on the wall clock;
- ``manual_rig(...)``: a synchronous fake bus under a manual clock (discrete events: the
  bus advances the clock to the plant's next frame), fully deterministic.
"""

from __future__ import annotations

import collections
import importlib.util
import math
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest

from bevhil.rt.clock import ManualClock

DBC_PATH = Path(__file__).resolve().parents[2] / "dbc" / "bevhil.dbc"
K_ACCEL = 1.0 / 58.4  # m/s^2 per N*m at the motor shaft (paper car)
R_OVER_G = 0.3225 / 9.0  # m per rad of motor shaft
RPM_PER_RAD_S = 60.0 / (2.0 * math.pi)
READY, RUNNING, SAFE, FAULT = 1, 2, 3, 4

# (message, period s, phase s): the DBC cycle times, phases as the real plant's k % every
SCHEDULE = (("MotorStatus", 0.010, 0.000), ("BatteryStatus", 0.010, 0.001),
            ("VehicleStatus", 0.020, 0.002), ("BatteryLimits", 0.100, 0.003),
            ("PlantStatus", 0.100, 0.004))


# the loop tests' cantools encoder and decoder (tests/rt/conftest.py), reused
_NAME = "bevhil_tests_rt_conftest"
if _NAME not in sys.modules:
    _spec = importlib.util.spec_from_file_location(
        _NAME, Path(__file__).resolve().parents[1] / "rt" / "conftest.py")
    sys.modules[_NAME] = importlib.util.module_from_spec(_spec)
    _spec.loader.exec_module(sys.modules[_NAME])
Dbc = sys.modules[_NAME].Dbc


@pytest.fixture(scope="session")
def codec() -> Dbc:
    return Dbc(DBC_PATH)


class FakePlant:
    """The scripted plant (see the module docstring). Times are seconds on any origin.

    ``force_state(now) -> int | None`` overrides PlantState (None: follow the commands).
    ``commands``: ``(now, reason, values)`` of every MotorCommand frame received.
    """

    def __init__(self, codec: Dbc, *, pack_v: float = 300.0, max_dis: float = 3000.0,
                 max_chg: float = 3000.0, force_state=None, soc: float = 80.0,
                 timeout_s: float = 0.1):
        self.codec = codec
        self.cmd_id = codec.db.get_message_by_name("MotorCommand").frame_id
        self.enc = {name: codec.encoder(name, sigs) for name, sigs in (
            ("MotorStatus", ("MotorSpeed", "MotorTorque", "MotorCurrent", "MotorVoltage",
                             "CommandCounterEcho")),
            ("BatteryStatus", ("PackVoltage", "PackCurrent", "SOC")),
            ("VehicleStatus", ("VehicleSpeed", "Grade", "Odometer")),
            ("BatteryLimits", ("MaxDischargeCurrent", "MaxChargeCurrent")),
            ("PlantStatus", ("PlantState", "CommandTimeout", "ChecksumError", "CounterError",
                             "OutOfRange", "Overrun", "BatteryLimit", "LatenessMax",
                             "SimTime")),
        )}
        self.pack_v, self.max_dis, self.max_chg = pack_v, max_dis, max_chg
        self.force_state = force_state
        self.soc = soc
        self.timeout_s = timeout_s
        self.v = 0.0
        self.torque = 0.0
        self.state = READY
        self.echo = 0
        self.t0: float | None = None
        self.t = 0.0
        self.last_cmd: float | None = None
        self.commands: list[tuple[float, str, tuple | None]] = []
        self.currents: list[tuple[float, float]] = []  # (plant time, pack current)
        self.next_due = {name: phase for name, _, phase in SCHEDULE}
        self.lock = threading.Lock()

    # physics and state
    @property
    def omega(self) -> float:
        return self.v / R_OVER_G

    @property
    def pack_i(self) -> float:
        return self.torque * self.omega / self.pack_v

    def start(self, now: float) -> None:
        self.t0 = now

    def on_frame(self, frame_id: int, data: bytes, now: float) -> None:
        if frame_id != self.cmd_id:
            return
        reason, values = self.codec.decode_command(bytes(data))
        self.commands.append((now, reason, values))
        if reason != "OK":
            return
        torque, _speed, mode, enable, counter = values
        self.echo = int(counter)
        self.last_cmd = now
        if self.state in (READY, RUNNING, SAFE):
            active = bool(enable) and mode == 1
            self.state = RUNNING if active else READY
            self.torque = torque if active else 0.0

    def advance(self, now: float) -> None:
        """Integrate to plant time ``now - t0``."""
        t = now - self.t0
        dt = t - self.t
        if dt <= 0:
            return
        if self.last_cmd is not None and now - self.last_cmd > self.timeout_s:
            self.state = SAFE
        if self.force_state is not None:
            forced = self.force_state(t)
            if forced is not None:
                self.state = forced
        if self.state != RUNNING:
            self.torque = 0.0
        self.soc -= 100.0 * self.pack_i * self.pack_v * dt / 3.6e5  # a 0.1 kWh pack: visible in 1 s
        self.v += K_ACCEL * self.torque * dt
        self.t = t
        if self.state == RUNNING:
            self.currents.append((t, self.pack_i))

    def next_frame_time(self) -> float:
        return self.t0 + min(self.next_due.values())

    def frames_due(self, now: float) -> list[tuple[int, bytes]]:
        t = now - self.t0
        out = []
        for name, period, _ in SCHEDULE:
            if self.next_due[name] <= t + 1e-12:
                out.append(self._encode(name))
                while self.next_due[name] <= t + 1e-12:
                    self.next_due[name] += period
        return out

    def _encode(self, name: str) -> tuple[int, bytes]:
        enc = self.enc[name]
        if name == "MotorStatus":
            vals = [self.omega * RPM_PER_RAD_S, self.torque, 0.0, 0.0, self.echo]
        elif name == "BatteryStatus":
            vals = [self.pack_v, self.pack_i, self.soc]
        elif name == "VehicleStatus":
            vals = [self.v * 3.6, 0.0, 0.0]
        elif name == "BatteryLimits":
            vals = [self.max_dis, self.max_chg]
        else:
            timeout = 1 if self.state == SAFE else 0
            vals = [self.state, timeout, 0, 0, 0, 0, 0, 0.0, self.t]
        return enc.frame_id, enc.encode(vals)

    def ok_commands(self) -> list[tuple]:
        return [v for _, r, v in self.commands if r == "OK"]


class PlantThread(threading.Thread):
    """The fake plant on a ``virtual`` bus channel, 1 ms ticks on the wall clock."""

    def __init__(self, channel: str, plant: FakePlant):
        super().__init__(name="fake-plant", daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.plant = plant
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.error: BaseException | None = None

    def run(self):
        p = self.plant
        try:
            now = time.perf_counter()
            p.start(now)
            due = now
            self.ready.set()
            while not self.stop.is_set():
                while (msg := self.bus.recv(0.0)) is not None:
                    p.on_frame(msg.arbitration_id, msg.data, time.perf_counter())
                now = time.perf_counter()
                p.advance(now)
                for fid, data in p.frames_due(now):
                    self.bus.send(can.Message(arbitration_id=fid, data=data,
                                              is_extended_id=False))
                due += 0.001
                left = due - time.perf_counter()
                if left > 0:
                    time.sleep(left)
        except BaseException as exc:  # pragma: no cover - surfaced by the fixture
            self.error = exc
        finally:
            self.bus.shutdown()


@pytest.fixture
def channel() -> str:
    return f"bevhil-ecu-{uuid.uuid4().hex}"


@pytest.fixture
def plant_thread(codec, channel):
    """``plant_thread(**FakePlant kwargs) -> PlantThread`` started on ``channel``."""
    made: list[PlantThread] = []

    def start(**kw) -> PlantThread:
        th = PlantThread(channel, FakePlant(codec, **kw))
        th.start()
        th.ready.wait(5.0)
        made.append(th)
        return th

    yield start
    for th in made:
        th.stop.set()
        th.join(5.0)
        assert th.error is None, th.error


@pytest.fixture
def ecu_bus(channel):
    """The ECU's end of the virtual bus (closed after the test)."""
    bus = can.Bus(interface="virtual", channel=channel)
    yield bus
    bus.shutdown()


class RecordingClock(ManualClock):
    """A manual clock that remembers the targets of ``sleep_until``."""

    def __init__(self, t0: float = 0.0):
        super().__init__(t0)
        self.targets: list[float] = []

    def sleep_until(self, t: float) -> None:
        self.targets.append(t)
        super().sleep_until(t)


class ManualBus(can.BusABC):
    """A synchronous bus between the ECU and a :class:`FakePlant` under a manual clock:
    ``recv(timeout)`` advances the clock to the plant's next frame if it comes within
    ``timeout``, else returns None (the ECU then sleeps to its deadline)."""

    def __init__(self, clock: ManualClock, plant: FakePlant | None):
        self.clock = clock
        self.plant = plant
        self.pending: collections.deque = collections.deque()
        self.sent: list[tuple[float, can.Message]] = []
        self.channel_info = "manual"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False
        if plant is not None:
            plant.start(clock.now())

    def recv(self, timeout=None):  # BusABC.recv would spin on the wall clock
        return self._recv_internal(timeout)[0]

    def _recv_internal(self, timeout):
        if not self.pending and self.plant is not None:
            te = self.plant.next_frame_time()
            if timeout is None or te <= self.clock.now() + timeout:
                if te > self.clock.now():
                    self.clock.t = te
                self.plant.advance(self.clock.now())
                for fid, data in self.plant.frames_due(self.clock.now()):
                    self.pending.append(can.Message(arbitration_id=fid, data=data,
                                                    is_extended_id=False,
                                                    timestamp=self.clock.now()))
        if self.pending:
            return self.pending.popleft(), True
        return None, True

    def send(self, msg, timeout=None):
        now = self.clock.now()
        self.sent.append((now, msg))
        if self.plant is not None:
            self.plant.advance(now)
            self.plant.on_frame(msg.arbitration_id, msg.data, now)

    def shutdown(self):
        self._is_shutdown = True


@pytest.fixture
def manual_rig(codec):
    """``manual_rig(**FakePlant kwargs) -> (bus, clock, plant)``; ``plant=None`` kwarg for
    a silent bus."""

    def make(no_plant: bool = False, **kw):
        clock = RecordingClock(1000.0)
        plant = None if no_plant else FakePlant(codec, **kw)
        return ManualBus(clock, plant), clock, plant

    return make
