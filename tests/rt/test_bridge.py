"""The python-can bridge (bevhil.canio.bridge): the compiled loop on python-can's virtual bus.

Real python-can virtual buses, the loop's and the bridge's real threads, the wall clock;
the ECU side is a second handle on the same virtual channel. Frames are encoded with
cantools and the CRC with crccheck (independent of the plant's tables)."""

from __future__ import annotations

import errno
import itertools
import json
import threading
import time

import can
import cantools
import pytest

from bevhil.canio.bridge import PythonCanBridge
from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.errors import ConfigError
from bevhil.replay.engine import run_replay
from bevhil.rt import rawio
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop, LoopResult
from bevhil.rt.recorder import Recorder
from tests.rt.conftest import DBC_PATH
from tests.rt.test_frame_kinds import FRAME_KINDS, _command

DB = cantools.database.load_file(DBC_PATH)
_channels = itertools.count()


def _channel() -> str:
    return f"bridge-test-{next(_channels)}-{time.monotonic_ns()}"


def _loop(bus, tmp_path, duration_s, **cfg_loop) -> HilLoop:
    cfg = with_overrides(Config(), loop=cfg_loop) if cfg_loop else Config()
    loop = HilLoop(cfg, bus, recorder=Recorder(tmp_path / "run"), duration_s=duration_s)
    loop.prepare()  # compile before the clock starts
    return loop


@pytest.mark.parametrize("kind, frame, reason, other", FRAME_KINDS)
def test_each_frame_kind_reaches_the_compiled_loop_as_on_the_inline_path(
        tmp_path, kind, frame, reason, other):
    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    ecu = can.Bus(interface="virtual", channel=ch)
    try:
        loop = _loop(bus, tmp_path, 0.05)
        assert loop.raw and len(loop.bridges) == 1
        frame = dict(frame)
        data = _command(3, **frame.pop("data_patch", {}))
        dlc = frame.pop("dlc", len(data))
        ecu.send(can.Message(arbitration_id=0x100, data=data[:dlc], dlc=dlc, check=False,
                             is_extended_id=frame.pop("is_extended_id", False), **frame))
        res = loop.run()
    finally:
        ecu.shutdown()
        bus.shutdown()
    counts = res.command_reasons
    if reason is None:
        assert sum(counts.values()) == 0, counts
    else:
        assert counts[reason] == 1 and sum(counts.values()) == 1, counts
    assert res.rx_other == other
    assert res.rx_error_frames == (1 if frame.get("is_error_frame") else 0)
    assert res.rx_frames == 1
    assert res.bridge["main"]["rx_frames"] == 1


def test_closed_loop_over_the_bridge_every_frame_on_the_bus_and_in_the_log(tmp_path):
    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    ecu = can.Bus(interface="virtual", channel=ch)
    got: list[can.Message] = []
    sent = [0]
    stop = threading.Event()

    def ecu_body():  # 40 MotorCommands 10 ms apart (the loop runs 0.6 s); keeps every status
        due = time.monotonic()
        while not stop.is_set():
            if sent[0] < 40:
                ecu.send(can.Message(arbitration_id=0x100, data=_command(sent[0] % 16),
                                     is_extended_id=False))
                sent[0] += 1
            due += 0.01
            while (left := due - time.monotonic()) > 0:
                m = ecu.recv(left)
                if m is not None:
                    got.append(m)
        end = time.monotonic() + 0.2
        while (left := end - time.monotonic()) > 0:
            m = ecu.recv(left)
            if m is not None:
                got.append(m)

    loop = _loop(bus, tmp_path, 0.6)
    loop.cycle_cpu = []
    th = threading.Thread(target=ecu_body, daemon=True)
    th.start()
    try:
        res = loop.run()
    finally:
        stop.set()
        th.join(5)
        ecu.shutdown()
        bus.shutdown()
    assert {k: v for k, v in res.command_reasons.items() if v} == {"OK": 40}
    br = res.bridge["main"]
    # what the loop sent went out, all of it; what the ECU sent came in
    assert br["tx_frames"] == res.tx_frames == len(got) > 0
    assert br["rx_frames"] == res.rx_frames == sent[0]
    assert res.tx_errors == 0 and br["rx_invalid"] == 0
    assert {m.arbitration_id for m in got} == {0x200, 0x210, 0x220, 0x300, 0x310}
    # decoded with cantools: the plant drives (torque 40 N m requested)
    ms = [DB.decode_message(0x200, m.data) for m in got if m.arbitration_id == 0x200]
    assert max(m["MotorTorque"] for m in ms) > 1.0
    # the cycle CPU comes from the compiled loop's own timing rows
    assert len(loop.cycle_cpu) == res.cycles
    run = tmp_path / "run"
    meta = json.loads((run / "meta.json").read_text())
    assert meta["bus"]["path"] == "python-can bridge"
    assert meta["loop"]["bridge"]["main"]["tx_frames"] == br["tx_frames"]
    with can.BLFReader(run / "can.blf") as r:
        log = list(r)
    rx = [m for m in log if m.is_rx]
    tx = [m for m in log if not m.is_rx]
    assert len(rx) == sent[0] and len(tx) == res.tx_frames
    # the run replays bit for bit (trace and the frames in the CAN log)
    _, _, cmp = run_replay(run)
    assert cmp.identical, cmp.divergence and cmp.divergence.text()
    assert cmp.frames[0] == cmp.frames[1] == res.tx_frames


