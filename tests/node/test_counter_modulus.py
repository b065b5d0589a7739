"""A counter's modulus is its E2E profile's (AUTOSAR P1 counts 0..14), in both directions."""

from __future__ import annotations

from importlib.util import find_spec
from pathlib import Path

import numpy as np
import pytest

from bevhil.config import Config
from bevhil.config.load import read_toml
from bevhil.node import kernel as kn
from bevhil.node.codec import TableCodec
from bevhil.node.mapping import mapping_from_dict
from bevhil.node.node import PlantNode
from bevhil.node.tables import build_tables
from bevhil.sim.plant import Plant

DATA = Path(__file__).resolve().parents[1] / "data"


def test_autosar_p1_counter_wraps_at_15_when_sent_and_received():
    spec = find_spec("opendbc")
    if spec is None:
        pytest.skip("opendbc (PyPI) ships the Tesla DBC")
    dbc = Path(spec.submodule_search_locations[0]) / "dbc" / "tesla_model3_party.dbc"
    d = read_toml(DATA / "tesla_model3_party.mapping.toml")
    d["command"]["checksum"] = {"signal": "DI_torqueChecksum", "scheme": "autosar_p1", "data_id": 0x1234}
    d["tx"][0]["checksum"] = {"signal": "DI_speedChecksum", "scheme": "autosar_p1", "data_id": 0x257}
    m = mapping_from_dict(d, "<p1>", ".", dbc=dbc)
    c = TableCodec(m)
    sent = [c.encode("DI_speed", {"vehicle_speed": 1.0})[1] & 15 for _ in range(20)]
    assert sent == [i % 15 for i in range(20)]
    cfg = Config()
    node = PlantNode(build_tables(m, 1e-3), Plant(cfg, 1e-3), cfg)
    got = []
    for i, cnt in enumerate((12, 13, 14, 0, 1)):
        node.rx_meta[0] = 0
        node.rx_meta[0, kn.R_ID] = 0x108
        node.rx_meta[0, kn.R_LEN] = 8
        frame = c.encode("DI_torque", {"torque_request": 10.0}, counter=cnt)
        node.rx_data[0, :8] = np.frombuffer(frame, np.uint8)
        node.cycle(1, 0.001 * i, i, 0, 0.0, False)
        got.append(kn.REASON_NAMES[node.rx_meta[0, kn.R_REASON]])
    assert got == ["OK"] * 5
