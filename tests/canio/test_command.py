"""MotorCommand validator and monitor under a manual clock."""

from __future__ import annotations

import math

import pytest

from bevhil.canio.command import CommandMonitor, CommandValidator, Fault, Mode, MonitorState, Reason

DT = 0.001  # loop period, s


@pytest.fixture
def enc(codec):
    return codec.encoder("MotorCommand")


@pytest.fixture
def frame(enc):
    def make(counter, torque=10.0, speed=0.0, mode=Mode.TORQUE, enable=1):
        return enc.encode([torque, speed, int(mode), enable, counter % 16])
    return make


def t(i: int) -> float:
    """Time of loop cycle i (computed, not accumulated, like a deadline scheduler)."""
    return i * DT


def corrupt(data: bytes) -> bytes:
    b = bytearray(data)
    b[7] ^= 0xFF
    return bytes(b)


def test_each_rejection_is_counted_by_reason(codec, frame):
    v = CommandValidator(codec, torque_limit_nm=300.0, speed_limit_rpm=12000.0)
    fid = codec.command_frame_id
    assert v.validate(fid, 8, frame(0)) is Reason.OK
    assert v.validate(fid, 7, frame(1)[:7]) is Reason.WRONG_LENGTH
    assert v.validate(fid, 8, corrupt(frame(1))) is Reason.BAD_CHECKSUM
    assert v.validate(fid, 8, frame(0)) is Reason.COUNTER_REPEAT
    assert v.validate(fid, 8, frame(1)) is Reason.OK
    assert v.validate(fid, 8, frame(3)) is Reason.COUNTER_JUMP
    assert v.validate(fid, 8, frame(4)) is Reason.OK  # re-synchronised on 3
    assert v.validate(fid, 8, frame(5, torque=300.1)) is Reason.OUT_OF_RANGE
    assert v.validate(fid, 8, frame(6, speed=-12001.0)) is Reason.OUT_OF_RANGE
    assert v.validate(fid, 8, frame(7, mode=3)) is Reason.OUT_OF_RANGE
    assert v.validate(fid, 8, frame(8, torque=-300.0, speed=12000.0)) is Reason.OK
    assert v.validate(fid + 1, 8, frame(9)) is Reason.WRONG_ID
    assert v.check_values(math.nan, 0.0, 1) is Reason.NON_FINITE
    assert v.check_values(0.0, math.inf, 1) is Reason.NON_FINITE
    assert v.counts == {"OK": 4, "WRONG_LENGTH": 1, "BAD_CHECKSUM": 1, "COUNTER_REPEAT": 1,
                        "COUNTER_JUMP": 1, "OUT_OF_RANGE": 3, "NON_FINITE": 0, "WRONG_ID": 1}
    assert v.counts.keys() == {r.name for r in Reason}


def test_reason_codes_are_stable():
    assert [(r.name, int(r)) for r in Reason] == [
        ("OK", 0), ("WRONG_LENGTH", 1), ("BAD_CHECKSUM", 2), ("COUNTER_REPEAT", 3),
        ("COUNTER_JUMP", 4), ("OUT_OF_RANGE", 5), ("NON_FINITE", 6), ("WRONG_ID", 7)]


def test_counter_wraps_and_stuck_counter_never_passes(codec, frame):
    v = CommandValidator(codec)
    fid = codec.command_frame_id
    assert [v.validate(fid, 8, frame(c)) for c in (14, 15, 0, 1)] == [Reason.OK] * 4
    assert [v.validate(fid, 8, frame(1)) for _ in range(5)] == [Reason.COUNTER_REPEAT] * 5


def test_jump_of_two_tolerated_only_when_configured(codec, frame):
    strict = CommandValidator(codec)
    loose = CommandValidator(codec, max_delta_counter=2)
    fid = codec.command_frame_id
    for v, expected in ((strict, Reason.COUNTER_JUMP), (loose, Reason.OK)):
        assert v.validate(fid, 8, frame(0)) is Reason.OK
        assert v.validate(fid, 8, frame(2)) is expected
    assert loose.validate(fid, 8, frame(5)) is Reason.COUNTER_JUMP


