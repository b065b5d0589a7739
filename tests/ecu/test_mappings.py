"""The reference ECU on mappings other than bevhil's own, against the real plant loop.

The plant's ``HilLoop`` and the ``EcuNode`` on two ends of a python-can ``virtual`` channel,
each on its own thread, in real time, both on the same mapping: opendbc's Tesla Model 3
party DBC (``tests/data/tesla_model3_party.mapping.toml``: command DI_torque, speed from
DI_speed / ESP_wheelSpeeds, state from DI_systemStatus; no motor speed, no battery, no
echo) and the synthetic DBC (``tests/data/synthetic_fd.mapping.toml``: a 29-bit Motorola
command, a multiplexed battery message with the limits, a 64-byte CAN FD status with the
motor speed, the flags and the echo). Compared with ``bevhil.simulate`` of the same
scenario. Plus the mapping checks of the node and ``bevhil ecu --mapping``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import threading
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

import bevhil
from bevhil.config import Config
from bevhil.ecu import EcuNode
from bevhil.errors import ConfigError
from bevhil.node.codec import TableCodec
from bevhil.node.mapping import default_mapping_path, load_mapping, mapping_from_dict
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.sim.plant import Plant
from bevhil.sim.scenarios import get_scenario

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
BEVHIL_DBC = ROOT / "dbc" / "bevhil.dbc"


def tesla_dbc() -> Path:
    """opendbc's tesla_model3_party.dbc (the ``test`` extra installs opendbc)."""
    spec = importlib.util.find_spec("opendbc")
    if spec is None:
        why = "opendbc is not installed (pip install opendbc; it is in the test extra)"
        if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(f"{why}; CI=true, so this is a failure, not a skip", pytrace=False)
        pytest.skip(why)
    return Path(spec.submodule_search_locations[0]) / "dbc" / "tesla_model3_party.dbc"


def tesla_mapping_file(tmp_path: Path) -> Path:
    """The Tesla mapping with an absolute ``dbc =`` into the installed opendbc."""
    text = (DATA / "tesla_model3_party.mapping.toml").read_text()
    out = tmp_path / "tesla.mapping.toml"
    out.write_text(text.replace('dbc = "tesla_model3_party.dbc"',
                                f'dbc = "{tesla_dbc().as_posix()}"', 1))
    return out


def closed_loop(cfg, mapping, sc, tmp_path):
    """Plant loop and ECU on one virtual channel in real time; returns (summary, loop result,
    node)."""
    channel = f"bevhil-ecu-map-{uuid.uuid4().hex}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    loop = HilLoop(cfg, plant_bus, mapping=mapping, plant=Plant(cfg, 1e-3, terrain=sc),
                   realtime=RealtimeRequest(freeze_gc=False))
    node = EcuNode(cfg, sc, ecu_bus, mapping=mapping, record_dir=tmp_path / "ecu",
                   start_timeout_s=60.0)
    loop.prepare()
    box: dict = {}
    ecu = threading.Thread(target=lambda: box.setdefault("summary", node.run()), daemon=True)
    plant = threading.Thread(target=lambda: box.setdefault("loop", loop.run()), daemon=True)
    ecu.start()
    plant.start()
    try:
        ecu.join(120.0)
    finally:
        loop.request_stop("ECU finished")
        plant.join(10.0)
        plant_bus.shutdown()
        ecu_bus.shutdown()
    assert not ecu.is_alive()
    return box["summary"], box["loop"], node


def _speed_rms(node, off) -> float:
    t = node.column("t_s")
    run = node.column("enable") == 1
    v = node.column("measured_speed_m_s")[run]
    return float(np.sqrt(np.mean((v - np.interp(t[run], off["t_s"], off["vehicle_speed_m_s"])) ** 2)))


def _short(name: str, seconds: float):
    sc = get_scenario(name, Config().terrain.grade_index)
    return dataclasses.replace(sc, duration_s=seconds)


def test_tesla_mapping_closed_loop_tracks_the_cycle(tmp_path):
    mapping = load_mapping(DATA / "tesla_model3_party.mapping.toml", dbc=tesla_dbc())
    cfg = Config()
    sc = _short("hill-up", 6.0)
    s, res, node = closed_loop(cfg, mapping, sc, tmp_path)
    assert s.ok, s.error
    assert s.end_reason == "scenario end"
    assert res.command_reasons["OK"] == s.commands_sent == 600 - s.skipped_cycles + 5
    assert all(n == 0 for r, n in res.command_reasons.items() if r != "OK")
    assert s.status_rejected == {}
    assert s.plant_states_seen.get("Running", 0) > 40
    # what the Tesla DBC does not carry: no SOC, no echo, no battery limits (no derating)
    assert np.isnan(s.final_soc_pct) and s.echoes == 0 and s.derated_cycles == 0
    assert np.isnan(node.column("alive_counter")).sum() == 0  # DI_torqueCounter was sent
    off = bevhil.simulate(cfg, sc)
    rms = _speed_rms(node, off)
    # 2 N*m per bit of torque, 0.04 km/h per bit of speed: close to the offline run
    assert rms < 0.2, rms
    assert node.column("measured_speed_m_s")[node.column("enable") == 1][-1] > 5.0
    summary = json.loads((tmp_path / "ecu" / "ecu-summary.json").read_text())
    assert summary["ok"] and summary["final_soc_pct"] is None


