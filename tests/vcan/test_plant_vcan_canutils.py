"""The plant against independent peers: Debian's can-utils on vcan0.

- ``cansend`` sends MotorCommands built here byte by byte from docs/can-interface.md (CRC
  from crccheck), one process per frame as a shell loop would, and the
  plant obeys; ``candump -L`` records the traffic and ``bevhil jitter`` analyses it.
- ``cangen -g 0`` floods random frames at full speed: random ids (the kernel's receive
  filters keep them from the plant) and random lengths and data on the command id (the
  plant rejects each one and counts it by reason), and the plant keeps running and stops
  cleanly on SIGTERM.

Behaviour, not time: inside UML a fork costs about 37 ms, so ``cansend`` manages about
40 frames/s; the command timeout (100 ms) still holds.
"""

from __future__ import annotations

import json
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil.rt.timing import TIMING_COLUMNS, read_timing

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
TORQUE = 100.0
N_CANSEND = 120
N_FLOOD = 20000
PLANT_MESSAGES = {"MotorStatus": 0.010, "BatteryStatus": 0.010, "VehicleStatus": 0.020,
                  "BatteryLimits": 0.100, "PlantStatus": 0.100}


@pytest.fixture(autouse=True)
def _can_utils():
    missing = [t for t in ("cansend", "candump", "cangen") if shutil.which(t) is None]
    if missing:
        pytest.fail(f"expected can-utils on PATH (make sysdeps), but {missing} are missing")


def motor_command(torque_nm: float, counter: int, mode: int = 1, enable: int = 1) -> bytes:
    """MotorCommand by the byte table of docs/can-interface.md, independent of the Codec."""
    head = struct.pack("<hhBBB", round(torque_nm / 0.1), 0, mode | enable << 4, 0,
                       counter & 0x0F)
    return head + bytes([Crc8SaeJ1850.calc(head)])


def test_motor_command_bytes_match_the_documented_example():
    ex = struct.pack("<hhBBB", 1500, 3000, 0x11, 0, 5)
    assert (ex + bytes([Crc8SaeJ1850.calc(ex)])).hex().upper() == "DC05B80B11000597"
    assert motor_command(150.0, 5)[:2] == bytes.fromhex("DC05")


