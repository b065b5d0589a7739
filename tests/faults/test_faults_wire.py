"""Every fault kind on the wire (issue 17's checks): a live plant on the compiled raw path
(``PlantHarness(interface="pair")``: an AF_UNIX socket pair bridged to a python-can virtual
channel), the frames before, during and after each fault taken off the bus by a tap of the
test's own and decoded with cantools (not with bevhil's codec); the CRC oracle is
crccheck's. The command keeps flowing throughout, so the plant is Running."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from crccheck.crc import Crc16CcittFalse

from bevhil.faults import FaultSpecError
from bevhil.node import kernel as kn
from bevhil.node.mapping import load_mapping
from bevhil.testing.harness import PlantHarness

ROOT = Path(__file__).resolve().parents[2]
DBC = cantools.database.load_file(str(ROOT / "dbc" / "bevhil.dbc"))
FD_MAPPING = ROOT / "tests" / "data" / "synthetic_fd.mapping.toml"
FD_DBC = cantools.database.load_file(str(ROOT / "tests" / "data" / "synthetic_fd.dbc"))
BATT, MOTOR, VEH, PSTAT = 0x210, 0x200, 0x220, 0x310
FD_ID = 0x18FF40C0
EDGE = 0.04  # s left out at each edge of a phase: a frame in flight while the fault began


class Tap(can.Listener):
    """Every frame on the channel with the test's receive time (monotonic)."""

    def __init__(self):
        self.frames: list[tuple[float, can.Message]] = []
        self.lock = threading.Lock()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames.append((time.monotonic(), msg))

    def between(self, t0: float, t1: float, fid: int | None = None) -> list[can.Message]:
        with self.lock:
            return [m for t, m in self.frames if t0 + EDGE <= t <= t1 - EDGE
                    and (fid is None or m.arbitration_id == fid)]


class Bench:
    def __init__(self, h: PlantHarness, db):
        self.h = h
        self.db = db
        self.tap = Tap()
        self.bus = can.Bus(interface="virtual", channel=h.settings.channel)
        self.notifier = can.Notifier(self.bus, [self.tap], timeout=0.02)
        self.torque = 20.0

    def close(self):
        self.notifier.stop()
        self.bus.shutdown()

    def hold(self, s: float) -> tuple[float, float]:
        t0 = time.monotonic()
        self.h.hold_command(self.torque, s)
        return t0, time.monotonic()

    def phases(self, kind: str, *, before=0.25, during=0.35, after=0.3, **params):
        """(before, during, after) windows around fault *kind*; its handle."""
        b = self.hold(before)
        f = self.h.fault(kind, **params)
        d = self.hold(during)
        f.clear()
        a = self.hold(after)
        return b, d, a, f

    def decode(self, msgs, name=None):
        return [self.db.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
                for m in msgs]

    def values(self, window, fid, sig):
        return np.array([d[sig] for d in self.decode(self.tap.between(*window, fid))])


@pytest.fixture(scope="module")
def bench():
    with PlantHarness(interface="pair") as h:
        b = Bench(h, DBC)
        b.hold(0.3)
        yield b
        b.close()


@pytest.fixture(scope="module")
def fd_bench():
    with PlantHarness(interface="pair", mapping=load_mapping(FD_MAPPING)) as h:
        b = Bench(h, FD_DBC)
        b.hold(0.3)
        yield b
        b.close()


# ---------------------------------------------------------------- signal faults


def test_stuck(bench):
    b, d, a, f = bench.phases("stuck", message="BatteryStatus", signal="SOC", value=50.0)
    assert np.all(bench.values(b, BATT, "SOC") > 79.0)
    during = bench.values(d, BATT, "SOC")
    assert during.size >= 20 and np.all(during == 50.0)
    assert np.all(bench.values(a, BATT, "SOC") > 79.0)
    assert f.ended and f.applied_s is not None


