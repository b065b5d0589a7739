"""Fixtures of the real-time loop tests: codec (cantools on bevhil's DBC, independent of the
node's tables), a fake bus (bevhil's MemoryBus keeping each frame's cycle), a scripted ECU
encoder, and a loop factory under a manual clock."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop
from bevhil.testing.membus import MemoryBus

DBC_PATH = Path(__file__).resolve().parents[2] / "dbc" / "bevhil.dbc"


class Encoder:
    """Frames of one message from values in *signals* order, built with cantools: each
    value clamped to its signal's DBC range (NaN: the value of the range closest to 0), the
    other signals 0; a ``Checksum`` signal (byte 7, bevhil's E2E) is CRC-8 SAE J1850 by
    crccheck."""

    def __init__(self, msg, signals):
        self.msg, self.frame_id, self.signals = msg, msg.frame_id, tuple(signals)
        self.ranges = {s.name: (s.minimum, s.maximum) for s in msg.signals}
        self.crc = any(s.name == "Checksum" for s in msg.signals)

    def encode(self, values) -> bytes:
        vals = {s.name: 0 for s in self.msg.signals}
        for name, v in zip(self.signals, values):
            lo, hi = self.ranges[name]
            vals[name] = min(max(0, lo), hi) if v != v else min(max(v, lo), hi)
        data = bytearray(self.msg.encode(vals, strict=False))
        if self.crc:
            data[7] = Crc8SaeJ1850.calc(data[:7])
        return bytes(data)


class Dbc:
    """bevhil's DBC through cantools, for the test side: ``decode(frame_id, data)`` (raw
    numbers for enumerations) and ``encoder(message, signals)``."""

    def __init__(self, path):
        self.db = cantools.database.load_file(str(path), strict=True)

    def decode(self, frame_id: int, data: bytes) -> dict:
        return self.db.decode_message(frame_id, data, decode_choices=False)

    def encoder(self, name: str, signals) -> Encoder:
        return Encoder(self.db.get_message_by_name(name), signals)

    def decode_command(self, data: bytes) -> tuple[str, tuple | None]:
        """(reason, (torque, speed, mode, enable, counter)) of a MotorCommand: length and
        CRC checked (reason WRONG_LENGTH / BAD_CHECKSUM and None), nothing else."""
        cmd = self.db.get_message_by_name("MotorCommand")
        if len(data) != cmd.length:
            return "WRONG_LENGTH", None
        if Crc8SaeJ1850.calc(data[:7]) != data[7]:
            return "BAD_CHECKSUM", None
        v = cmd.decode(bytes(data), decode_choices=False)
        return "OK", tuple(v[n] for n in COMMAND_SIGNALS)


#: MotorCommand's signals in the order Ecu.command takes them
COMMAND_SIGNALS = ("TorqueRequest", "SpeedRequest", "ControlMode", "Enable", "AliveCounter")


@pytest.fixture(scope="session")
def codec() -> Dbc:
    return Dbc(DBC_PATH)


class FakeBus(MemoryBus):
    """bevhil's in-memory bus (:class:`bevhil.testing.MemoryBus`: ``inject`` queues received
    frames) whose ``sent`` lists ``(cycle index, Message)`` of everything the loop sent
    (``loop`` set by the factory)."""

    def __init__(self):
        super().__init__(channel_info="fake")
        self.sent: list[tuple[int, can.Message]] = []
        self.loop = None

    def send(self, msg, timeout=None):
        self.sent_count += 1
        self.sent.append((self.loop.sched.k if self.loop else -1, msg))

    def ids_at(self, frame_id: int) -> list[int]:
        return [k for k, m in self.sent if m.arbitration_id == frame_id]

    def frames(self, frame_id: int) -> list[can.Message]:
        return [m for _, m in self.sent if m.arbitration_id == frame_id]


class Ecu:
    """Encodes valid MotorCommands with a progressing AliveCounter (and bad ones on request)."""

    def __init__(self, codec: Dbc):
        self.enc = codec.encoder("MotorCommand", COMMAND_SIGNALS)
        self.frame_id = self.enc.frame_id
        self.counter = 0

    def command(self, torque: float = 0.0, speed: float = 0.0, mode: int = 1, enable: int = 1,
                counter: int | None = None) -> bytes:
        if counter is None:
            counter = self.counter
            self.counter = (self.counter + 1) % 16
        return self.enc.encode([torque, speed, mode, enable, counter])


@pytest.fixture
def ecu(codec) -> Ecu:
    return Ecu(codec)


@pytest.fixture
def make_loop(codec):
    """``make_loop(cfg_overrides=None, **loop_kwargs) -> (loop, bus, clock)`` under a manual
    clock, no recorder unless given, GC left alone."""
    made = []

    def make(overrides: dict | None = None, bus=None, **kw):
        cfg = with_overrides(Config(), **(overrides or {}))
        bus = bus if bus is not None else FakeBus()
        clock = kw.pop("clock", None) or ManualClock(100.0)
        from bevhil.rt.realtime import RealtimeRequest

        kw.setdefault("realtime", RealtimeRequest(freeze_gc=False, switch_interval_s=None))
        loop = HilLoop(cfg, bus, clock=clock, **kw)
        if isinstance(bus, FakeBus):
            bus.loop = loop
        made.append(loop)
        return loop, bus, clock

    return make
