"""The plant and the reference ECU on the synthetic CAN FD mapping, as processes on vcan0.

``tests/data/synthetic_fd.mapping.toml``: a 29-bit Motorola command with CRC-8/AUTOSAR, a
multiplexed battery message (mux 0/1/2) and a 64-byte 29-bit CAN FD status with bit-rate
switching and CRC-16. vcan carries CAN FD frames when its MTU is at least CANFD_MTU (72);
the harness's vcan0 has the kernel's default, which is CANXL_MTU (2060) on the 7.2 guest
kernel, and a CAN XL MTU accepts FD frames too. Checked from the plant's CAN log (cantools,
checksums computed here), its meta.json, the test's own FD socket and the ECU's summary.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from tests.vcan.conftest import CONFIG, PLANT_START_TIMEOUT_S, ROOT, _env

pytestmark = pytest.mark.vcan

DATA = ROOT / "tests" / "data"
CMD, MUX, FD = 0x18DA0DF1, 0x3A0, 0x18FF40C0
CANFD_MTU = 72


def _crc(data: bytes, width: int, poly: int, init: int, xorout: int) -> int:
    top, mask = 1 << (width - 1), (1 << width) - 1
    reg = init
    for byte in data:
        reg ^= byte << (width - 8)
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & mask if reg & top else (reg << 1) & mask
    return reg ^ xorout


class FdObserver:
    """The test's own CAN FD socket, kernel-filtered to the plant's two messages."""

    def __init__(self, channel: str):
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._bus = can.Bus(interface="socketcan", channel=channel, fd=True, can_filters=[
            {"can_id": MUX, "can_mask": 0x7FF, "extended": False},
            {"can_id": FD, "can_mask": 0x1FFFFFFF, "extended": True}])
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            msg = self._bus.recv(0.1)
            if msg is not None:
                self.frames.append(msg)

    def close(self):
        self._stop.set()
        self._thread.join(5.0)
        self._bus.shutdown()

    def plant_status(self) -> list:  # what PlantProc.wait_up asks for
        return [m for m in self.frames if m.arbitration_id == FD]


def test_fd_mapping_plant_and_ecu_processes_over_vcan0(tmp_path, start_plant):
    mtu = int(Path("/sys/class/net/vcan0/mtu").read_text())
    if mtu < CANFD_MTU:
        pytest.fail(f"vcan0: expected an MTU of at least {CANFD_MTU} (CAN FD), but got {mtu}: "
                    f"ip link set vcan0 mtu {CANFD_MTU}", pytrace=False)
    db = cantools.database.load_file(DATA / "synthetic_fd.dbc")
    mapping = DATA / "synthetic_fd.mapping.toml"
    obs = FdObserver("vcan0")
    try:
        plant = start_plant("vcan0", "--mapping", str(mapping))
        plant.wait_up(obs)
        ecu_dir = tmp_path / "ecu"
        ecu = subprocess.run(
            [sys.executable, "-m", "bevhil", "ecu", "--config", str(CONFIG), "--mapping",
             str(mapping), "--interface", "socketcan", "--channel", "vcan0", "--scenario",
             "hill-up", "--duration", "5", "--record", str(ecu_dir), "--start-timeout", "60"],
            cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL, capture_output=True, text=True,
            timeout=PLANT_START_TIMEOUT_S)
        assert ecu.returncode == 0, ecu.stderr[-3000:]
        assert plant.stop() == 0, plant.stderr()[-3000:]
    finally:
        obs.close()
    summary = json.loads((ecu_dir / "ecu-summary.json").read_text())
    assert summary["ok"] and summary["status_rejected"] == {}
    assert summary["echoes"] > 0.3 * summary["commands_sent"]
    assert 0.0 < summary["final_soc_pct"] < summary["initial_soc_pct"]
    loop = plant.loop()
    reasons = loop["command_reasons"]
    assert reasons["OK"] == summary["commands_sent"] and sum(reasons.values()) == reasons["OK"]
    assert loop["rx_other"] == 0 and loop["tx_errors"] == 0

    # what the test's own FD socket received
    seen_fd = [m for m in obs.frames if m.arbitration_id == FD]
    assert len(seen_fd) > 100
    assert all(m.is_fd and m.bitrate_switch and m.is_extended_id and len(m.data) == 64
               for m in seen_fd)
    # the plant's CAN log
    frames = list(can.LogReader(str(plant.run_dir / "can.blf")))
    cmd = [m for m in frames if m.arbitration_id == CMD]
    mux = [m for m in frames if m.arbitration_id == MUX]
    fd = [m for m in frames if m.arbitration_id == FD]
    assert len(cmd) == summary["commands_sent"]
    assert all(m.is_extended_id and not m.is_fd and len(m.data) == 8 for m in cmd)
    dc = [db.decode_message(CMD, m.data) for m in cmd]
    assert all(m.data[0] == _crc(m.data[1:], 8, 0x2F, 0xFF, 0xFF) for m in cmd)
    assert np.all(np.diff([d["VCU_Counter"] for d in dc]) % 16 == 1)
    assert {str(d["VCU_Mode"]) for d in dc} == {"Torque"}
    assert max(d["VCU_TorqueReq"] for d in dc) > 50.0
    assert all(not m.is_extended_id and not m.is_fd and len(m.data) == 8 for m in mux)
    ids = [db.decode_message(MUX, m.data)["PT_MuxId"] for m in mux]
    assert len(ids) > 100 and all((b - a) % 3 == 1 for a, b in zip(ids, ids[1:]))
    assert all(m.is_fd and m.bitrate_switch and m.is_extended_id and len(m.data) == 64 for m in fd)
    df = [db.decode_message(FD, m.data) for m in fd]
    assert all(d["FD_Checksum"] == _crc(m.data[2:], 16, 0x1021, 0xFFFF, 0) for d, m in zip(df, fd))
    assert np.all(np.diff([d["FD_Counter"] for d in df]) % 256 == 1)
    run = [d for d in df if d["FD_PlantState"] == "Running"]
    assert len(run) > 100
    v = np.array([d["FD_VehicleSpeed"] for d in run])  # km/h, the hill-up ramp
    assert v[0] < 3.0 and v.max() > 20.0
    assert run[-1]["FD_SimTime"] > run[0]["FD_SimTime"] + 3.0
    assert df[-1]["FD_PlantState"] == "Safe" and df[-1]["FD_CmdTimeout"] == 1