def test_hold_keeps_the_first_value(bench):
    bench.torque = 60.0  # the motor speeds up: its true value changes every frame
    b, d, a, _ = bench.phases("hold", message="MotorStatus", signal="MotorSpeed")
    bench.torque = 20.0
    during = bench.values(d, MOTOR, "MotorSpeed")
    assert during.size >= 20 and np.unique(during).size == 1
    after = bench.values(a, MOTOR, "MotorSpeed")
    assert after.min() > during[0] and np.unique(after).size > 5


def test_offset_and_gain(bench):
    b, d, a, _ = bench.phases("offset", message="VehicleStatus", signal="Grade", offset=4.5)
    assert np.all(bench.values(b, VEH, "Grade") == 0.0)
    assert np.all(bench.values(d, VEH, "Grade") == 4.5)
    assert np.all(bench.values(a, VEH, "Grade") == 0.0)
    b, d, a, _ = bench.phases("gain", message="BatteryStatus", signal="PackVoltage", gain=0.5)
    vb, vd = bench.values(b, BATT, "PackVoltage"), bench.values(d, BATT, "PackVoltage")
    assert vd.mean() == pytest.approx(0.5 * vb.mean(), rel=0.01)
    assert bench.values(a, BATT, "PackVoltage").mean() == pytest.approx(vb.mean(), rel=0.01)


def test_noise(bench):
    """Gaussian on the wire (the same seed drawing the same values is checked cycle by cycle
    in test_faults_cycle.py)."""
    b, d, a, _ = bench.phases("noise", message="VehicleStatus", signal="Grade", sigma=2.0,
                              seed=7, before=0.2, during=0.8, after=0.2)
    x = bench.values(d, VEH, "Grade")
    assert np.all(bench.values(b, VEH, "Grade") == 0.0)
    assert x.size >= 30 and 1.2 < x.std() < 3.0 and abs(x.mean()) < 1.2
    assert np.unique(x).size > 0.8 * x.size
    assert np.all(bench.values(a, VEH, "Grade") == 0.0)


def test_ramp_drifts_at_its_rate(bench):
    b, d, a, f = bench.phases("ramp", message="VehicleStatus", signal="Grade", rate=10.0,
                              during=0.5)
    frames = bench.tap.between(*d, VEH)
    g = np.array([DBC.decode_message(VEH, bytes(m.data))["Grade"] for m in frames])
    # 20 ms frames, 10 %/s: +0.2 % a frame, on the plant's clock (not the bus's), 0.01 % (the
    # signal's resolution) a 1-ms cycle. After a stall the loop skips the missed cycles, the
    # frames due on them go out late in the next cycle with the value of that cycle, and
    # the plant steps the missed cycles (schedule.py): a late frame is a few cycles ahead of
    # its slot and the next one back on the grid (seen here: steps 0.27 then 0.13, a frame 7
    # cycles late), or a slot is merged into a later one (a step of 0.4 or more)
    step = np.diff(g)
    cycles = step / 0.01
    assert step.size >= 15 and np.all(step > 0.005), step  # rising, never a frame back
    assert np.allclose(cycles, np.round(cycles), atol=0.1), step  # whole cycles
    assert np.mean(np.abs(step - 0.2) <= 0.005) >= 0.75, step  # mostly 20 cycles apart
    # and over the phase, 10 %/s on the plant clock: the drift over the frames that
    # were on time against the number of 20-ms slots between them
    on = np.flatnonzero(np.abs(step - 0.2) <= 0.005)
    i0, i1 = on[0], on[-1] + 1  # both ends of an on-time pair: on their slots
    slots = np.round((g[i1] - g[i0]) / 0.2)
    assert g[i1] - g[i0] == pytest.approx(0.2 * slots, abs=0.011)
    assert np.all(bench.values(a, VEH, "Grade") == 0.0)


