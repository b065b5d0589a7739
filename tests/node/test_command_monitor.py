"""MotorCommand checks and the command monitor of the compiled node, cycle by cycle at
explicit wake times (no loop, no clock, no bus): reasons and their counts, the counter
reference, the timeout, recovery, Reset, the plant's effective command and the fault flags
PlantStatus carries. Frames are built with cantools, the CRC by crccheck; PlantStatus is
decoded with cantools."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import numpy as np
import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil.config import Config
from bevhil.config.load import read_toml, with_overrides
from bevhil.errors import ConfigError
from bevhil.node import kernel as kn
from bevhil.node.mapping import default_mapping_path, mapping_for, mapping_from_dict
from bevhil.node.node import PlantNode
from bevhil.node.quantities import Fault
from bevhil.node.tables import build_tables
from bevhil.plant import indices as ix
from bevhil.sim.plant import Plant

ROOT = Path(__file__).resolve().parents[2]
DB = cantools.database.load_file(str(ROOT / "dbc" / "bevhil.dbc"), strict=True)
CMD = DB.get_message_by_name("MotorCommand")
STATUS = DB.get_message_by_name("PlantStatus")
DT = 0.001  # loop period, s
READY, RUNNING, SAFE = 1, 2, 3
OFF, TORQUE, SPEED = 0, 1, 2
#: deadline indices at 1 kHz: no status message is due on cycle 5 (the latched flags stay);
#: on cycle 4 only PlantStatus is (its window's flags go out and the latches clear)
QUIET_K, STATUS_K = 5, 4


def frame(counter: int, torque: float = 10.0, speed: float = 0.0, mode: int = TORQUE,
          enable: int = 1) -> bytes:
    data = bytearray(CMD.encode({"TorqueRequest": torque, "SpeedRequest": speed,
                                 "ControlMode": mode, "Enable": enable,
                                 "AliveCounter": counter % 16, "Checksum": 0}, strict=False))
    data[7] = Crc8SaeJ1850.calc(data[:7])
    return bytes(data)


def corrupt(data: bytes) -> bytes:
    b = bytearray(data)
    b[7] ^= 0xFF
    return bytes(b)


def t(i: int) -> float:
    """Time of loop cycle i (computed, not accumulated, like a deadline scheduler)."""
    return i * DT


class Node:
    """A ``PlantNode`` of bevhil's mapping under *loop* settings, cycled by hand."""

    def __init__(self, mapping=None, **loop):
        cfg = with_overrides(Config(), loop=loop) if loop else Config()
        self.node = PlantNode(build_tables(mapping or mapping_for(cfg), DT), Plant(cfg, DT), cfg)
        self.status: list[dict] = []

    def _cycle(self, now: float, data: bytes | None, length: int | None, k: int,
               frame_id: int = CMD.frame_id) -> int:
        node = self.node
        nrx = 0
        if data is not None:
            node.rx_meta[0, :4] = (0, frame_id, 0, len(data) if length is None else length)
            node.rx_data[0, :len(data)] = np.frombuffer(data, dtype=np.uint8)
            nrx = 1
        ntx = node.cycle(nrx, now, k, 0, 0.0, False)
        for j in range(ntx):
            if node.tx_meta[j, kn.R_ID] == STATUS.frame_id:
                ln = int(node.tx_meta[j, kn.R_LEN])
                self.status.append(DB.decode_message(STATUS.frame_id, node.tx_data[j, :ln].tobytes(),
                                                     decode_choices=False))
        return nrx

    def on_frame(self, data: bytes, now: float, length: int | None = None,
                 frame_id: int = CMD.frame_id) -> str:
        """One cycle at *now* taking *data*; the frame's reason name (OTHER: not mapped)."""
        self._cycle(now, data, length, QUIET_K, frame_id)
        r = int(self.node.rx_meta[0, kn.R_REASON])
        return kn.REASON_NAMES[r] if r >= 0 else "OTHER"

    def update(self, now: float) -> int:
        """One cycle at *now* without frames; the state it published."""
        self._cycle(now, None, None, QUIET_K)
        return self.state

    def read_faults(self, now: float) -> Fault:
        """A cycle at *now* that sends PlantStatus: the flags of its window (then cleared)."""
        self._cycle(now, None, None, STATUS_K)
        f = self.status[-1]
        return Fault((f["CommandTimeout"] and Fault.COMMAND_TIMEOUT)
                     | (f["ChecksumError"] and Fault.CHECKSUM_ERROR)
                     | (f["CounterError"] and Fault.COUNTER_ERROR)
                     | (f["OutOfRange"] and Fault.OUT_OF_RANGE))

    @property
    def state(self) -> int:
        return self.node.state

    @property
    def faults(self) -> Fault:
        return Fault(self.node.faults)

    @property
    def effective(self) -> tuple[float, float, float]:
        """(mode, torque N*m, speed rad/s) the plant got on the last cycle."""
        u = self.node.plant.u
        return float(u[ix.U_MODE]), float(u[ix.U_TORQUE]), float(u[ix.U_SPEED])

    @property
    def command_torque(self) -> float:
        """TorqueRequest of the last accepted command (kept in the node's state)."""
        return float(self.node.s[kn.S_CMD_TORQUE])