def test_inline_python_can_path_is_still_there(tmp_path):
    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        loop = _loop(bus, tmp_path, 0.02, python_can_path="inline")
        assert not loop.raw and loop.bridges == []
        res = loop.run()
    finally:
        bus.shutdown()
    assert res.cycles > 0 and res.bridge == {}
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    assert meta["bus"]["path"] == "python-can inline"


def test_frame_records_both_ways_keep_id_kind_flags_and_data():
    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    ecu = can.Bus(interface="virtual", channel=ch, fd=True)
    br = PythonCanBridge(bus, "main", LoopResult()).start()
    end = br.loop_end.sock
    end.setblocking(True)
    end.settimeout(2.0)
    try:
        payload = bytes(range(1, 49))
        ecu.send(can.Message(arbitration_id=0x18DAF110, is_extended_id=True, is_fd=True,
                             bitrate_switch=True, data=payload))
        ecu.send(can.Message(arbitration_id=0x7FF, data=b"\x01\x02\x03", is_extended_id=False))
        fd_rec = end.recv(rawio.CANFD_MTU + 1)
        classic = end.recv(rawio.CANFD_MTU + 1)
        assert len(fd_rec) == rawio.CANFD_MTU and len(classic) == rawio.CAN_MTU
        assert rawio.unpack_frame(fd_rec) == (0x18DAF110, True, True, payload)
        assert fd_rec[5] & rawio.CANFD_BRS
        assert rawio.unpack_frame(classic) == (0x7FF, False, False, b"\x01\x02\x03")
        # the loop's records become python-can messages
        end.send(rawio.pack_frame(0x123, b"\xAA" * 12, fd=True, brs=True))
        end.send(rawio.pack_frame(0x1ABCDE, b"\x55", extended=True))
        first = ecu.recv(2.0)
        second = ecu.recv(2.0)
    finally:
        br.stop()
        ecu.shutdown()
        bus.shutdown()
    assert (first.arbitration_id, first.is_fd, first.bitrate_switch, bytes(first.data)) == \
        (0x123, True, True, b"\xAA" * 12)
    assert (second.arbitration_id, second.is_extended_id, second.is_fd, bytes(second.data)) == \
        (0x1ABCDE, True, False, b"\x55")
    assert br.rx_frames == 2 and br.tx_frames == 2


def test_a_classic_frame_with_more_than_eight_bytes_is_counted_not_handed_over():
    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    ecu = can.Bus(interface="virtual", channel=ch)
    br = PythonCanBridge(bus, "main", LoopResult()).start()
    try:
        ecu.send(can.Message(arbitration_id=0x100, data=bytes(12), dlc=12, check=False))
        ecu.send(can.Message(arbitration_id=0x100, data=bytes(8)))
        end = br.loop_end.sock
        end.setblocking(True)
        end.settimeout(2.0)
        rec = end.recv(rawio.CANFD_MTU + 1)
    finally:
        br.stop()
        ecu.shutdown()
        bus.shutdown()
    assert len(rec) == rawio.CAN_MTU and br.rx_invalid == 1 and br.rx_frames == 1


def test_stop_sends_every_frame_the_loop_left_in_the_pair():
    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    ecu = can.Bus(interface="virtual", channel=ch)
    br = PythonCanBridge(bus, "main", LoopResult()).start()
    n = 2000
    for i in range(n):
        br.loop_end.sock.send(rawio.pack_frame(0x200, i.to_bytes(2, "little")))
    br.stop()  # at once: the send thread has most of them still to do
    got = []
    while (m := ecu.recv(0.2)) is not None:
        got.append(int.from_bytes(m.data, "little"))
    ecu.shutdown()
    bus.shutdown()
    assert got == list(range(n)) and br.tx_frames == n


class _FlakyBus(can.BusABC):
    """A virtual bus whose receive and send fail with ENETDOWN while ``down`` is set (an
    interface taken down): python-can's CanOperationError with the errno."""

    def __init__(self, channel: str):
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.down = threading.Event()
        self.channel_info = f"flaky {channel}"
        super().__init__(channel=channel)

    def _fail(self):
        raise can.CanOperationError("interface down", errno.ENETDOWN)

    def _recv_internal(self, timeout):
        if self.down.is_set():
            time.sleep(0.001)
            self._fail()
        return self._inner._recv_internal(timeout)

    def send(self, msg, timeout=None):
        if self.down.is_set():
            self._fail()
        self._inner.send(msg, timeout)

    def shutdown(self):
        super().shutdown()
        self._inner.shutdown()