def test_raw_and_value_table_override(bench):
    b, d, a, _ = bench.phases("value", message="PlantStatus", signal="PlantState", name="Fault",
                              during=0.5)
    states = bench.values(d, PSTAT, "PlantState")
    assert states.size >= 3 and np.all(states == 4)  # "Fault": what the plant is not
    assert np.all(bench.values(a, PSTAT, "PlantState") == 2)
    b, d, a, _ = bench.phases("raw", message="BatteryStatus", signal="SOC", raw=0xFFFF)
    raw = [int.from_bytes(bytes(m.data[4:6]), "little") for m in bench.tap.between(*d, BATT)]
    assert raw and all(r == 0xFFFF for r in raw)


def test_sna_needs_an_sna_value(bench):
    with pytest.raises(FaultSpecError, match="no SNA value"):
        bench.h.fault("sna", message="BatteryStatus", signal="SOC")


# ---------------------------------------------------------------- message faults


def test_drop_and_stop(bench):
    b, d, a, _ = bench.phases("drop", message="BatteryStatus")
    assert len(bench.tap.between(*d, BATT)) == 0
    assert len(bench.tap.between(*d, MOTOR)) >= 20  # the other messages go on
    assert len(bench.tap.between(*a, BATT)) >= 15
    b, d, a, _ = bench.phases("stop", message="BatteryStatus")
    assert len(bench.tap.between(*d, BATT)) == 0
    assert len(bench.tap.between(*a, BATT)) >= 15


def test_drop_every_third(bench):
    b, d, a, _ = bench.phases("drop_every", message="MotorStatus", every=3, during=0.6)
    n_d = len(bench.tap.between(*d, MOTOR))
    n_m = len(bench.tap.between(*d, BATT))  # same 10 ms period, not faulted
    assert n_d == pytest.approx(n_m * 2 / 3, abs=2)


def test_burst_loses_exactly_n_frames(bench):
    batt = bench.h.loop.tables.index("BatteryStatus")
    node = bench.h.loop.node

    def sent_and_got() -> tuple[int, int]:
        """(BatteryStatus frames the node sent, frames the tap got), read while a ``stop``
        fault holds BatteryStatus back and every frame in flight has arrived: a live stream
        always has frames in flight, so the two are only comparable then."""
        stop = bench.h.fault("stop", message="BatteryStatus")
        bench.hold(0.1)
        with bench.tap.lock:
            got = sum(m.arbitration_id == BATT for _, m in bench.tap.frames)
        sent = int(node.ms[batt, 2])
        stop.clear()
        return sent, got

    bench.hold(0.1)
    sent0, got0 = sent_and_got()
    bench.hold(0.05)
    dropped0 = int(node.n[kn.N_FX_DROPPED])  # no fault is active now
    f = bench.h.fault("burst", message="BatteryStatus", frames=5)
    bench.hold(0.3)
    assert f.ended  # it ends by itself
    assert int(node.n[kn.N_FX_DROPPED]) - dropped0 == 5
    sent1, got1 = sent_and_got()
    # sent counts frames that left the node (the 5 never did), and each of them arrived
    assert sent1 - sent0 >= 20 and got1 - got0 == sent1 - sent0
    ps = [s for s in bench.h.loop.faults.summary() if s["kind"] == "burst"][-1]
    assert ps["end"] == "ended"


def test_delay(bench):
    b, d, a, f = bench.phases("delay", message="BatteryStatus", delay_ms=50.0, during=0.5)
    with bench.tap.lock:
        ts = np.array([t for t, m in bench.tap.frames if d[0] - 0.05 <= t <= d[1]
                       and m.arbitration_id == BATT])
    # the first frame after the fault began comes 50 ms (5 periods) late, then 10 ms apart
    assert np.diff(ts).max() >= 0.045
    assert bench.h.loop.node.n[kn.N_FX_DELAYED] >= 30
    assert f.ended


def _batt_between_motor(frames):
    seq = [m for m in frames if m.arbitration_id in (BATT, MOTOR)]
    at = [i for i, m in enumerate(seq) if m.arbitration_id == MOTOR]
    return [seq[i + 1:j] for i, j in zip(at, at[1:])]