def mapping_with_max_delta(max_delta: int):
    d = read_toml(default_mapping_path())
    d["command"]["counter"]["max_delta"] = max_delta
    path = default_mapping_path()
    return mapping_from_dict(d, str(path), path.parent)


def test_each_rejection_is_counted_by_reason():
    m = Node(command_torque_limit_nm=300.0, command_speed_limit_rpm=12000.0)
    assert m.on_frame(frame(0), t(0)) == "OK"
    assert m.on_frame(frame(1)[:7], t(1)) == "WRONG_LENGTH"
    assert m.on_frame(frame(1), t(2), length=7) == "WRONG_LENGTH"  # DLC 7, 8 bytes
    assert m.on_frame(corrupt(frame(1)), t(3)) == "BAD_CHECKSUM"
    assert m.on_frame(frame(0), t(4)) == "COUNTER_REPEAT"
    assert m.on_frame(frame(1), t(5)) == "OK"
    assert m.on_frame(frame(3), t(6)) == "COUNTER_JUMP"
    assert m.on_frame(frame(4), t(7)) == "OK"  # re-synchronised on 3
    assert m.on_frame(frame(5, torque=300.1), t(8)) == "OUT_OF_RANGE"
    assert m.on_frame(frame(6, speed=-12001.0), t(9)) == "OUT_OF_RANGE"
    assert m.on_frame(frame(7, mode=3), t(10)) == "OUT_OF_RANGE"
    assert m.on_frame(frame(8, torque=-300.0, speed=12000.0), t(11)) == "OK"
    assert m.on_frame(frame(9), t(12), frame_id=CMD.frame_id + 1) == "OTHER"
    assert m.node.n[kn.N_OTHER] == 1  # another id is no MotorCommand: counted apart
    assert m.node.counts == {"OK": 4, "WRONG_LENGTH": 2, "BAD_CHECKSUM": 1,
                             "COUNTER_REPEAT": 1, "COUNTER_JUMP": 1, "OUT_OF_RANGE": 3,
                             "NON_FINITE": 0, "WRONG_ID": 0, "WRONG_FORMAT": 0,
                             "RESERVED_BITS": 0}


def test_reason_codes_are_stable():
    assert list(enumerate(kn.REASON_NAMES)) == [
        (0, "OK"), (1, "WRONG_LENGTH"), (2, "BAD_CHECKSUM"), (3, "COUNTER_REPEAT"),
        (4, "COUNTER_JUMP"), (5, "OUT_OF_RANGE"), (6, "NON_FINITE"), (7, "WRONG_ID"),
        (8, "WRONG_FORMAT"), (9, "RESERVED_BITS")]
    assert (kn.OK, kn.WRONG_LENGTH, kn.BAD_CHECKSUM, kn.COUNTER_REPEAT, kn.COUNTER_JUMP,
            kn.OUT_OF_RANGE, kn.NON_FINITE, kn.WRONG_ID, kn.WRONG_FORMAT,
            kn.RESERVED_BITS) == tuple(range(10))