def test_rejected_frame_with_good_crc_moves_the_counter_reference(codec, frame):
    v = CommandValidator(codec, torque_limit_nm=100.0)
    fid = codec.command_frame_id
    assert v.validate(fid, 8, frame(0)) is Reason.OK
    assert v.validate(fid, 8, frame(1, torque=150.0)) is Reason.OUT_OF_RANGE
    assert v.validate(fid, 8, frame(2)) is Reason.OK


def test_timeout_gives_safe_state_exactly_at_timeout(codec, frame):
    m = CommandMonitor(codec, timeout_s=0.1)
    assert m.on_frame(frame(0), 8, t(0)) is Reason.OK
    assert m.state is MonitorState.RUNNING and m.effective.torque_nm == pytest.approx(10.0)
    for i in range(1, 100):
        assert m.update(t(i)) is MonitorState.RUNNING, i
    assert m.faults == Fault.NONE
    assert m.update(t(100)) is MonitorState.SAFE_STATE
    assert m.faults == Fault.COMMAND_TIMEOUT
    assert m.effective.mode == Mode.OFF and m.effective.torque_nm == 0.0
    assert m.effective.counter == 0  # echo of the last accepted counter
    assert m.command.torque_nm == pytest.approx(10.0)  # last accepted, kept


def test_invalid_frames_do_not_keep_the_command_alive(codec, frame):
    m = CommandMonitor(codec, timeout_s=0.1)
    m.on_frame(frame(0), 8, t(0))
    for i in range(1, 100):
        if i % 10 == 0:
            assert m.on_frame(corrupt(frame(i // 10)), 8, t(i)) is Reason.BAD_CHECKSUM
        m.update(t(i))
    assert m.state is MonitorState.RUNNING
    assert m.update(t(100)) is MonitorState.SAFE_STATE


def test_no_frames_at_all_times_out_from_first_update(codec):
    m = CommandMonitor(codec, timeout_s=0.05)
    assert m.update(t(1000)) is MonitorState.READY
    assert m.update(t(1049)) is MonitorState.READY
    assert m.update(t(1050)) is MonitorState.SAFE_STATE


def test_recovery_needs_recover_count_consecutive_valid_frames(codec, frame):
    m = CommandMonitor(codec, timeout_s=0.1, recover_count=3)
    m.on_frame(frame(0), 8, t(0))
    m.update(t(100))
    assert m.state is MonitorState.SAFE_STATE
    # ECU restarted its counter: the first frame after a timeout sets the reference.
    assert m.on_frame(frame(9), 8, t(110)) is Reason.OK
    assert m.on_frame(frame(10), 8, t(120)) is Reason.OK
    assert m.state is MonitorState.SAFE_STATE and m.effective.torque_nm == 0.0
    assert m.on_frame(corrupt(frame(11)), 8, t(130)) is Reason.BAD_CHECKSUM  # count restarts
    for k, c in enumerate((11, 12)):
        assert m.on_frame(frame(c, torque=20.0), 8, t(140 + 10 * k)) is Reason.OK
        assert m.state is MonitorState.SAFE_STATE
    assert m.faults == Fault.COMMAND_TIMEOUT | Fault.CHECKSUM_ERROR
    assert m.on_frame(frame(13, torque=20.0), 8, t(160)) is Reason.OK
    assert m.state is MonitorState.RUNNING
    assert m.effective.torque_nm == pytest.approx(20.0) and m.effective.counter == 13
    # Timeout no longer active, but still latched until the PlantStatus window is read.
    assert m.read_faults() == Fault.COMMAND_TIMEOUT | Fault.CHECKSUM_ERROR
    assert m.read_faults() == Fault.NONE


def test_recovery_with_enable_0_goes_to_ready(codec, frame):
    m = CommandMonitor(codec, timeout_s=0.1, recover_count=2)
    m.update(t(0))
    m.update(t(100))
    assert m.state is MonitorState.SAFE_STATE
    m.on_frame(frame(0, enable=0), 8, t(101))
    m.on_frame(frame(1, enable=0), 8, t(102))
    assert m.state is MonitorState.READY and m.faults == Fault.COMMAND_TIMEOUT
    m.read_faults()
    assert m.faults == Fault.NONE


def test_recovery_frames_too_far_apart_restart(codec, frame):
    m = CommandMonitor(codec, timeout_s=0.1, recover_count=2)
    m.update(t(0))
    m.update(t(100))
    m.on_frame(frame(0), 8, t(200))
    m.update(t(300))  # 100 ms without a valid frame again
    m.on_frame(frame(1), 8, t(301))
    assert m.state is MonitorState.SAFE_STATE
    m.on_frame(frame(2), 8, t(302))
    assert m.state is MonitorState.RUNNING


def test_safe_state_within_timeout_plus_one_cycle_with_coarse_updates(codec, frame):
    m = CommandMonitor(codec, timeout_s=0.1)
    m.on_frame(frame(0), 8, 0.0003)  # frame between ticks
    states = [(i, m.update(t(i))) for i in range(1, 102)]
    first = next(i for i, s in states if s is MonitorState.SAFE_STATE)
    assert t(first) >= 0.1003 and t(first) <= 0.1003 + DT


def test_enable_0_or_mode_off_gives_ready(codec, frame):
    m = CommandMonitor(codec)
    m.on_frame(frame(0), 8, t(0))
    assert m.state is MonitorState.RUNNING
    m.on_frame(frame(1, enable=0), 8, t(10))
    assert m.state is MonitorState.READY and m.effective.torque_nm == 0.0
    assert m.command.enable is False
    m.on_frame(frame(2), 8, t(20))
    assert m.state is MonitorState.RUNNING
    m.on_frame(frame(3, mode=Mode.OFF), 8, t(30))
    assert m.state is MonitorState.READY and m.effective.mode == Mode.OFF
    assert m.faults == Fault.NONE


def test_invalid_frames_never_change_the_command(codec, frame):
    m = CommandMonitor(codec, torque_limit_nm=200.0)
    m.on_frame(frame(0, torque=50.0), 8, t(0))
    before = m.command
    assert m.on_frame(frame(1, torque=250.0), 8, t(10)) is Reason.OUT_OF_RANGE
    assert m.on_frame(frame(1, torque=60.0), 8, t(20)) is Reason.COUNTER_REPEAT
    assert m.on_frame(corrupt(frame(2, torque=70.0)), 8, t(30)) is Reason.BAD_CHECKSUM
    assert m.on_frame(frame(2, torque=80.0)[:6], 6, t(40)) is Reason.WRONG_LENGTH
    assert m.command == before and m.effective == before
    assert m.read_faults() == Fault.OUT_OF_RANGE | Fault.COUNTER_ERROR | Fault.CHECKSUM_ERROR
    assert m.counts["OUT_OF_RANGE"] == 1 and m.counts["COUNTER_REPEAT"] == 1
    assert m.counts["BAD_CHECKSUM"] == 1 and m.counts["WRONG_LENGTH"] == 1


def test_speed_command_units(codec, frame):
    m = CommandMonitor(codec)
    m.on_frame(frame(0, speed=3000.0, mode=Mode.SPEED), 8, t(0))
    assert m.effective.mode == Mode.SPEED and m.effective.speed_rpm == 3000
    assert m.effective.speed_rad_s == pytest.approx(3000 * 2 * math.pi / 60)


def test_reset(codec, frame):
    m = CommandMonitor(codec)
    m.on_frame(frame(0), 8, t(0))
    m.update(t(200))
    m.reset(t(300))
    assert m.state is MonitorState.READY and m.faults == Fault.NONE and m.command is None
    assert m.on_frame(frame(7), 8, t(301)) is Reason.OK and m.state is MonitorState.RUNNING


@pytest.mark.parametrize("kwargs,message", [
    ({"timeout_s": 0.0}, "timeout_s: expected a finite value > 0, but got 0.0"),
    ({"recover_count": 0}, "recover_count: expected an integer >= 1, but got 0"),
    ({"torque_limit_nm": -1.0}, "torque_limit_nm: expected a finite value >= 0, but got -1.0"),
    ({"max_delta_counter": 16}, "max_delta_counter: expected 1..15, but got 16"),
])
def test_bad_arguments(codec, kwargs, message):
    with pytest.raises(ValueError) as info:
        CommandMonitor(codec, **kwargs)
    assert str(info.value) == message