def _jitter(capture, tmp_path) -> dict:
    out = tmp_path / "jitter.json"
    r = subprocess.run([sys.executable, "-m", "bevhil", "jitter", str(capture), "--dbc",
                        "dbc/bevhil.dbc", "--json", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def test_cansend_drives_the_plant_and_candump_capture_feeds_bevhil_jitter(
        start_plant, observe, tmp_path):
    obs = observe("vcan0")
    plant = start_plant("vcan0")
    plant.wait_up(obs)
    capture = tmp_path / "candump.log"
    with open(capture, "wb") as f:
        dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=f,
                                stderr=subprocess.PIPE)
    try:
        time.sleep(0.3)  # candump's socket is bound
        frames = [motor_command(TORQUE, c % 16).hex().upper() for c in range(N_CANSEND)]
        mark = len(obs.frames)
        send = subprocess.run(["sh", "-c", 'for f in "$@"; do cansend vcan0 "100#$f" || '
                               'exit 1; done', "cansend-loop", *frames],
                              capture_output=True, text=True, timeout=120)
        assert send.returncode == 0, send.stderr
        obs.wait_for("SafeState after the last cansend",
                     lambda p: bool(p) and p[-1]["PlantState"] == 3, 30.0,
                     since=len(obs.frames))
        time.sleep(0.3)  # a little plant traffic after the commands
    finally:
        dump.send_signal(signal.SIGTERM)
        dump.wait(10)
    assert plant.stop() == 0, plant.stderr()[-3000:]

    # the plant obeyed: Running, the car accelerated, the echo followed cansend's counters
    ps = obs.plant_status(mark)
    assert any(f["PlantState"] == 2 for f in ps)
    speeds = [f["VehicleSpeed"] for f in obs.decoded(0x220, mark)]
    assert max(speeds) > 1.0, f"expected the car to move, max speed {max(speeds)} km/h"
    echoes = {int(f["CommandCounterEcho"]) for f in obs.decoded(0x200, mark)}
    assert len(echoes) >= 12
    assert obs.decoded(0x200)[-1]["CommandCounterEcho"] == (N_CANSEND - 1) % 16
    loop = plant.loop()
    reasons = loop["command_reasons"]
    assert reasons["OK"] == N_CANSEND, reasons
    assert sum(reasons.values()) == N_CANSEND
    assert loop["rx_other"] == 0

    # candump -L saw every cansend frame and the plant's cyclic traffic
    lines = capture.read_text().splitlines()
    assert sum(" 100#" in ln for ln in lines) == N_CANSEND
    result = _jitter(capture, tmp_path)
    assert result["schema"] == "bevhil.jitter/2"
    by_name = {m["name"]: m for m in result["messages"]}
    assert set(PLANT_MESSAGES) | {"MotorCommand"} <= set(by_name)
    assert by_name["MotorCommand"]["count"] == N_CANSEND
    assert by_name["MotorStatus"]["count"] > 100
    for name, period in PLANT_MESSAGES.items():
        m = by_name[name]
        assert m["nominal_period_s"] == pytest.approx(period)
        # never more frames than the cycle time allows; at least a fifth of them even
        # with UML skipping cycles (the loop sends nothing for a skipped deadline)
        span = m["last_s"] - m["first_s"]
        assert 0.2 * span / period <= m["count"] - 1 <= 1.02 * span / period + 1, name
        if m["count"] >= 3:
            # near the cycle time: some periods at it, the mean stretched only by cycles
            # the loop skipped (inside UML cansend's forks take the only CPU for ~37 ms
            # each: about half the cycles of this test are skipped there)
            assert m["period"]["min_s"] <= period * 1.2, name
            assert period * 0.8 <= m["period"]["mean_s"] <= period * 4.0, name


def test_cangen_flood_is_filtered_or_counted_and_the_plant_keeps_running(
        start_plant, start_ecu, observe):
    obs = observe("vcan0")
    plant = start_plant("vcan0")
    plant.wait_up(obs)

    # 1. random ids at full speed while the ECU drives: the kernel filters are the first
    # line of defence, only frames that happen to carry 0x100 or 0x180 reach the plant
    ecu = start_ecu("vcan0", TORQUE)
    obs.wait_running(120.0, since=len(obs.frames), sim_s=0.3)
    mark = len(obs.frames)
    r = subprocess.run(["cangen", "vcan0", "-g", "0", "-I", "r", "-L", "r", "-D", "r",
                        "-n", str(N_FLOOD)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = ecu.stop()
    # (cangen's random ids include the plant's own status ids, so the observer's frames
    # are no witness during this flood: the plant's timing.bin is, below)

    # 2. random lengths and data on the command id: every frame reaching the plant is
    # validated and counted by reason; the plant is in SafeState without its ECU
    obs.wait_for("SafeState after the ECU stopped",
                 lambda p: bool(p) and p[-1]["PlantState"] == 3, 30.0, since=len(obs.frames))
    r = subprocess.run(["cangen", "vcan0", "-g", "0", "-I", "100", "-L", "r", "-D", "r",
                        "-n", str(N_FLOOD)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    mark = len(obs.frames)
    after = obs.wait_for("PlantStatus after the floods", lambda p: len(p) >= 3, 30.0,
                         since=mark)
    assert after[-1]["SimTime"] > after[0]["SimTime"]  # still integrating
    assert after[-1]["PlantState"] == 3
    assert plant.alive()
    assert plant.stop() == 0, plant.stderr()[-3000:]

    loop = plant.loop()
    reasons = loop["command_reasons"]
    rejected = sum(n for k, n in reasons.items() if k != "OK")
    assert loop["rx_other"] == 0  # random ids never reached the socket
    # every frame read was a command or PlantControl frame; the rest of the random ids
    # were dropped by the kernel: at most phase 1's share (2 ids in 2048) got through
    assert loop["rx_frames"] == sum(reasons.values()) + loop["control_rejected"]
    assert loop["rx_frames"] <= summary["sent"] + N_FLOOD + N_FLOOD * 8 // 2048 + 20
    # the plant's CAN log holds the command frames in the order the loop judged them:
    # the ECU's frames all arrived, and each one is accepted unless the frame before it
    # was a random one whose CRC happened to pass (1 in 256), which moved the counter
    # reference; such random frames may themselves be accepted
    ecu_frames = {motor_command(TORQUE, c) for c in range(16)}
    commands = [bytes(m.data) for m in can.LogReader(plant.run_dir / "can.blf")
                if m.arbitration_id == 0x100]
    assert len(commands) == sum(reasons.values())
    assert sum(c in ecu_frames for c in commands) == summary["sent"]
    lucky = [len(c) == 8 and c not in ecu_frames and Crc8SaeJ1850.calc(c[:7]) == c[7]
             for c in commands]
    after_lucky = sum(c in ecu_frames and lucky[i - 1] for i, c in enumerate(commands) if i)
    assert summary["sent"] - after_lucky <= reasons["OK"] <= summary["sent"] + sum(lucky), \
        (reasons, after_lucky, sum(lucky))
    assert reasons["WRONG_LENGTH"] > 0 and reasons["BAD_CHECKSUM"] > 0
    # what the socket's receive buffer held; the kernel drops the rest of a burst
    assert rejected >= 1000, reasons
    assert loop["final_state"] == "SAFE_STATE"
    assert loop["bus_faults"] == 0

    # the random-id flood never took the plant out of Running: per executed cycle, the
    # states are (Ready | SafeState)*, then one unbroken Running block (ECU + flood 1),
    # then SafeState (flood 2) to the end
    _, rows = read_timing(plant.run_dir / "timing.bin")
    state = rows[:, TIMING_COLUMNS.index("state")].astype(int)
    running = np.flatnonzero(state == 2)
    assert running.size > 300
    assert np.all(state[running[0]:running[-1] + 1] == 2)
    assert np.all(np.isin(state[:running[0]], (1, 3)))
    assert np.all(state[running[-1] + 1:] == 3)