def test_counter_wraps_and_stuck_counter_never_passes():
    m = Node()
    assert [m.on_frame(frame(c), t(i)) for i, c in enumerate((14, 15, 0, 1))] == ["OK"] * 4
    assert [m.on_frame(frame(1), t(4 + i)) for i in range(5)] == ["COUNTER_REPEAT"] * 5


def test_jump_of_two_tolerated_only_when_configured():
    strict, loose = Node(), Node(mapping_with_max_delta(2))
    for m, expected in ((strict, "COUNTER_JUMP"), (loose, "OK")):
        assert m.on_frame(frame(0), t(0)) == "OK"
        assert m.on_frame(frame(2), t(1)) == expected
    assert loose.on_frame(frame(5), t(2)) == "COUNTER_JUMP"


def test_rejected_frame_with_good_crc_moves_the_counter_reference():
    m = Node(command_torque_limit_nm=100.0)
    assert m.on_frame(frame(0), t(0)) == "OK"
    assert m.on_frame(frame(1, torque=150.0), t(1)) == "OUT_OF_RANGE"
    assert m.on_frame(frame(2), t(2)) == "OK"


def test_timeout_gives_safe_state_exactly_at_timeout():
    m = Node(command_timeout_s=0.1)
    assert m.on_frame(frame(0), t(0)) == "OK"
    assert m.state == RUNNING and m.effective == (ix.MODE_TORQUE, pytest.approx(10.0), 0.0)
    for i in range(1, 100):
        assert m.update(t(i)) == RUNNING, i
    assert m.faults == Fault.NONE
    assert m.update(t(100)) == SAFE
    assert m.faults == Fault.COMMAND_TIMEOUT
    assert m.effective == (ix.MODE_OFF, 0.0, 0.0)
    assert m.node.last_counter == 0  # echo of the last accepted counter
    assert m.command_torque == pytest.approx(10.0)  # last accepted, kept


