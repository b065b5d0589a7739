"""Every kind of received frame through the real loop, and the sign and scale of every
published quantity (decoded with cantools, an independent decoder, against the plant's
own SI arrays)."""

from __future__ import annotations

import math

import cantools
import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil.plant import indices as ix
from bevhil.rt.loop import PlantState
from tests.rt.conftest import DBC_PATH

DB = cantools.database.load_file(DBC_PATH)


def _command(counter: int, torque: float = 40.0, **raw) -> bytes:
    data = bytearray(DB.encode_message("MotorCommand", {
        "TorqueRequest": torque, "SpeedRequest": 0, "ControlMode": 1, "Enable": 1,
        "AliveCounter": counter, "Checksum": 0}))
    for i, v in raw.items():
        data[int(i[1:])] = v
    data[7] = Crc8SaeJ1850.calc(bytes(data[:7]))
    return bytes(data)


#: (kind, Message keywords (``dlc`` cuts the data, ``data_patch`` sets bytes), the reason
#: it gets, counted as another id); tests/rt/test_bridge.py sends the same through the bridge
FRAME_KINDS = [
    ("valid", dict(), "OK", 0),
    ("extended id 0x100", dict(is_extended_id=True), None, 1),
    ("remote frame", dict(is_remote_frame=True), "WRONG_FORMAT", 0),
    ("CAN FD frame", dict(is_fd=True), "WRONG_FORMAT", 0),
    ("error frame", dict(is_error_frame=True), None, 0),
    ("short frame", dict(dlc=7), "WRONG_LENGTH", 0),
    ("reserved bit 37 set", dict(data_patch={"b4": 0x20 | 0x01}), "RESERVED_BITS", 0),
    ("reserved byte 5 set", dict(data_patch={"b5": 0x01}), "RESERVED_BITS", 0),
]


@pytest.mark.parametrize("kind, frame, reason, other", FRAME_KINDS)
def test_each_frame_kind_on_the_command_id(make_loop, kind, frame, reason, other):
    frame = dict(frame)
    patch = frame.pop("data_patch", {})
    data = _command(3, **patch)
    dlc = frame.pop("dlc", None)
    if dlc is not None:
        data = data[:dlc]
    ext = frame.pop("is_extended_id", False)

    def hook(loop):
        if loop.sched.k == 0:
            import can

            loop.bus.rx.append(can.Message(arbitration_id=0x100, data=data, dlc=len(data),
                                           is_extended_id=ext, check=False, **frame))

    loop, bus, clock = make_loop(duration_s=0.005, on_cycle=hook)
    res = loop.run()
    counts = res.command_reasons
    if reason is None:
        assert sum(counts.values()) == 0, counts
    else:
        assert counts[reason] == 1 and sum(counts.values()) == 1, counts
    assert res.rx_other == other
    assert res.rx_error_frames == (1 if frame.get("is_error_frame") else 0)
    assert res.rx_frames == 1


def test_a_rejected_frame_latches_its_flag_in_the_next_plant_status(make_loop):
    def hook(loop):
        k = loop.sched.k
        if k == 0:
            loop.bus.inject(0x100, _command(1, b5=0xFF))  # reserved bits: OutOfRange

    loop, bus, clock = make_loop(duration_s=0.12, on_cycle=hook)
    loop.run()
    ps = [DB.decode_message(0x310, m.data, decode_choices=False) for m in bus.frames(0x310)]
    assert ps[0]["OutOfRange"] == 1 and ps[0]["ChecksumError"] == 0


def test_plant_control_checks_ranges_and_length(make_loop):
    ctrl = DB.get_message_by_name("PlantControl")

    def frame(command, grade=0.0, soc=0.0):
        return ctrl.encode({"Command": command, "GradeValue": grade, "SOCValue": soc}, strict=False)

    bad_grade = bytearray(frame(1))
    bad_grade[1:3] = (30000).to_bytes(2, "little", signed=True)  # 300 %: beyond [-100|100]
    sent = [(1, frame(1, grade=5.5)), (3, bytes(bad_grade)), (5, frame(3, soc=80.0)),
            (7, frame(3, soc=100.0)), (9, frame(1, grade=5.5)[:6]), (11, frame(9))]

    def hook(loop):
        for k, data in sent:
            if loop.sched.k == k:
                loop.bus.inject(0x180, data)

    loop, bus, clock = make_loop({"control": {"plant_control_enabled": True},
                                  "battery": {"soc_max": 0.95}}, duration_s=0.02, on_cycle=hook)
    res = loop.run()
    assert res.control_applied["SET_GRADE"] == 1 and res.control_applied["SET_SOC"] == 1
    assert res.control_applied["UNKNOWN"] == 1  # Command 9 is not in the value table
    # 300 % grade, SOC 100 % above soc_max 0.95, a 6-byte frame, the unknown command
    assert res.control_rejected == 4
    assert res.control_reasons["OUT_OF_RANGE"] == 3 and res.control_reasons["WRONG_LENGTH"] == 1
    assert math.isclose(loop.plant.u[ix.U_GRADE], math.atan(0.055), rel_tol=1e-12)
    assert math.isclose(loop.plant.x[ix.X_SOC], 0.8, rel_tol=1e-12, abs_tol=1e-3)