def test_duplicate(bench):
    b, d, a, _ = bench.phases("duplicate", message="BatteryStatus")
    # MotorStatus has BatteryStatus's period and is not faulted: between two of them goes
    # one cycle's BatteryStatus, now twice (counting both in a window instead depends on
    # where a stall puts the window's edges)
    cycles = _batt_between_motor(bench.tap.between(*d))
    assert len(cycles) >= 20
    assert all(len(c) == 2 and bytes(c[0].data) == bytes(c[1].data) for c in cycles), [
        [hex(m.arbitration_id) for m in c] for c in cycles if len(c) != 2]
    assert all(len(c) == 1 for c in _batt_between_motor(bench.tap.between(*a)))


def test_length_and_wrong_id(bench):
    b, d, a, _ = bench.phases("length", message="BatteryStatus", length=5)
    assert {m.dlc for m in bench.tap.between(*d, BATT)} == {5}
    assert {m.dlc for m in bench.tap.between(*a, BATT)} == {8}
    b, d, a, _ = bench.phases("wrong_id", message="BatteryStatus", id=0x7F0)
    assert len(bench.tap.between(*d, BATT)) == 0
    moved = bench.tap.between(*d, 0x7F0)
    assert len(moved) >= 20
    assert DBC.decode_message(BATT, bytes(moved[0].data))["SOC"] > 79.0  # the same payload
    assert len(bench.tap.between(*a, 0x7F0)) == 0


def test_counter_frozen_and_skip_and_bad_checksum(fd_bench):
    def counters(w):
        return fd_bench.values(w, FD_ID, "FD_Counter")

    b, d, a, _ = fd_bench.phases("counter_frozen", message="PT_DriveStatusFD")
    assert np.all(np.diff(counters(b)) % 256 == 1)
    assert counters(d).size >= 20 and np.unique(counters(d)).size == 1
    assert np.all(np.diff(counters(a)) % 256 == 1)
    b, d, a, _ = fd_bench.phases("counter_skip", message="PT_DriveStatusFD", steps=2)
    assert np.all(np.diff(counters(d)) % 256 == 3)
    # the checksum stays right over a faulted counter
    for m in fd_bench.tap.between(*d, FD_ID):
        assert int.from_bytes(bytes(m.data[0:2]), "little") == Crc16CcittFalse.calc(bytes(m.data[2:]))
    b, d, a, _ = fd_bench.phases("bad_checksum", message="PT_DriveStatusFD")

    def ok(w):
        return [int.from_bytes(bytes(m.data[0:2]), "little") == Crc16CcittFalse.calc(bytes(m.data[2:]))
                for m in fd_bench.tap.between(*w, FD_ID)]
    assert all(ok(b)) and ok(d) and not any(ok(d)) and all(ok(a))


def test_signal_fault_under_e2e_keeps_the_checksum_right(fd_bench):
    b, d, a, _ = fd_bench.phases("stuck", message="PT_DriveStatusFD", signal="FD_Grade", value=7.5)
    frames = fd_bench.tap.between(*d, FD_ID)
    assert frames
    for m in frames:
        assert FD_DBC.decode_message(FD_ID, bytes(m.data))["FD_Grade"] == 7.5
        assert int.from_bytes(bytes(m.data[0:2]), "little") == Crc16CcittFalse.calc(bytes(m.data[2:]))


def test_counter_faults_need_a_counter(bench):
    with pytest.raises(FaultSpecError, match="no alive counter"):
        bench.h.fault("counter_frozen", message="BatteryStatus")
    with pytest.raises(FaultSpecError, match="no checksum"):
        bench.h.fault("bad_checksum", message="BatteryStatus")


# ---------------------------------------------------------------- rx fault


def test_ignore_the_command(bench):
    b, d, a, _ = bench.phases("ignore", message="MotorCommand", during=0.4, after=0.4)
    st = bench.values(d, PSTAT, "PlantState")
    assert 3 in st  # SafeState: the command timed out although the ECU kept sending
    to = bench.values(d, PSTAT, "CommandTimeout")
    assert to.max() == 1
    assert bench.values(a, PSTAT, "PlantState")[-1] == 2  # Running again
    assert bench.h.loop.node.n[kn.N_FX_RX_IGNORED] >= 20


