"""The raw fast path (bevhil.rt.rawio) over an AF_UNIX SOCK_SEQPACKET pair carrying
``struct can_frame`` / ``canfd_frame`` records: the same compiled waiting, recvmsg (with
kernel receive timestamps), node cycle and send as on an AF_CAN socket, which this kernel
lacks (the vcan tests run it on AF_CAN inside user-mode Linux). The peer is a separate
process holding the other end of the pair."""

from __future__ import annotations

import socket
import subprocess
import sys
import textwrap
import time

import can
import cantools
import numpy as np
import pytest

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.rt import rawio
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import TIMING_COLUMNS, read_timing
from tests.rt.conftest import DBC_PATH

DB = cantools.database.load_file(DBC_PATH)

PEER = textwrap.dedent(r"""
    import socket, struct, sys, time
    import cantools
    from crccheck.crc import Crc8SaeJ1850
    from bevhil.rt.rawio import pack_frame
    fd, dbc, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
    db = cantools.database.load_file(dbc)
    sock = socket.socket(fileno=fd)
    sock.settimeout(0.002)
    def command(counter, **patch):
        data = bytearray(db.encode_message("MotorCommand", {"TorqueRequest": 80.0, "SpeedRequest": 0,
            "ControlMode": 1, "Enable": 1, "AliveCounter": counter % 16, "Checksum": 0}))
        data[7] = Crc8SaeJ1850.calc(bytes(data[:7]))
        return bytes(data)
    odd = [pack_frame(0x100, command(0), rtr=True), pack_frame(0x100, command(0), extended=True),
           pack_frame(0x100, command(0).ljust(12, b"\0"), fd=True), pack_frame(0x123, b"\x01")]
    got = []
    print("ready", flush=True)
    t_end = time.monotonic() + float(sys.argv[4])
    n = 0
    due = time.monotonic()
    def send(rec):  # the plant stops reading at its end: never block on a full queue
        try:
            sock.send(rec, socket.MSG_DONTWAIT)
        except (BlockingIOError, TimeoutError):
            pass
    while time.monotonic() < t_end:
        send(pack_frame(0x100, command(n)))
        if n == 50:
            for rec in odd:
                send(rec)
        n += 1
        due += 0.01
        while time.monotonic() < due:
            try:
                got.append(sock.recv(72))
            except (TimeoutError, BlockingIOError):
                pass
    with open(out, "wb") as fh:
        for rec in got:
            fh.write(struct.pack("<H", len(rec)) + rec)
    print(n)
""")


@pytest.fixture
def pair():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    yield a, b
    a.close()
    b.close()


def _read_records(path):
    data = open(path, "rb").read()
    out, i = [], 0
    while i < len(data):
        n = int.from_bytes(data[i:i + 2], "little")
        out.append(data[i + 2:i + 2 + n])
        i += 2 + n
    return out