def test_reset_drops_the_grade_override_and_pause_and_needs_recovery(make_loop):
    ctrl = DB.get_message_by_name("PlantControl")
    enc = lambda c, g=0.0: ctrl.encode({"Command": c, "GradeValue": g, "SOCValue": 0}, strict=False)
    states = {}

    def hook(loop):
        k = loop.sched.k
        states[k] = loop.state
        if k % 10 == 0:
            loop.bus.inject(0x100, _command((k // 10) % 16))
        if k == 25:
            loop.bus.inject(0x180, enc(1, 10.0))
        if k == 26:
            loop.bus.inject(0x180, enc(5))  # Pause
        if k == 35:
            loop.bus.inject(0x180, enc(4))  # Reset

    loop, bus, clock = make_loop({"control": {"plant_control_enabled": True}},
                                 duration_s=0.08, on_cycle=hook)
    loop.run()
    assert states[30] == PlantState.RUNNING
    assert math.isnan(loop.plant.u[ix.U_GRADE]) and not loop.paused
    assert all(states[k] == PlantState.READY for k in range(36, 61))  # 40, 50, 60: 3 valid
    assert states[61] == PlantState.RUNNING


def test_sign_and_scale_of_every_published_quantity(make_loop):
    """Drive, then regenerate, then roll back, on a grade: every status signal decoded by
    cantools equals the plant's SI value converted by hand, at the cycle it was sent."""
    seen = {}

    def hook(loop):
        k = loop.sched.k
        torque = 120.0 if k < 400 else -60.0
        if k % 10 == 0:
            loop.bus.inject(0x100, _command((k // 10) % 16, torque=torque))
        if k == 1:
            ctrl = DB.get_message_by_name("PlantControl")
            loop.bus.inject(0x180, ctrl.encode({"Command": 1, "GradeValue": 4.0, "SOCValue": 0}))
        p = loop.plant
        seen[k] = (p.y.copy(), p.x.copy(), p.t, loop.node.last_counter)

    loop, bus, clock = make_loop({"control": {"plant_control_enabled": True}},
                                 duration_s=0.8, on_cycle=hook)
    loop.run()
    checked = set()
    odometer = 0.0
    for k, msg in bus.sent:
        y, x, t, echo = seen[k]
        v = DB.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
        name = DB.get_message_by_frame_id(msg.arbitration_id).name
        if name == "MotorStatus":
            assert v["MotorSpeed"] == pytest.approx(y[ix.Y_OMEGA] * 60 / (2 * math.pi), abs=0.25)
            assert v["MotorTorque"] == pytest.approx(y[ix.Y_TORQUE], abs=0.05)
            assert v["MotorCurrent"] == pytest.approx(y[ix.Y_MOTOR_I], abs=0.05)
            assert v["MotorVoltage"] == pytest.approx(y[ix.Y_MOTOR_V], abs=0.25)
            assert v["CommandCounterEcho"] == echo
        elif name == "BatteryStatus":
            assert v["PackVoltage"] == pytest.approx(y[ix.Y_PACK_V], abs=0.01)
            assert v["PackCurrent"] == pytest.approx(y[ix.Y_PACK_I], abs=0.025)  # + = discharge
            assert v["SOC"] == pytest.approx(100 * x[ix.X_SOC], abs=0.005)
        elif name == "VehicleStatus":
            assert v["VehicleSpeed"] == pytest.approx(3.6 * y[ix.Y_SPEED], abs=0.005)
            assert v["Grade"] == pytest.approx(100 * math.tan(y[ix.Y_GRADE]), abs=0.005)
            odometer = v["Odometer"]
        elif name == "BatteryLimits":
            # without [limits] the plant's limits are infinite: the DBC's maximum is sent
            assert v["MaxDischargeCurrent"] == pytest.approx(min(y[ix.Y_IDIS_LIM], 3000), abs=0.025)
            assert v["MaxChargeCurrent"] == pytest.approx(min(y[ix.Y_ICHG_LIM], 3000), abs=0.025)
        elif name == "PlantStatus":
            assert v["SimTime"] == pytest.approx(t, abs=0.0005)
        checked.add(name)
        if name == "BatteryStatus" and y[ix.Y_PACK_I] < -1.0:
            checked.add("regeneration seen")
        if name == "BatteryStatus" and y[ix.Y_PACK_I] > 1.0:
            checked.add("discharge seen")
    assert checked >= {"MotorStatus", "BatteryStatus", "VehicleStatus", "BatteryLimits",
                       "PlantStatus", "regeneration seen", "discharge seen"}
    assert odometer > 0