# ---------------------------------------------------------------- plant faults


def test_contactor_open(bench):
    bench.torque = 60.0
    b, d, a, _ = bench.phases("contactor_open")
    bench.torque = 20.0
    cur = bench.values(d, BATT, "PackCurrent")
    assert cur.size >= 20 and np.all(cur[3:] == 0.0)
    assert np.all(np.abs(bench.values(d, MOTOR, "MotorTorque")[5:]) <= 0.2)
    assert bench.values(a, BATT, "PackCurrent").max() > 1.0


def test_motor_and_converter_derate(bench):
    bench.torque = 150.0
    b, d, a, _ = bench.phases("motor_derate", current_a=40.0)
    assert bench.values(b, MOTOR, "MotorCurrent").max() > 60.0
    assert bench.values(d, MOTOR, "MotorCurrent")[5:].max() <= 40.05
    b, d, a, _ = bench.phases("converter_derate", current_a=5.0)
    bench.torque = 20.0
    assert bench.values(d, BATT, "PackCurrent")[5:].max() <= 5.0
    assert bench.values(b, BATT, "PackCurrent").max() > 5.0


def test_stuck_brake_and_grade(bench):
    bench.torque = 20.0
    bench.hold(0.3)
    b, d, a, _ = bench.phases("stuck_brake", force_n=3000.0, during=0.4)
    vb, vd = bench.values(b, VEH, "VehicleSpeed"), bench.values(d, VEH, "VehicleSpeed")
    assert vb[-1] > vb[0]  # speeding up before
    assert vd[-1] < vd[0]  # the brake drags it down
    b, d, a, _ = bench.phases("grade", percent=6.0)
    assert np.all(bench.values(d, VEH, "Grade") == 6.0)
    assert np.all(bench.values(a, VEH, "Grade") == 0.0)


def test_weak_string(bench):
    bench.torque = 80.0
    b, d, a, _ = bench.phases("weak_string", fraction=1.0, capacity=0.5, resistance=4.0)
    bench.torque = 20.0
    sag = lambda w: (bench.values(w, BATT, "PackVoltage"), bench.values(w, BATT, "PackCurrent"))
    vb, ib = sag(b)
    vd, id_ = sag(d)
    # R_s four times: the voltage per ampere drawn drops more
    assert (vb[0] - vd[-1]) > 0.0
    assert id_.mean() > 5.0
    f = bench.h.faults[-1]
    assert f["kind"] == "weak_string" and f["end"] == "cleared"


def test_the_run_lists_every_fault(bench):
    faults = bench.h.faults
    kinds = {f["kind"] for f in faults}
    assert {"stuck", "drop", "contactor_open", "ignore"} <= kinds
    assert all(f["applied_s"] is not None and f["ended_s"] is not None for f in faults)


def test_sna_on_a_signal_with_one(tmp_path):
    """bevhil's DBC has no SNA values; a mapping can give one (``sna``), and the fault
    sends it."""
    text = (ROOT / "src" / "bevhil" / "data" / "bevhil-mapping.toml").read_text()
    text = text.replace('SOC = "soc"', 'SOC = { output = "soc", sna = 65535 }')
    text = "\n".join(f'dbc = "{ROOT / "dbc" / "bevhil.dbc"}"' if line.startswith("dbc =")
                     else line for line in text.splitlines())
    path = tmp_path / "sna.mapping.toml"
    path.write_text(text)
    with PlantHarness(interface="pair", mapping=load_mapping(path)) as h:
        b = Bench(h, DBC)
        try:
            b.hold(0.3)
            before, during, after, _ = b.phases("sna", message="BatteryStatus", signal="SOC")
            raw = [int.from_bytes(bytes(m.data[4:6]), "little")
                   for m in b.tap.between(*during, BATT)]
            assert len(raw) >= 20 and set(raw) == {0xFFFF}
            assert np.all(b.values(after, BATT, "SOC") > 79.0)
        finally:
            b.close()
