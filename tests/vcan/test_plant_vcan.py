"""The plant and a scripted ECU as separate processes over vcan0 (python-can socketcan).

``bevhil run`` (socketcan, vcan0, --record) and ``ecu_script.py`` (valid MotorCommands:
Codec encode, AliveCounter + CRC-8) are two processes; the test receives the plant's
frames on its own socket and sends unrelated traffic on a third. Asserts behaviour, never
time (inside UML a system call costs about 31 us): the time base is the plant's SimTime.
"""

from __future__ import annotations

import struct
import time

import can
import numpy as np
import pytest

pytestmark = pytest.mark.vcan

TORQUE = 100.0  # N*m at the motor shaft
PLANT_IDS = (0x200, 0x210, 0x220, 0x300, 0x310)
#: Unrelated traffic: ids the plant does not read, and the plant's own ids as extended
#: frames (the kernel filters match standard frames only).
OTHER = [(0x000, False), (0x0FF, False), (0x101, False), (0x123, False), (0x17F, False),
         (0x181, False), (0x7FF, False), (0x100, True), (0x180, True), (0x1ABCDEF, True)]


@pytest.mark.parametrize("path, extra", [("raw", ()), ("python-can bridge", ("--python-can",))])
def test_plant_and_ecu_processes_over_vcan0(start_plant, start_ecu, observe, path, extra):
    """On the raw path and, with ``--python-can``, on python-can's socketcan bus behind the
    bridge (bevhil.canio.bridge): the same frames, filters, counters and CAN log."""
    obs = observe("vcan0")
    plant = start_plant("vcan0", *extra)
    plant.wait_up(obs)
    ps0 = obs.plant_status()
    assert all(f["PlantState"] != 2 for f in ps0), "Running before any command"

    ecu = start_ecu("vcan0", TORQUE)
    other_sent = 0
    with can.Bus(interface="socketcan", channel="vcan0") as noise:
        mark = len(obs.frames)
        t_end = time.monotonic() + 120.0
        while True:  # unrelated frames while the ECU drives: 10 ids x 20 rounds
            for fid, ext in OTHER:
                noise.send(can.Message(arbitration_id=fid, is_extended_id=ext,
                                       data=struct.pack("<Q", other_sent)))
                other_sent += 1
            time.sleep(0.02)
            ps = obs.plant_status(mark)
            run = [f["SimTime"] for f in ps if f["PlantState"] == 2]
            if other_sent >= 200 and run and run[-1] - run[0] >= 2.0:
                break
            assert plant.alive(), plant.stderr()[-3000:]
            assert time.monotonic() < t_end, (
                f"expected 2 s of SimTime in Running within 120 s, but got states "
                f"{[int(f['PlantState']) for f in ps[-10:]]}")
    summary = ecu.stop()
    obs.wait_for("SafeState once the ECU stopped", lambda p: bool(p) and p[-1]["PlantState"] == 3, 30.0,
                 since=len(obs.frames))
    assert plant.stop() == 0, plant.stderr()[-3000:]
    obs.close()

    # -- physics from the plant's own frames, in frame order --
    # frames between two consecutive Running PlantStatus frames were sent in Running
    motor, battery, vehicle, status = [], [], [], []
    window: list[can.Message] = []
    prev = None
    for m in obs.frames:
        if m.arbitration_id != 0x310:
            window.append(m)
            continue
        f = obs.codec.decode(0x310, m.data)
        state = int(f["PlantState"])
        status.append((f["SimTime"], state, int(f["CommandTimeout"])))
        if state == prev == 2:
            for w in window:
                dst = {0x200: motor, 0x210: battery, 0x220: vehicle}.get(w.arbitration_id)
                if dst is not None:
                    dst.append(obs.codec.decode(w.arbitration_id, w.data))
        prev, window = state, []
    v = np.array([f["VehicleSpeed"] for f in vehicle])  # km/h
    assert len(v) > 50
    assert v[-1] > v[0] + 5.0, f"expected the vehicle to accelerate, speeds {v[0]}..{v[-1]}"
    assert np.all(np.diff(v) >= -0.02), "speed fell while a positive torque was commanded"
    pack_i = np.array([f["PackCurrent"] for f in battery])
    assert np.all(pack_i[len(pack_i) // 4:] > 0.0), "pack current not positive (discharge)"
    soc = np.array([f["SOC"] for f in battery])
    assert soc[-1] < soc[0], f"expected SOC to fall, got {soc[0]} -> {soc[-1]}"
    torque = np.array([f["MotorTorque"] for f in motor])
    assert np.median(torque) == pytest.approx(TORQUE, abs=1.0)

    # -- CommandCounterEcho follows the AliveCounter --
    echo = np.array([int(f["CommandCounterEcho"]) for f in motor])
    assert len(set(echo.tolist())) == 16
    assert np.count_nonzero(np.diff(echo) % 16) > 0.5 * len(echo)
    last_echo = obs.decoded(0x200)[-1]["CommandCounterEcho"]
    assert last_echo == summary["last_counter"]  # the last frame sent was the last accepted
    # exactly: the plant's CAN log holds frames in the order the loop handled them, so
    # every MotorStatus echoes the AliveCounter of the MotorCommand logged before it
    counter, checked = 0, 0
    for m in can.LogReader(plant.run_dir / "can.blf"):
        if m.arbitration_id == 0x100:
            counter = m.data[6] & 0x0F
        elif m.arbitration_id == 0x200:
            assert obs.codec.decode(0x200, m.data)["CommandCounterEcho"] == counter
            checked += 1
    assert checked > 100

    # -- PlantStatus: SafeState with CommandTimeout before the first command and after
    # the last; Running without it in between --
    states = [s for _, s, _ in status]
    first_run = states.index(2)
    assert all(s in (1, 3) for s in states[:first_run])
    assert status[-1][1:] == (3, 1)

    # -- kernel receive filters: only the ECU's frames reached the plant's socket --
    loop = plant.loop()
    assert summary["sent"] > 200 and not summary["errors"]
    assert loop["rx_other"] == 0  # without filters: other_sent frames here
    assert loop["rx_frames"] == summary["sent"]
    reasons = loop["command_reasons"]
    assert reasons["OK"] == summary["sent"]
    assert sum(reasons.values()) == summary["sent"]
    assert loop["control_rejected"] == 0
    assert loop["bus_faults"] == 0 and loop["tx_errors"] == 0

    # -- the CAN log holds the plant's frames and exactly the ECU's, nothing else. (On
    # vcan python-can marks every received frame is_rx=False: the kernel flags frames made
    # on the local host with MSG_DONTROUTE, and every vcan frame is; so ids, not the
    # direction flag, tell received from sent here.)
    ids = [m.arbitration_id for m in can.LogReader(plant.run_dir / "can.blf")]
    assert set(ids) == {0x100, *PLANT_IDS}
    assert ids.count(0x100) == summary["sent"]
    assert len(ids) == plant.meta()["recording"]["frames_logged"]
    assert plant.meta()["bus"]["path"] == path
    if path != "raw":  # every frame through the bridge's threads, none refused
        br = loop["bridge"]["main"]
        assert br["rx_frames"] == summary["sent"] and br["tx_failed"] == 0
        assert br["tx_frames"] == loop["tx_frames"]