def test_raw_path_with_a_peer_process(pair, tmp_path):
    a, b = pair
    cfg = with_overrides(Config(), recording={"can_log": "can.blf"})
    rec = Recorder(tmp_path / "run", can_log="can.blf", period_s=1e-3)
    loop = HilLoop(cfg, rawio.RawSocket.from_socket(a, "pair0"), recorder=rec, duration_s=2.0,
                   realtime=RealtimeRequest(freeze_gc=False))
    assert loop.raw
    loop.prepare()  # compile before the peer starts sending
    out = tmp_path / "peer.bin"
    peer = subprocess.Popen([sys.executable, "-c", PEER, str(b.fileno()), str(DBC_PATH), str(out), "2.2"],
                            pass_fds=(b.fileno(),), stdout=subprocess.PIPE, text=True)
    b.close()
    assert peer.stdout.readline() == "ready\n"  # imports done: its commands start now
    res = loop.run()
    sent = int(peer.communicate(timeout=30)[0])
    assert res.final_state == "RUNNING"
    # the odd frames: RTR and FD on the command id are WRONG_FORMAT; the 29-bit 0x100 and
    # 0x123 are other messages
    assert res.command_reasons["WRONG_FORMAT"] == 2
    assert res.rx_other == 2
    assert res.command_reasons["OK"] >= 150
    assert res.rx_frames == sum(res.command_reasons.values()) + res.rx_other <= sent + 4
    # what the plant sent, read by the peer and decoded with cantools
    recs = [rawio.unpack_frame(r) for r in _read_records(out)]
    ids = [fid for fid, ext, fd, _ in recs]
    assert set(ids) == {0x200, 0x210, 0x220, 0x300, 0x310}
    assert 180 <= ids.count(0x210) <= 201 and 18 <= ids.count(0x310) <= 21
    speeds = [DB.decode_message(0x220, d)["VehicleSpeed"] for fid, _, _, d in recs if fid == 0x220]
    assert speeds[-1] > 1.0 and speeds == sorted(speeds)
    # the run directory: every cycle in timing.bin; the CAN log has both directions with
    # the kernel's receive timestamps on the wall clock
    _, rows = read_timing(tmp_path / "run" / "timing.bin")
    col = {n: i for i, n in enumerate(TIMING_COLUMNS)}
    cyc, skipped = rows[:, col["cycle"]].astype(int), rows[:, col["skipped"]].astype(int)
    assert len(rows) == res.cycles
    assert np.all(cyc[1:] - cyc[:-1] == 1 + skipped[:-1])
    frames = list(can.LogReader(str(tmp_path / "run" / "can.blf")))
    rx = [m for m in frames if m.is_rx]
    tx = [m for m in frames if not m.is_rx]
    assert len(rx) == res.rx_frames and len(tx) == res.tx_frames
    assert abs(rx[0].timestamp - time.time()) < 60
    assert any(m.is_fd for m in rx) and any(m.is_remote_frame for m in rx)
    assert all(b.timestamp >= a.timestamp - 0.01 for a, b in zip(rx, rx[1:]))


def test_send_errors_are_counted_and_never_stop_the_loop(pair):
    # nobody reads the other end: the socket's buffer fills and send fails with EAGAIN
    a, b = pair
    a.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    loop = HilLoop(Config(), rawio.RawSocket.from_socket(a, "pair0"), duration_s=1.0,
                   realtime=RealtimeRequest(freeze_gc=False))
    loop.shell_cpu = []
    res = loop.run()
    assert res.cycles + res.skipped >= 999  # every deadline of the second, run or dropped
    # a send error every cycle still hands a ring set to the shell every ~10 cycles
    assert len(loop.shell_cpu) >= res.cycles // loop.raw_chunk - 2
    assert res.tx_errors > 0 and res.tx_errors == res.tx_errors_by_errno.get("EAGAIN", 0)
    assert res.tx_frames + res.tx_errors == sum(
        1000 // e for e in (10, 10, 20, 100, 100)) or res.skipped > 0
    assert res.bus_faults == 0  # a full queue is no bus loss


def test_ten_kilohertz_mode(pair):
    """10 kHz on the raw path: a 100 us period, statuses every 100 (10 ms) and 1,000 cycles."""
    a, b = pair
    cfg = with_overrides(Config(), loop={"rate_hz": 10000.0, "spin_s": 5e-5})
    loop = HilLoop(cfg, rawio.RawSocket.from_socket(a, "pair0"), duration_s=0.5,
                   realtime=RealtimeRequest(freeze_gc=False))
    assert loop.period == 1e-4 and loop.raw_chunk == 100
    assert {n: e for n, _, e, _ in loop.tables.schedule()} == {
        "MotorStatus": 100, "BatteryStatus": 100, "VehicleStatus": 200, "BatteryLimits": 1000,
        "PlantStatus": 1000}
    b.setblocking(False)
    res = loop.run()
    got = []
    while True:
        try:
            got.append(rawio.unpack_frame(b.recv(72))[0])
        except BlockingIOError:
            break
    assert res.cycles + res.skipped >= 4900
    # every status frame of the 0.5 s, skipped deadlines or not (they go out late)
    assert got.count(0x200) == 50 and got.count(0x220) == 25 and got.count(0x310) == 5
    # plant time keeps to the deadlines (dropped ones stepped in the next cycle): after
    # cycle k it has stepped k + 1 periods; deadlines a stall dropped at the very end have no
    # next cycle (seen once under load: 0.499 s)
    assert loop.plant.t == pytest.approx((res.last_cycle + 1) * 1e-4 - res.sim_time_lost_s,
                                         abs=1e-9)
    assert res.last_cycle >= 4900
