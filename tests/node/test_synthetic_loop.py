"""The real loop (``HilLoop``) on the synthetic mapping, on python-can's ``virtual`` bus
under a manual clock: the 29-bit Motorola command is accepted, the multiplexed message
goes out cycling its mux values, the 64-byte status goes out as CAN FD with bit-rate
switching. Frames are built and read with cantools; checksums are computed in the test.
"""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import can
import cantools
import pytest

from bevhil.config import Config
from bevhil.node.mapping import load_mapping
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop, PlantState
from bevhil.rt.realtime import RealtimeRequest

DATA = Path(__file__).resolve().parents[1] / "data"
CMD_ID, MUX_ID, FD_ID = 0x18DA0DF1, 0x3A0, 0x18FF40C0


def _crc(data: bytes, width: int, poly: int, init: int, xorout: int) -> int:
    top, mask = 1 << (width - 1), (1 << width) - 1
    reg = init
    for byte in data:
        reg ^= byte << (width - 8)
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & mask if reg & top else (reg << 1) & mask
    return reg ^ xorout


def command(db, counter: int, torque: float, *, enable: int = 1, bad_crc: bool = False) -> bytes:
    data = bytearray(db.get_message_by_name("VCU_TorqueReq").encode({
        "VCU_Checksum": 0, "VCU_Counter": counter % 16, "VCU_Mode": "Torque",
        "VCU_Enable": enable, "VCU_TorqueReq": torque, "VCU_SpeedReq": 0.0}))
    data[0] = _crc(data[1:], 8, 0x2F, 0xFF, 0xFF) ^ (0x5A if bad_crc else 0)  # CRC-8/AUTOSAR
    return bytes(data)


@pytest.fixture
def rig():
    mapping = load_mapping(DATA / "synthetic_fd.mapping.toml")
    db = cantools.database.load_file(DATA / "synthetic_fd.dbc")
    channel = f"bevhil-synth-{uuid.uuid4().hex}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    yield mapping, db, plant_bus, peer
    plant_bus.shutdown()
    peer.shutdown()


def test_29_bit_command_mux_cycling_and_fd_frames_through_the_loop(rig):
    mapping, db, plant_bus, peer = rig
    sent = {"ok": 0}
    states = []

    def on_cycle(loop):
        states.append(loop.state)
        k = loop.sched.k
        if k % 10 == 0 and k < 400:  # a command every 10 ms for 0.4 s, then silence
            i = k // 10
            peer.send(can.Message(arbitration_id=CMD_ID, is_extended_id=True,
                                  data=command(db, i, 80.0)))
            sent["ok"] += 1
        if k == 205:  # a bad checksum, the same id as an 11-bit frame, a classic FD id
            peer.send(can.Message(arbitration_id=CMD_ID, is_extended_id=True,
                                  data=command(db, 99, 80.0, bad_crc=True)))
            peer.send(can.Message(arbitration_id=CMD_ID & 0x7FF, is_extended_id=False,
                                  data=command(db, 99, 80.0)))

    loop = HilLoop(Config(), plant_bus, clock=ManualClock(100.0), mapping=mapping,
                   duration_s=0.6, on_cycle=on_cycle,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    res = loop.run()
    assert res.command_reasons["OK"] == sent["ok"] == 40
    assert res.command_reasons["BAD_CHECKSUM"] == 1
    assert sum(res.command_reasons.values()) == 41
    assert res.rx_other == 1  # the 11-bit frame is not the 29-bit command
    assert PlantState.RUNNING in states
    assert states[-1] == PlantState.SAFE_STATE  # 100 ms after the last command

    frames = []
    while (m := peer.recv(0.0)) is not None:
        frames.append(m)
    mux = [m for m in frames if m.arbitration_id == MUX_ID]
    fd = [m for m in frames if m.arbitration_id == FD_ID]
    assert len(mux) == len(fd) == 60  # 10 ms each over 0.6 s
    # the multiplexed message cycles 0, 1, 2 and carries that value's signals
    ids = [db.decode_message(MUX_ID, m.data)["PT_MuxId"] for m in mux]
    assert ids == [0, 1, 2] * 20
    assert all(not m.is_fd and not m.is_extended_id and len(m.data) == 8 for m in mux)
    dec = [db.decode_message(MUX_ID, m.data) for m in mux]
    volts = [d["PT_BattVoltage"] for d in dec if d["PT_MuxId"] == 0]
    socs = [d["PT_BattSOC"] for d in dec if d["PT_MuxId"] == 1]
    limits = [d["PT_MaxDischarge"] for d in dec if d["PT_MuxId"] == 2]
    assert all(200.0 < v < 400.0 for v in volts)
    assert all(0.0 < s <= 100.0 for s in socs)
    assert all(x > 0.0 for x in limits)
    # the FD frames: 29-bit, 64 bytes, BRS, counter and CRC-16 valid
    assert all(m.is_fd and m.bitrate_switch and m.is_extended_id and len(m.data) == 64
               for m in fd)
    dfd = [db.decode_message(FD_ID, m.data) for m in fd]
    assert [d["FD_Counter"] for d in dfd] == list(range(60))
    assert all(d["FD_Checksum"] == _crc(m.data[2:], 16, 0x1021, 0xFFFF, 0) for d, m in zip(dfd, fd))
    running = [d for d in dfd if d["FD_PlantState"] == "Running"]
    assert len(running) > 20
    assert all(d["FD_MotorTorque"] == pytest.approx(80.0, abs=0.5) for d in running[2:])
    speeds = [d["FD_VehicleSpeed"] for d in running]
    assert speeds[-1] > speeds[0] + 0.5  # km/h: the car accelerates
    echoes = [d["FD_CounterEcho"] for d in running]
    assert set(echoes) <= set(range(16)) and len(set(echoes)) > 5
    assert all(d["FD_PlantState"] == "Safe" and d["FD_CmdTimeout"] == 1 for d in dfd[-5:])
    assert any(d["FD_ChecksumErr"] == 1 for d in dfd)  # the bad checksum was flagged
    assert math.isfinite(res.sim_time_s) and res.sim_time_s == pytest.approx(0.6, abs=2e-3)
