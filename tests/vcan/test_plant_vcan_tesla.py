"""The plant and the reference ECU on a production car's DBC, as separate processes on vcan0.

``bevhil run --mapping`` and ``bevhil ecu --mapping`` with
``tests/data/tesla_model3_party.mapping.toml`` over opendbc's ``tesla_model3_party.dbc``
(``pip install opendbc``): the ECU commands torque in DI_torque (0x108), the plant answers
in DI_speed, DI_systemStatus and ESP_wheelSpeeds, every frame with Tesla's checksum and
counter. Then can-utils as a third node: ``cansend`` frames built here (checksum computed
here, by Tesla's formula), one of them with a wrong checksum.

What is checked comes from the plant's own records (meta.json, can.blf decoded with
cantools from the Tesla DBC) and the ECU's summary, never from wall-clock times: inside
user-mode Linux a system call costs about 31 us and a fork about 37 ms.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from tests.vcan.conftest import CONFIG, PLANT_START_TIMEOUT_S, ROOT, _env

pytestmark = pytest.mark.vcan

DATA = ROOT / "tests" / "data"
CMD, SPEED, STATUS, WHEELS = 0x108, 0x257, 0x118, 0x175
DURATION = 8.0  # s of the hill-up: the 5.6 s ramp to 9 m/s, then the hold


def tesla_dbc() -> Path:
    spec = importlib.util.find_spec("opendbc")
    if spec is None:
        why = "opendbc is not installed (pip install opendbc; it is in the test extra)"
        if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(f"{why}; CI=true, so this is a failure, not a skip", pytrace=False)
        pytest.skip(why)
    return Path(spec.submodule_search_locations[0]) / "dbc" / "tesla_model3_party.dbc"


def tesla_checksum(frame_id: int, data: bytes, checksum_byte: int) -> int:
    """(sum of the other bytes + id low byte + id high byte) & 0xFF, as opendbc has it."""
    total = (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF)
    return (total + sum(b for i, b in enumerate(data) if i != checksum_byte)) & 0xFF


class TeslaObserver:
    """The test's own socket: every frame of the plant's three messages, kernel-filtered."""

    def __init__(self, channel: str, db):
        self.db = db
        self.frames: list[can.Message] = []
        self._stop = threading.Event()
        self._bus = can.Bus(interface="socketcan", channel=channel, can_filters=[
            {"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (SPEED, STATUS, WHEELS)])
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

    def plant_status(self) -> list[dict]:  # what PlantProc.wait_up asks for
        return [self.db.decode_message(STATUS, m.data) for m in self.frames
                if m.arbitration_id == STATUS]


def _cansend(frame_id: int, data: bytes) -> None:
    subprocess.run(["cansend", "vcan0", f"{frame_id:03X}#{data.hex().upper()}"], check=True,
                   timeout=30)


def test_tesla_dbc_plant_and_ecu_processes_over_vcan0(tmp_path, start_plant):
    dbc = tesla_dbc()
    db = cantools.database.load_file(dbc)
    mapping = tmp_path / "tesla.mapping.toml"
    mapping.write_text((DATA / "tesla_model3_party.mapping.toml").read_text().replace(
        'dbc = "tesla_model3_party.dbc"', f'dbc = "{dbc.as_posix()}"', 1))
    obs = TeslaObserver("vcan0", db)
    try:
        plant = start_plant("vcan0", "--mapping", str(mapping))
        plant.wait_up(obs)
        first = obs.plant_status()
        assert first and all(f["DI_systemState"] != "DI_SYS_ENABLE" for f in first)

        # the reference ECU, its own process, on the same mapping
        ecu_dir = tmp_path / "ecu"
        ecu = subprocess.run(
            [sys.executable, "-m", "bevhil", "ecu", "--config", str(CONFIG), "--mapping",
             str(mapping), "--interface", "socketcan", "--channel", "vcan0", "--scenario",
             "hill-up", "--duration", f"{DURATION:g}", "--record", str(ecu_dir),
             "--start-timeout", "60"],
            cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL, capture_output=True, text=True,
            timeout=PLANT_START_TIMEOUT_S)
        assert ecu.returncode == 0, ecu.stderr[-3000:]
        assert ecu.stdout.startswith(f"hill-up: scenario end at t = {DURATION:.2f} s")
        summary = json.loads((ecu_dir / "ecu-summary.json").read_text())
        assert summary["ok"] and summary["commands_sent"] > 100
        assert summary["status_rejected"] == {}
        assert summary["plant_states_seen"].get("Running", 0) > 10

        # can-utils as a third node, once the plant has timed out to its safe state
        obs_mark = len(obs.frames)
        t_end = time.monotonic() + 30.0
        while not any(db.decode_message(STATUS, m.data)["DI_systemState"] == "DI_SYS_ABORT"
                      for m in obs.frames[obs_mark:] if m.arbitration_id == STATUS):
            assert time.monotonic() < t_end, "expected DI_SYS_ABORT after the ECU stopped"
            time.sleep(0.05)
        msg = db.get_message_by_name("DI_torque")
        good = []
        for counter in range(3):
            data = bytearray(msg.encode({"DI_torqueChecksum": 0, "DI_torqueCounter": counter,
                                         "DI_torqueCommand": 0, "DI_torqueActual": 0,
                                         "DI_axleSpeed": 0}))
            data[0] = tesla_checksum(CMD, data, 0)
            good.append(bytes(data))
            _cansend(CMD, bytes(data))
        bad = bytearray(good[-1])
        bad[1] = (bad[1] & 0xF0) | 3           # the next counter, but the checksum of counter 2
        _cansend(CMD, bytes(bad))
        time.sleep(0.5)
        assert plant.stop() == 0, plant.stderr()[-3000:]
    finally:
        obs.close()

    loop = plant.loop()
    reasons = loop["command_reasons"]
    assert reasons["OK"] == summary["commands_sent"] + 3, reasons
    assert reasons["BAD_CHECKSUM"] == 1, reasons
    assert sum(reasons.values()) == reasons["OK"] + 1, reasons
    assert loop["rx_other"] == 0 and loop["tx_errors"] == 0

    # -- the plant's CAN log, decoded with cantools from the Tesla DBC --
    frames = list(can.LogReader(str(plant.run_dir / "can.blf")))
    by_id = {i: [m for m in frames if m.arbitration_id == i] for i in (CMD, SPEED, STATUS, WHEELS)}
    assert all(not m.is_extended_id for i in by_id for m in by_id[i])
    for fid, cs_byte in ((CMD, 0), (SPEED, 0), (STATUS, 0), (WHEELS, 7)):
        frames_i = by_id[fid] if fid != CMD else by_id[fid][:-1]  # the last one is the bad one
        assert frames_i, fid
        assert all(m.data[cs_byte] == tesla_checksum(fid, m.data, cs_byte) for m in frames_i), fid
    assert by_id[CMD][-1].data[0] != tesla_checksum(CMD, by_id[CMD][-1].data, 0)
    # counters: +1 mod 16 from frame to frame of each message the plant sends
    for fid, sig in ((SPEED, "DI_speedCounter"), (STATUS, "DI_systemStatusCounter"),
                     (WHEELS, "ESP_wheelSpeedsCounter")):
        c = np.array([db.decode_message(fid, m.data)[sig] for m in by_id[fid]])
        assert len(c) > 20 and np.all(np.diff(c) % 16 == 1), fid
    # the ECU's commands: counter +1 mod 16 from the first, then the three from cansend
    cmds = [db.decode_message(CMD, m.data) for m in by_id[CMD]]
    ecu_cmds = cmds[:summary["commands_sent"]]
    c = np.array([f["DI_torqueCounter"] for f in ecu_cmds])
    assert c[0] == 0 and np.all(np.diff(c) % 16 == 1)
    assert [f["DI_torqueCounter"] for f in cmds[-4:]] == [0, 1, 2, 3]
    torque = np.array([f["DI_torqueCommand"] for f in ecu_cmds])
    assert torque.max() >= 100 and np.all(torque % 2 == 0)  # 2 N*m per bit
    assert np.all(torque[-5:] == 0)                          # the disable frames
    # the car accelerates: DI_speed through the ramp, while DI_systemStatus says enabled
    states = [db.decode_message(STATUS, m.data)["DI_systemState"] for m in by_id[STATUS]]
    assert "DI_SYS_ENABLE" in states and states[-1] == "DI_SYS_ABORT"
    run_t = [m.timestamp for m, s in zip(by_id[STATUS], states) if s == "DI_SYS_ENABLE"]
    v = np.array([db.decode_message(SPEED, m.data)["DI_vehicleSpeed"] for m in by_id[SPEED]
                  if run_t[0] <= m.timestamp <= run_t[-1]])
    assert len(v) > 50
    assert v[0] < 3.0 and v.max() > 25.0, (v[0], v.max())  # kph: towards 32.4 (9 m/s)
    ramp = v[: int(np.argmax(v)) + 1]
    means = [chunk.mean() for chunk in np.array_split(ramp, 5)]
    assert all(b > a for a, b in zip(means, means[1:])), means
    ui = [db.decode_message(SPEED, m.data)["DI_uiSpeed"] for m in by_id[SPEED]]
    assert max(ui) >= 25
