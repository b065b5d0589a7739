"""Faults in the compiled cycle, cycle by cycle (no clock, no bus): exact start and end
cycles, counts, restored parameters, reproducible noise, the scenario file and the
engine's checks. The frames are the node's tx records, decoded with cantools."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.errors import ConfigError
from bevhil.faults import FaultSpecError
from bevhil.faults.scenario import read_scenario
from bevhil.node import fault_kernels as fk
from bevhil.node import kernel as kn
from bevhil.node.codec import TableCodec
from bevhil.plant import indices as ix
from bevhil.rt.loop import HilLoop

ROOT = Path(__file__).resolve().parents[2]
DB = cantools.database.load_file(str(ROOT / "dbc" / "bevhil.dbc"))
BATT, VEH = 0x210, 0x220


class Cycles:
    """A HilLoop's node stepped by hand: a MotorCommand every 10 cycles."""

    def __init__(self, cfg: Config | None = None, torque: float = 40.0):
        self.bus = can.Bus(interface="virtual", channel=f"faults-cycle-{id(self)}")
        self.loop = HilLoop(cfg or Config(), self.bus)
        self.loop.prepare()
        self.node = self.loop.node
        self.eng = self.loop.faults
        codec = TableCodec(self.loop.mapping, self.loop.period)
        self.cmd = [codec.encode("MotorCommand", {"torque_request": torque, "mode": "torque",
                                                  "enable": 1}, counter=c) for c in range(16)]
        self.k = 0
        self.sent: list[tuple[int, int, bytes]] = []  # (cycle, id, data)

    def close(self):
        self.bus.shutdown()

    def run(self, n: int, *, commands: bool = True, skipped: int = 0) -> None:
        node = self.node
        for _ in range(n):
            k = self.k
            nrx = 0
            if commands and k % 10 == 0:
                f = self.cmd[(k // 10) % 16]
                node.rx_meta[0, :4] = (0, 0x100, 0, len(f))
                node.rx_data[0, :len(f)] = np.frombuffer(f, dtype=np.uint8)
                nrx = 1
            ntx = node.cycle(nrx, k * 1e-3, k, skipped, 0.0, False)
            for j in range(ntx):
                ln = int(node.tx_meta[j, kn.R_LEN])
                self.sent.append((k, int(node.tx_meta[j, kn.R_ID]),
                                  node.tx_data[j, :ln].tobytes()))
            if node.take_events():
                self.eng.service()
            self.k += 1 + skipped
            skipped = 0

    def frames(self, fid: int, k0: int = 0, k1: int = 1 << 60):
        return [(k, d) for k, i, d in self.sent if i == fid and k0 <= k < k1]

    def values(self, fid: int, sig: str, k0: int = 0, k1: int = 1 << 60):
        return np.array([DB.decode_message(fid, d)[sig] for _, d in self.frames(fid, k0, k1)])


@pytest.fixture
def cy():
    c = Cycles()
    c.run(200)
    yield c
    c.close()


def test_a_fault_starts_and_ends_on_its_cycles(cy):
    h = cy.eng.apply({"kind": "stuck", "message": "BatteryStatus", "signal": "SOC",
                      "value": 33.0, "duration": 0.1})
    k_apply = cy.k
    cy.run(300)
    assert h.applied_s == pytest.approx(k_apply * 1e-3) and h.ended
    assert h.ended_s - h.applied_s == pytest.approx(0.1)
    on, off = round(h.applied_s * 1000), round(h.ended_s * 1000)
    soc = {k: DB.decode_message(BATT, d)["SOC"] for k, d in cy.frames(BATT)}
    assert all(v == 33.0 for k, v in soc.items() if on <= k < off)
    assert all(v > 79.0 for k, v in soc.items() if k < on or k >= off)
    assert sum(on <= k < off for k in soc) == 10  # 100 ms of 10 ms frames


def test_a_scheduled_fault_and_a_skipped_window(cy):
    cy.eng.apply({"kind": "offset", "message": "VehicleStatus", "signal": "Grade",
                  "offset": 2.0, "at": 0.3, "duration": 0.05})
    # a stall drops the deadlines 0.32..0.37: the second fault's whole window is dropped
    late = cy.eng.apply({"kind": "grade", "percent": 5.0, "at": 0.33, "duration": 0.02})
    cy.run(320 - cy.k)
    cy.run(1, skipped=60)
    cy.run(100)
    f = {d["kind"]: d for d in cy.eng.summary()}
    assert f["offset"]["applied_s"] == pytest.approx(0.3) and f["offset"]["end"] == "ended"
    assert f["grade"]["applied_s"] == f["grade"]["ended_s"]  # started and ended on one cycle
    assert late.ended
    assert cy.node.plant.buf is not None
    assert math.isnan(cy.node.plant.u[ix.U_GRADE])  # the grade input restored


def test_burst_drop_every_and_delay_are_exact(cy):
    n_sent = lambda: len(cy.frames(BATT))
    before = n_sent()
    h = cy.eng.apply({"kind": "burst", "message": "BatteryStatus", "frames": 4})
    cy.run(100)
    assert h.ended and n_sent() - before == 10 - 4
    assert cy.node.n[kn.N_FX_DROPPED] == 4
    k0 = cy.k
    cy.eng.apply({"kind": "drop_every", "message": "MotorStatus", "every": 3, "duration": 0.3})
    cy.run(400)
    assert len(cy.frames(0x200, k0, k0 + 300)) == 30 - 10
    ph = cy.frames(BATT)[-1][0] % 10  # BatteryStatus's phase on the 10-cycle grid
    h = cy.eng.apply({"kind": "delay", "message": "BatteryStatus", "delay_ms": 25.0,
                      "duration": 0.1})
    cy.run(200)
    on = round(h.applied_s * 1000)
    made = [m for m in range(on, on + 100) if m % 10 == ph]
    # each frame made while the fault was on leaves 25 cycles later; after it, on time again
    want = sorted({m + 25 for m in made} | {m for m in range(on + 100, on + 125) if m % 10 == ph})
    assert [k for k, _ in cy.frames(BATT, on, on + 125)] == want
    assert cy.node.n[kn.N_FX_DELAYED] == 10
    assert cy.node.s[kn.S_NDQ] == 0


def test_noise_is_the_same_for_the_same_seed():
    runs = []
    for _ in range(2):
        c = Cycles()
        c.run(100)
        k0 = c.k
        c.eng.apply({"kind": "noise", "message": "VehicleStatus", "signal": "Grade",
                     "sigma": 1.5, "seed": 99, "duration": 1.0})
        c.run(1000)
        runs.append(c.values(VEH, "Grade", k0, k0 + 1000))
        c.close()
    a, b = runs
    assert np.array_equal(a, b) and a.size == 50
    assert 0.9 < a.std() < 2.2  # 50 draws of sigma 1.5 (DBC resolution 0.01 %)


def test_plant_faults_set_and_restore_their_parameters(cy):
    p = cy.node.plant.buf
    off = kn.OFF_P
    for spec, i, want in [({"kind": "contactor_open"}, ix.P_CONTACTOR_OPEN, 1.0),
                          ({"kind": "motor_derate", "current_a": 30.0}, ix.P_IM_CAP, 30.0),
                          ({"kind": "converter_derate", "current_a": 20.0}, ix.P_IP_CAP, 20.0),
                          ({"kind": "stuck_brake", "force_n": 500.0}, ix.P_BRAKE_STUCK, 500.0)]:
        h = cy.eng.apply(spec)
        cy.run(50)
        assert p[off + i] == want
        if spec["kind"] == "contactor_open":
            assert cy.node.plant.y[ix.Y_PACK_I] == 0.0
            assert int(cy.node.plant.y[ix.Y_FLAGS]) & ix.FLAG_CONTACTOR_OPEN
        if spec["kind"] == "motor_derate":
            assert abs(cy.node.plant.y[ix.Y_MOTOR_I]) <= 30.0 + 1e-9
        cy.eng.clear(h.id)
        cy.run(5)
        assert p[off + i] == 0.0 and h.ended


def test_weak_string_is_the_lumped_pack(cy):
    def soc_per_charge(n):
        """SOC used per ampere-second drawn over *n* cycles."""
        soc0, q = cy.node.plant.x[ix.X_SOC], 0.0
        for _ in range(n):
            cy.run(1)
            q += cy.node.plant.y[ix.Y_PACK_I] * 1e-3
        return (soc0 - cy.node.plant.x[ix.X_SOC]) / q

    healthy = soc_per_charge(500)
    cy.eng.apply({"kind": "weak_string", "fraction": 0.5, "capacity": 0.6, "resistance": 3.0})
    cy.run(1)
    p = cy.node.plant.buf[kn.OFF_P:]
    assert p[ix.P_CAP_FADE] == pytest.approx(0.5 * 0.4)
    assert p[ix.P_R_RISE] == pytest.approx(1.0 / (0.5 + 0.5 / 3.0) - 1.0)
    weak = soc_per_charge(500)
    # 80 % of the capacity left: each ampere-second takes 1/0.8 as much SOC
    assert weak / healthy == pytest.approx(1.0 / 0.8, rel=2e-3)


def test_ignore_starves_the_monitor(cy):
    cy.eng.apply({"kind": "ignore", "message": "MotorCommand", "duration": 0.3})
    cy.run(300)
    assert cy.node.n[kn.N_FX_RX_IGNORED] == 30
    assert cy.node.monitor_state == kn.SAFE_STATE
    cy.run(100)
    assert cy.node.monitor_state == kn.RUNNING


def test_two_plant_faults_of_one_kind_are_refused(cy):
    cy.eng.apply({"kind": "contactor_open"})
    with pytest.raises(FaultSpecError, match="no other contactor_open"):
        cy.eng.apply({"kind": "contactor_open"})


def test_cleared_before_it_began(cy):
    h = cy.eng.apply({"kind": "drop", "message": "BatteryStatus", "at": 5.0})
    cy.run(2)
    h.clear(wait_s=0)
    cy.run(2)
    assert cy.eng.summary()[-1]["end"] == "never began"


@pytest.mark.parametrize("spec, match", [
    ({"kind": "melt"}, "kind: expected one of stuck"),
    ({"kind": "stuck", "message": "Nope", "signal": "SOC", "value": 1}, "message: expected a "
     "transmitted message of the mapping"),
    ({"kind": "stuck", "message": "MotorCommand", "signal": "X", "value": 1}, "MotorCommand is "
     "received by the plant"),
    ({"kind": "ignore", "message": "BatteryStatus"}, "BatteryStatus is sent by the plant"),
    ({"kind": "stuck", "message": "BatteryStatus", "signal": "Nope", "value": 1},
     r"signal: expected a signal of BatteryStatus \(PackVoltage, PackCurrent, SOC\)"),
    ({"kind": "stuck", "message": "BatteryStatus", "signal": "SOC"}, "value: expected"),
    ({"kind": "stuck", "message": "BatteryStatus", "signal": "SOC", "value": "x"},
     "value: expected a number, but got 'x'"),
    ({"kind": "drop_every", "message": "BatteryStatus", "every": 1}, "expected 2 <= every"),
    ({"kind": "drop", "message": "BatteryStatus", "colour": 1}, "unknown key 'colour'"),
    ({"kind": "drop", "message": "BatteryStatus", "duration": 0}, "duration: expected > 0"),
    ({"kind": "delay", "message": "BatteryStatus", "delay_ms": 0.2}, "at least one loop "
     "period"),
    ({"kind": "length", "message": "BatteryStatus", "length": 9}, "0..8 for the classic"),
    ({"kind": "wrong_id", "message": "BatteryStatus", "id": 0x800}, "11-bit id"),
    ({"kind": "raw", "message": "BatteryStatus", "signal": "SOC", "raw": 70000},
     "expected 0 <= raw <= 65535"),
    ({"kind": "value", "message": "PlantStatus", "signal": "PlantState", "name": "Melting"},
     "name: expected one of Init, Ready, Running, SafeState, Fault"),
    ({"kind": "value", "message": "BatteryStatus", "signal": "SOC", "name": "x"},
     "no value table"),
    ({"kind": "weak_string", "fraction": 2}, "expected 0 <= fraction <= 1"),
])
def test_bad_definitions_say_what_and_where(cy, spec, match):
    with pytest.raises(FaultSpecError, match=match):
        cy.eng.apply(spec)


def test_a_scenario_from_the_config(tmp_path):
    sc = tmp_path / "faults.toml"
    sc.write_text('[[fault]]\nat = 0.1\nduration = 0.05\nkind = "stop"\nmessage = '
                  '"BatteryStatus"\n\n[[fault]]\nat = 0.2\nkind = "grade"\npercent = 4.0\n')
    cfg = with_overrides(Config(), faults={"scenario": str(sc)})
    c = Cycles(cfg)
    c.run(300)
    s = c.eng.summary()
    assert [(f["kind"], f["applied_s"]) for f in s] == [("stop", 0.1), ("grade", 0.2)]
    assert s[0]["ended_s"] == pytest.approx(0.15) and s[1]["ended_s"] is None
    assert len(c.frames(BATT, 100, 150)) == 0 and len(c.frames(BATT, 150, 200)) == 5
    assert np.all(c.values(VEH, "Grade", 210) == 4.0)
    c.close()


@pytest.mark.parametrize("text, match", [
    ("[[fault]]\nkind = 'drop'\nmessage = 'BatteryStatus'\n", "at: expected the start"),
    ("[fault]\nat = 1\n", r"fault: expected \[\[fault\]\] tables"),
    ("x = 1\n", "unknown key 'x'"),
    ("[[fault\n", "expected TOML"),
])
def test_bad_scenarios(tmp_path, text, match):
    p = tmp_path / "s.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        read_scenario(p)


def test_a_scenario_with_too_many_overlapping_faults(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("".join('[[fault]]\nat = 1.0\nkind = "drop"\nmessage = "BatteryStatus"\n'
                         for _ in range(fk.NFAULT + 1)))
    cfg = with_overrides(Config(), faults={"scenario": str(p)})
    with can.Bus(interface="virtual", channel="sc-too-many") as bus, \
            pytest.raises(FaultSpecError, match=f"at most {fk.NFAULT} faults at once"):
        HilLoop(cfg, bus)


def test_a_long_scenario_is_loaded_as_rows_free(tmp_path):
    p = tmp_path / "s.toml"
    n = 3 * fk.NFAULT
    p.write_text("".join(f'[[fault]]\nat = {0.01 * i:.2f}\nduration = 0.005\nkind = "offset"\n'
                         f'message = "VehicleStatus"\nsignal = "Grade"\noffset = 1.0\n'
                         for i in range(n)))
    c = Cycles(with_overrides(Config(), faults={"scenario": str(p)}))
    c.run(n * 10 + 50)
    s = c.eng.summary()
    assert len(s) == n and all(f["end"] == "ended" for f in s)
    assert [round(f["applied_s"], 3) for f in s] == [round(0.01 * i, 3) for i in range(n)]
    c.close()