def test_synthetic_fd_mapping_closed_loop_with_echo_soc_and_limits(tmp_path):
    mapping = load_mapping(DATA / "synthetic_fd.mapping.toml")
    cfg = Config()
    sc = _short("hill-up", 5.0)
    s, res, node = closed_loop(cfg, mapping, sc, tmp_path)
    assert s.ok, s.error
    assert res.command_reasons["OK"] == s.commands_sent
    assert all(n == 0 for r, n in res.command_reasons.items() if r != "OK")
    assert s.status_rejected == {}
    assert s.echoes > 0.5 * s.commands_sent and s.echo_latency_max_cycles <= 3
    off = bevhil.simulate(cfg, sc)
    assert abs(s.final_soc_pct - 100.0 * off["soc"][-1]) < 0.1
    assert _speed_rms(node, off) < 0.2
    # the mux message's limits and pack current reached the node (derating inputs)
    assert np.all(np.isfinite(node.column("max_discharge_a")[50:]))
    assert np.nanmax(node.column("pack_current_a")) > 10.0
    assert set(np.unique(node.column("plant_state")[50:-5])) == {2.0}


def _bevhil_mapping_dict() -> dict:
    from bevhil.config.load import read_toml

    return read_toml(default_mapping_path())


def _mapping(data: dict):
    return mapping_from_dict(data, "<test mapping>", ROOT, dbc=BEVHIL_DBC)


def test_node_tells_what_a_mapping_lacks():
    cfg = Config()
    data = _bevhil_mapping_dict()
    data["tx"] = [t for t in data["tx"] if t["message"] != "PlantStatus"]
    with pytest.raises(ConfigError) as exc:
        EcuNode(cfg, "hill-up", None, mapping=_mapping(data))
    assert str(exc.value) == ("<test mapping>: tx: expected a message on bus main carrying "
                              "plant_state (the ECU supervises the plant), but got none")
    data = _bevhil_mapping_dict()
    data["tx"] = [t for t in data["tx"] if t["message"] not in ("MotorStatus", "VehicleStatus")]
    with pytest.raises(ConfigError, match="carrying motor_speed or vehicle_speed"):
        EcuNode(cfg, "hill-up", None, mapping=_mapping(data))
    data = _bevhil_mapping_dict()
    del data["command"]["signals"]["torque_request"]
    with pytest.raises(ConfigError) as exc:
        EcuNode(cfg, "hill-up", None, mapping=_mapping(data))
    assert str(exc.value) == ("<test mapping>: command MotorCommand.signals.torque_request: "
                              "expected a signal (the ECU commands torque), but got none")
    data = _bevhil_mapping_dict()
    data["command"]["signals"]["mode"] = {"signal": "ControlMode", "values": {"off": 0, "speed": 2}}
    with pytest.raises(ConfigError, match=r"signals\.mode: expected a value for mode torque"):
        EcuNode(cfg, "hill-up", None, mapping=_mapping(data))


def test_ids_filters_and_fd_of_a_mapping():
    synth = load_mapping(DATA / "synthetic_fd.mapping.toml")
    assert EcuNode.status_ids(synth) == (0x3A0, 0x18FF40C0)
    assert EcuNode.rx_filters(synth) == [
        {"can_id": 0x3A0, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x18FF40C0, "can_mask": 0x1FFFFFFF, "extended": True}]
    assert EcuNode.bus_fd(synth)
    own = load_mapping(default_mapping_path(), BEVHIL_DBC)
    assert EcuNode.status_ids(own) == (0x200, 0x210, 0x220, 0x300, 0x310)
    assert not EcuNode.bus_fd(own)
    assert EcuNode.status_ids(TableCodec(own)) == (0x200, 0x210, 0x220, 0x300, 0x310)
    node = EcuNode(Config(), "hill-up", None, mapping=synth)
    assert node.period == 0.01 and node.counter_mod == 16 and node.brs is False
    assert node.cmd_id == 0x18DA0DF1 and node.plan.extended
    assert node.plan.state_message == "PT_DriveStatusFD" and node.plan.state_signal == "FD_PlantState"


def test_cli_ecu_with_the_tesla_mapping(tmp_path, capsys):
    from bevhil.cli import main

    path = tesla_mapping_file(tmp_path)
    cfg = Config()
    mapping = load_mapping(path)
    channel = f"bevhil-ecu-cli-{uuid.uuid4().hex}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    loop = HilLoop(cfg, plant_bus, mapping=mapping, realtime=RealtimeRequest(freeze_gc=False))
    loop.prepare()
    plant = threading.Thread(target=loop.run, daemon=True)
    plant.start()
    try:
        rc = main(["ecu", "--mapping", str(path), "--interface", "virtual", "--channel",
                   channel, "--scenario", "hard", "--duration", "1.5", "--record",
                   str(tmp_path / "rec")])
    finally:
        loop.request_stop("ECU finished")
        plant.join(10.0)
        plant_bus.shutdown()
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert out.startswith("hard: scenario end at t = 1.50 s; final SOC nan %")
    summary = json.loads((tmp_path / "rec" / "ecu-summary.json").read_text())
    assert summary["ok"] and summary["commands_sent"] == loop.result.command_reasons["OK"]
    assert loop.result.command_reasons["BAD_CHECKSUM"] == 0


def test_cli_ecu_rejects_a_bad_duration(capsys):
    from bevhil.cli import main

    assert main(["ecu", "--duration", "0", "--interface", "virtual", "--channel", "x"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --duration: expected a number > 0 (s), but got 0")