def test_invalid_frames_do_not_keep_the_command_alive():
    m = Node(command_timeout_s=0.1)
    m.on_frame(frame(0), t(0))
    for i in range(1, 100):
        if i % 10 == 0:
            assert m.on_frame(corrupt(frame(i // 10)), t(i)) == "BAD_CHECKSUM"
        else:
            m.update(t(i))
    assert m.state == RUNNING
    assert m.update(t(100)) == SAFE


def test_no_frames_at_all_times_out_from_first_update():
    m = Node(command_timeout_s=0.05)
    assert m.update(t(1000)) == READY
    assert m.update(t(1049)) == READY
    assert m.update(t(1050)) == SAFE


def test_recovery_needs_recover_count_consecutive_valid_frames():
    m = Node(command_timeout_s=0.1, recover_count=3)
    m.on_frame(frame(0), t(0))
    m.update(t(100))
    assert m.state == SAFE
    # ECU restarted its counter: the first frame after a timeout sets the reference.
    assert m.on_frame(frame(9), t(110)) == "OK"
    assert m.on_frame(frame(10), t(120)) == "OK"
    assert m.state == SAFE and m.effective[1] == 0.0
    assert m.on_frame(corrupt(frame(11)), t(130)) == "BAD_CHECKSUM"  # count restarts
    for k, c in enumerate((11, 12)):
        assert m.on_frame(frame(c, torque=20.0), t(140 + 10 * k)) == "OK"
        assert m.state == SAFE
    assert m.faults == Fault.COMMAND_TIMEOUT | Fault.CHECKSUM_ERROR
    assert m.on_frame(frame(13, torque=20.0), t(160)) == "OK"
    assert m.state == RUNNING
    assert m.effective[1] == pytest.approx(20.0) and m.node.last_counter == 13
    # Timeout no longer active, but still latched until the PlantStatus window is sent.
    assert m.read_faults(t(160)) == Fault.COMMAND_TIMEOUT | Fault.CHECKSUM_ERROR
    assert m.read_faults(t(161)) == Fault.NONE


def test_recovery_with_enable_0_goes_to_ready():
    m = Node(command_timeout_s=0.1, recover_count=2)
    m.update(t(0))
    m.update(t(100))
    assert m.state == SAFE
    m.on_frame(frame(0, enable=0), t(101))
    m.on_frame(frame(1, enable=0), t(102))
    assert m.state == READY and m.faults == Fault.COMMAND_TIMEOUT
    m.read_faults(t(102))
    assert m.faults == Fault.NONE


def test_recovery_frames_too_far_apart_restart():
    m = Node(command_timeout_s=0.1, recover_count=2)
    m.update(t(0))
    m.update(t(100))
    m.on_frame(frame(0), t(200))
    m.update(t(300))  # 100 ms without a valid frame again
    m.on_frame(frame(1), t(301))
    assert m.state == SAFE
    m.on_frame(frame(2), t(302))
    assert m.state == RUNNING


def test_safe_state_within_timeout_plus_one_cycle_with_coarse_updates():
    m = Node(command_timeout_s=0.1)
    m.on_frame(frame(0), 0.0003)  # frame between ticks
    states = [(i, m.update(t(i))) for i in range(1, 102)]
    first = next(i for i, s in states if s == SAFE)
    assert t(first) >= 0.1003 and t(first) <= 0.1003 + DT


def test_enable_0_or_mode_off_gives_ready():
    m = Node()
    m.on_frame(frame(0), t(0))
    assert m.state == RUNNING
    m.on_frame(frame(1, enable=0), t(10))
    assert m.state == READY and m.effective == (ix.MODE_OFF, 0.0, 0.0)
    assert m.node.s[kn.S_CMD_ENABLE] == 0.0
    m.on_frame(frame(2), t(20))
    assert m.state == RUNNING
    m.on_frame(frame(3, mode=OFF), t(30))
    assert m.state == READY and m.effective[0] == ix.MODE_OFF
    assert m.faults == Fault.NONE


def test_invalid_frames_never_change_the_command():
    m = Node(command_torque_limit_nm=200.0)
    m.on_frame(frame(0, torque=50.0), t(0))
    before = (m.effective, m.command_torque, m.node.last_counter)
    assert m.on_frame(frame(1, torque=250.0), t(10)) == "OUT_OF_RANGE"
    assert m.on_frame(frame(1, torque=60.0), t(20)) == "COUNTER_REPEAT"
    assert m.on_frame(corrupt(frame(2, torque=70.0)), t(30)) == "BAD_CHECKSUM"
    assert m.on_frame(frame(2, torque=80.0)[:6], t(40)) == "WRONG_LENGTH"
    assert (m.effective, m.command_torque, m.node.last_counter) == before
    assert m.read_faults(t(40)) == Fault.OUT_OF_RANGE | Fault.COUNTER_ERROR | Fault.CHECKSUM_ERROR
    counts = m.node.counts
    assert counts["OUT_OF_RANGE"] == 1 and counts["COUNTER_REPEAT"] == 1
    assert counts["BAD_CHECKSUM"] == 1 and counts["WRONG_LENGTH"] == 1


def test_speed_command_units():
    m = Node()
    m.on_frame(frame(0, speed=3000.0, mode=SPEED), t(0))
    mode, _, speed = m.effective
    assert mode == ix.MODE_SPEED and speed == pytest.approx(3000 * 2 * math.pi / 60)


def test_reset():
    m = Node()
    m.on_frame(frame(0), t(0))
    m.update(t(200))
    assert m.state == SAFE
    m.node.reset_monitor(t(300))
    assert m.node.monitor_state == READY and m.faults == Fault.NONE
    assert m.node.s[kn.S_HASCMD] == 0.0 and m.node.last_counter == 0
    assert m.on_frame(frame(7), t(301)) == "OK" and m.state == RUNNING


@pytest.mark.parametrize("loop, key", [
    ({"command_timeout_s": 0.0}, "loop.command_timeout_s"),
    ({"recover_count": 0}, "loop.recover_count"),
    ({"command_torque_limit_nm": -1.0}, "loop.command_torque_limit_nm"),
])
def test_bad_settings(loop, key):
    with pytest.raises(ConfigError, match=key):
        with_overrides(Config(), loop=loop)


def test_bad_max_delta():
    with pytest.raises(ConfigError, match=r"counter\.max_delta: expected an integer 1\.\.15, but got 16"):
        mapping_with_max_delta(16)
