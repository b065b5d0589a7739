"""Fixtures of the real-time loop tests: codec, a fake bus, a scripted ECU encoder, and a
loop factory under a manual clock."""

from __future__ import annotations

import collections
from pathlib import Path

import can
import pytest

from bevhil.canio.codec import Codec
from bevhil.canio.dbc import load_and_check
from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop

DBC_PATH = Path(__file__).resolve().parents[2] / "dbc" / "bevhil.dbc"


@pytest.fixture(scope="session")
def codec() -> Codec:
    return Codec(load_and_check(DBC_PATH)[0])


class FakeBus(can.BusABC):
    """An in-memory bus: ``inject`` queues received frames; ``sent`` lists
    ``(cycle index, Message)`` of everything the loop sent (``loop`` set by the factory)."""

    def __init__(self):
        self.rx = collections.deque()
        self.sent: list[tuple[int, can.Message]] = []
        self.loop = None
        self.channel_info = "fake"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False

    def inject(self, arbitration_id: int, data: bytes, dlc: int | None = None, **kw):
        self.rx.append(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                                   dlc=len(data) if dlc is None else dlc, check=False, **kw))

    def _recv_internal(self, timeout):
        if self.rx:
            return self.rx.popleft(), True
        return None, True

    def send(self, msg, timeout=None):
        self.sent.append((self.loop.sched.k if self.loop else -1, msg))

    def shutdown(self):
        self._is_shutdown = True

    def ids_at(self, frame_id: int) -> list[int]:
        return [k for k, m in self.sent if m.arbitration_id == frame_id]

    def frames(self, frame_id: int) -> list[can.Message]:
        return [m for _, m in self.sent if m.arbitration_id == frame_id]


class Ecu:
    """Encodes valid MotorCommands with a progressing AliveCounter (and bad ones on request)."""

    def __init__(self, codec: Codec):
        self.enc = codec.encoder("MotorCommand")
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
        loop = HilLoop(cfg, bus, clock=clock, codec=codec, **kw)
        if isinstance(bus, FakeBus):
            bus.loop = loop
        made.append(loop)
        return loop, bus, clock

    return make