def test_bus_loss_behind_the_bridge_reopens_and_statuses_flow_again(tmp_path):
    """The interface is deleted at 0.4 s (the old bus fails for good) and is back 0.3 s
    later: the bridge opens a new bus and the statuses go out on it."""
    ch = _channel()
    bus = _FlakyBus(ch)
    ecu = can.Bus(interface="virtual", channel=ch)
    opened: list[can.BusABC] = []
    down_at: list[float] = []

    def reopen():
        if not down_at or time.monotonic() < down_at[0] + 0.3:
            raise can.CanOperationError("no such device", errno.ENODEV)
        new = can.Bus(interface="virtual", channel=ch)
        opened.append(new)
        return new

    cfg = Config()
    loop = HilLoop(cfg, bus, recorder=Recorder(tmp_path / "run"), duration_s=2.0, reopen=reopen)
    loop.prepare()
    stamps: list[float] = []

    def ecu_body():
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            m = ecu.recv(0.05)
            if m is not None:
                stamps.append(time.monotonic())

    def outage():
        time.sleep(0.4)
        down_at.append(time.monotonic())
        bus.down.set()

    threads = [threading.Thread(target=f, daemon=True) for f in (ecu_body, outage)]
    for t in threads:
        t.start()
    try:
        res = loop.run()
    finally:
        for t in threads:
            t.join(6)
        ecu.shutdown()
        for b in (bus, *opened):
            b.shutdown()
    assert res.bus_faults == 1, res
    assert res.bus_reopens == 1 and len(opened) == 1 and res.bus_reopen_failures == 0
    assert 0.3 < res.bus_lost_s < 1.6, res.bus_lost_s
    assert res.tx_errors > 0 and res.tx_errors_by_errno.get("ENETDOWN", 0) > 0
    assert res.bus_errors.get("ENETDOWN", 0) > 0
    assert loop.bus is opened[-1]  # the loop's bus is the reopened one
    # the frames the bus refused: counted, and one event for the run of failures
    br = res.bridge["main"]
    assert br["tx_failed"] == res.tx_errors
    events = [json.loads(ln) for ln in
              (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    runs = [e["bridge"] for e in events if "bridge" in e]
    assert [r["errno"] for r in runs] == ["ENETDOWN"]
    assert runs[0]["frames"] == res.tx_errors and runs[0]["last_t"] > runs[0]["first_t"]
    assert any("bus lost" in e["message"] for e in events)  # the bridge thread's log line
    # statuses reached the ECU after the outage, through the reopened bus
    t_end = max(stamps)
    assert sum(1 for s in stamps if s > t_end - 0.5) > 50


def test_python_can_path_is_validated():
    with pytest.raises(ConfigError, match=r'loop.python_can_path: expected one of "bridge", '
                                          r'"inline", but got "fast"'):
        with_overrides(Config(), loop={"python_can_path": "fast"})


def test_a_manual_clock_keeps_the_cycle_inline():
    """The compiled loop reads CLOCK_MONOTONIC itself: under a ManualClock (tests that
    step time) the cycle runs in Python even with the bridge asked for."""
    bus = can.Bus(interface="virtual", channel=_channel())
    try:
        loop = HilLoop(Config(), bus, clock=ManualClock(), duration_s=0.01)
        assert loop.bridges == [] and not loop.raw
    finally:
        bus.shutdown()


def test_a_full_pair_keeps_the_frames_and_the_receive_thread_alive():
    """The loop's end stops reading (a loop seconds behind): the pair fills, the receive
    thread waits for room instead of dying or dropping, and every frame arrives once the
    loop reads again."""
    import socket

    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    ecu = can.Bus(interface="virtual", channel=ch)
    br = PythonCanBridge(bus, "main", LoopResult())
    end = br.loop_end.sock
    for s in (end, br._sock):  # a small pair: full after a few dozen records
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    br.start()
    n = 400
    try:
        for i in range(n):
            ecu.send(can.Message(arbitration_id=0x100, data=i.to_bytes(2, "little")))
        deadline = time.monotonic() + 10.0
        while br.rx_waits == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert br.rx_waits > 0, "the pair never filled"
        end.setblocking(True)
        end.settimeout(2.0)
        got = [int.from_bytes(rawio.unpack_frame(end.recv(rawio.CANFD_MTU + 1))[3], "little")
               for _ in range(n)]
    finally:
        br.stop()
        ecu.shutdown()
        bus.shutdown()
    assert got == list(range(n)) and br.rx_frames == n
