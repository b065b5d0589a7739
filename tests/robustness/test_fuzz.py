"""Fuzzing the bus (issue 7 §1), deterministic: the loop under a ManualClock, frames
injected through its ``on_cycle`` hook into an in-memory bus.

Every cycle a batch of frames (random ids 0..0x7FF, lengths 0..8 and data; random frames on
the command ids; crafted MotorCommands with a valid CRC but out-of-range torque/speed,
ControlMode outside the value table, reserved bits set, counter repeats and jumps, wrong
lengths; extended, error, remote and CAN FD frames; crafted PlantControl frames; and a
well-behaved ECU that goes silent now and then so the timeout and the recovery are
exercised) is queued after cycle ``k`` and drained in cycle ``k + 1``. An independent
oracle (bit-wise CRC from docs/can-interface.md, the reserved bits and the ranges from the
DBC, cantools for the raw decode, exact decimal arithmetic for the ranges and limits, its
own model of the counter, timeout, recovery and PlantControl rules, in cycle indices) gives
the expected handling of every frame. Asserted:

* the loop never raises and the plant never faults (test A);
* every frame the plant sent decodes with cantools to finite values inside the DBC
  ``[min|max]`` of its signal;
* frame by frame (the node's rx records, ``loop.node.rx_meta[:loop.last_nrx]``, read in the
  cycle that took the frame in): the message it was mapped to (MotorCommand, PlantControl
  or none) and its reason equal the oracle's;
* the totals: ``command_reasons``, ``control_reasons``, ``rx_other``, ``rx_error_frames``,
  ``control_rejected`` and ``control_applied`` equal the oracle's, so the counts add up
  exactly to what was injected, per category;
* after every cycle the plant's state and command are the oracle's (the last valid command
  in Running, mode Off at 0 N*m otherwise, so no invalid frame reaches the plant), and so
  are the plant time (Pause, Resume, Reset), the grade override (SetGrade, ReleaseGrade,
  Reset) and, after a SetSOC or a Reset, the SOC.

Seeded: the seed is printed and named in every failure; ``BEVHIL_FUZZ_SEED=<n>`` replays a
run, ``BEVHIL_FUZZ_CYCLES`` / ``BEVHIL_FUZZ_CYCLES_CONTROL`` change its length. The
real-time half of §1 (deadlines under fuzz on the virtual bus) is in
``test_fuzz_realtime.py``.
"""

from __future__ import annotations

import collections
import math
import os
import secrets
from fractions import Fraction
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.node import kernel as kn
from bevhil.node.mapping import mapping_for
from bevhil.node.node import PlantNode
from bevhil.node.tables import build_tables
from bevhil.plant import indices as ix
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.sim.plant import Plant

REPO = Path(__file__).resolve().parents[2]
DBC_PATH = REPO / "dbc" / "bevhil.dbc"
DB = cantools.database.load_file(str(DBC_PATH), strict=True)
CMD = DB.get_message_by_name("MotorCommand")
CTRL = DB.get_message_by_name("PlantControl")
CMD_ID, CTRL_ID = CMD.frame_id, CTRL.frame_id
CMD_SIG = {s.name: s for s in CMD.signals}
CTRL_SIG = {s.name: s for s in CTRL.signals}
MODES = frozenset(int(k) for k in CMD_SIG["ControlMode"].choices)
CONTROL_NAMES = {int(k): str(v) for k, v in CTRL_SIG["Command"].choices.items()}
#: DBC name of a PlantControl command -> LoopResult.control_applied key.
CONTROL_KEY = {"NoOp": "NOOP", "SetGrade": "SET_GRADE", "ReleaseGrade": "RELEASE_GRADE",
               "SetSOC": "SET_SOC", "Reset": "RESET", "Pause": "PAUSE", "Resume": "RESUME"}
STATUS_IDS = {m.frame_id for m in DB.messages if "PLANT" in m.senders}
RPM = 2.0 * math.pi / 60.0
PLANT_MODE = {0: ix.MODE_OFF, 1: ix.MODE_TORQUE, 2: ix.MODE_SPEED}
READY, RUNNING, SAFE, FAULT = 1, 2, 3, 4
#: reason names in the order of their stable codes (docs/can-interface.md; the node's
#: rx records carry the code, ``bevhil.node.kernel.REASON_NAMES`` names it)
REASONS = ("OK", "WRONG_LENGTH", "BAD_CHECKSUM", "COUNTER_REPEAT", "COUNTER_JUMP",
           "OUT_OF_RANGE", "NON_FINITE", "WRONG_ID", "WRONG_FORMAT", "RESERVED_BITS")
#: the message a received frame was mapped to (``R_MSG`` of the node's rx records)
MSG_NONE, MSG_COMMAND, MSG_CONTROL = -1, 0, 1
#: table column of a frame that is no mapped message, and of an error frame
OTHER, ERROR = "-", "E"


def fuzz_seed() -> int:
    env = os.environ.get("BEVHIL_FUZZ_SEED", "").strip()
    return int(env, 0) if env else secrets.randbits(32)


def dec(x) -> Fraction:
    """A DBC or config number as the decimal it is written as, exactly."""
    return Fraction(str(x))


def crc8_j1850(data: bytes) -> int:
    """Bit-wise CRC-8 SAE J1850, straight from docs/can-interface.md (not the table)."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def reserved_mask(msg) -> bytes:
    """Per byte, the bits no signal of *msg* covers (bevhil's DBC is all little-endian)."""
    covered = 0
    for s in msg.signals:
        assert s.byte_order == "little_endian" and not s.is_multiplexer, s
        covered |= ((1 << s.length) - 1) << s.start
    return (~covered & ((1 << (8 * msg.length)) - 1)).to_bytes(msg.length, "little")


CMD_RESERVED = reserved_mask(CMD)
CTRL_RESERVED = reserved_mask(CTRL)


def has_reserved_bits(data: bytes, mask: bytes) -> bool:
    return any(b & m for b, m in zip(data, mask))


def phys(sig, raw: int) -> Fraction:
    """The physical value of a raw signal value, exactly (raw * factor + offset)."""
    return raw * dec(sig.scale) + dec(sig.offset)


def in_dbc_range(sig, raw: int) -> bool:
    return dec(sig.minimum) <= phys(sig, raw) <= dec(sig.maximum)


def command_bytes(t_raw: int, s_raw: int, mode: int, enable: int, counter: int,
                  reserved: int = 0) -> bytes:
    """A MotorCommand from raw field values, with its CRC (independent of the codec)."""
    word = ((t_raw & 0xFFFF) | (s_raw & 0xFFFF) << 16 | (mode & 0xF) << 32
            | (enable & 1) << 36 | (counter & 0xF) << 48)
    # reserved bits 37..47 and 52..55 (covered by the CRC; must be 0)
    word |= ((reserved & 0x7FF) << 37) | (((reserved >> 11) & 0xF) << 52)
    head = word.to_bytes(7, "little")
    return head + bytes([crc8_j1850(head)])


def control_bytes(command: int, grade_raw: int, soc_raw: int, tail: bytes = bytes(3)) -> bytes:
    """A PlantControl from raw field values; *tail* are the reserved bytes 5..7."""
    return (bytes([command & 0xFF]) + (grade_raw & 0xFFFF).to_bytes(2, "little")
            + (soc_raw & 0xFFFF).to_bytes(2, "little") + tail)


def describe(msg: can.Message) -> str:
    kind = "".join(f" {n}" for n, on in (("ext", msg.is_extended_id), ("rtr", msg.is_remote_frame),
                                          ("fd", msg.is_fd), ("err", msg.is_error_frame)) if on)
    return f"id {msg.arbitration_id:#x}{kind} dlc {msg.dlc} data [{bytes(msg.data).hex(' ')}]"


class Oracle:
    """The documented rules (docs/can-interface.md, the DBC, the mapping), in cycle indices
    (timeout ``T`` cycles), written without the plant's code: the expected handling of each
    received frame, and the state, effective command and plant side effects after each
    cycle."""

    def __init__(self, cfg: Config, timeout_cycles: int, step_s: float):
        lp, bat = cfg.loop, cfg.battery
        self.T = timeout_cycles
        self.R = lp.recover_count
        self.control_enabled = cfg.control.plant_control_enabled
        self.torque_limit = dec(lp.command_torque_limit_nm)  # N*m
        self.speed_limit = dec(lp.command_speed_limit_rpm)  # rpm
        self.soc_min, self.soc_max = dec(bat.soc_min), dec(bat.soc_max)  # fractions
        self.initial_soc = bat.initial_soc
        self.step_s = step_s
        # the command monitor
        self.state = READY
        self.last_valid = 0  # the monitor is armed when the loop starts (cycle 0)
        self.ref: int | None = None
        self.streak = 0
        self.need = False  # recover_count valid frames needed (after a timeout or a Reset)
        self.cmd: dict | None = None
        # the plant's side of PlantControl
        self.paused = False
        self.grade: float | None = None  # override, rad
        self.t = 0.0  # plant time
        self.soc_set: float | None = None  # SOC set in the current cycle (SetSOC, Reset)
        # counts
        self.command_reasons: collections.Counter = collections.Counter()
        self.control_reasons: collections.Counter = collections.Counter()
        self.control_applied: collections.Counter = collections.Counter()
        self.control_rejected = self.rx_other = self.rx_error_frames = 0
        self.timeouts = self.recoveries = self.reset_recoveries = self.soc_limit_rejects = 0

    # ---- the command monitor ----
    def tick(self, c: int) -> None:
        """The monitor's timeout rule at cycle ``c`` (before each command frame and at the
        end of each cycle's frames)."""
        if c - self.last_valid >= self.T:
            if self.state != SAFE:
                self.state = SAFE
                self.need = True
                self.timeouts += 1
            self.streak = 0  # in SafeState: a gap restarts the recovery, reference too
            self.ref = None

    def frame(self, c: int, msg: can.Message) -> tuple[int, str | None]:
        """Expected handling of one received frame at cycle ``c``: (message, reason) as in
        the node's rx records (MSG_NONE and no reason for an error frame or another id)."""
        if msg.is_error_frame:
            self.rx_error_frames += 1
            return MSG_NONE, None
        if msg.is_extended_id or msg.arbitration_id not in (CMD_ID, CTRL_ID):
            self.rx_other += 1  # 0x100 / 0x180 as 29-bit ids are other messages
            return MSG_NONE, None
        if msg.arbitration_id == CMD_ID:
            reason = self.command(c, msg)
            self.command_reasons[reason] += 1
            return MSG_COMMAND, reason
        return MSG_CONTROL, self.control(c, msg)

    def _check_command(self, msg: can.Message) -> tuple[str, dict | None]:
        if msg.is_remote_frame or msg.is_fd:
            return "WRONG_FORMAT", None
        data = bytes(msg.data)
        if msg.dlc != 8 or len(data) != 8:  # a frame that carries 8 bytes
            return "WRONG_LENGTH", None
        if crc8_j1850(data[:7]) != data[7]:
            return "BAD_CHECKSUM", None
        raw = DB.decode_message(CMD_ID, data, decode_choices=False, scaling=False)
        ref, self.ref = self.ref, raw["AliveCounter"]  # the reference, whatever follows
        if has_reserved_bits(data, CMD_RESERVED):
            return "RESERVED_BITS", None
        if ref is not None:
            delta = (raw["AliveCounter"] - ref) % 16
            if delta == 0:
                return "COUNTER_REPEAT", None
            if delta > 1:
                return "COUNTER_JUMP", None
        if (raw["ControlMode"] not in MODES
                or not all(in_dbc_range(s, raw[s.name]) for s in CMD.signals)
                or abs(phys(CMD_SIG["TorqueRequest"], raw["TorqueRequest"])) > self.torque_limit
                or abs(phys(CMD_SIG["SpeedRequest"], raw["SpeedRequest"])) > self.speed_limit):
            return "OUT_OF_RANGE", None
        return "OK", raw

    def command(self, c: int, msg: can.Message) -> str:
        self.tick(c)
        reason, raw = self._check_command(msg)
        if reason != "OK":
            self.streak = 0  # a rejected frame restarts the recovery count
            return reason
        self.last_valid = c
        self.cmd = raw
        if self.need:
            self.streak += 1
            if self.streak < self.R:
                return "OK"
            self.streak, self.need = 0, False
            if self.state == SAFE:
                self.recoveries += 1
            else:
                self.reset_recoveries += 1
        self.state = RUNNING if raw["Enable"] and raw["ControlMode"] != 0 else READY
        return "OK"

    def expected_plant_command(self) -> tuple[float, float, float]:
        if self.state == RUNNING:
            v = self.cmd
            return (PLANT_MODE[v["ControlMode"]],
                    float(phys(CMD_SIG["TorqueRequest"], v["TorqueRequest"])),
                    float(phys(CMD_SIG["SpeedRequest"], v["SpeedRequest"])) * RPM)
        return (ix.MODE_OFF, 0.0, 0.0)

    # ---- PlantControl ----
    def _check_control(self, msg: can.Message) -> tuple[str, dict | None, bool]:
        """(reason, raw values, unknown Command)."""
        if msg.is_remote_frame or msg.is_fd:
            return "WRONG_FORMAT", None, False
        data = bytes(msg.data)
        if msg.dlc != 8 or len(data) != 8:
            return "WRONG_LENGTH", None, False
        if has_reserved_bits(data, CTRL_RESERVED):
            return "RESERVED_BITS", None, False
        raw = DB.decode_message(CTRL_ID, data, decode_choices=False, scaling=False)
        unknown = raw["Command"] not in CONTROL_NAMES
        # every signal is range-checked, whatever the command
        if unknown or not all(in_dbc_range(s, raw[s.name]) for s in CTRL.signals):
            return "OUT_OF_RANGE", raw, unknown
        if CONTROL_NAMES[raw["Command"]] == "SetSOC" and not (
                self.soc_min <= phys(CTRL_SIG["SOCValue"], raw["SOCValue"]) / 100 <= self.soc_max):
            self.soc_limit_rejects += 1
            return "OUT_OF_RANGE", raw, False
        return "OK", raw, False

    def control(self, c: int, msg: can.Message) -> str:
        if not self.control_enabled:
            self.control_rejected += 1  # rejected, nothing else (not in control_reasons)
            return "WRONG_ID"
        reason, raw, unknown = self._check_control(msg)
        self.control_reasons[reason] += 1
        if reason != "OK":
            self.control_rejected += 1
            if unknown:
                self.control_applied["UNKNOWN"] += 1
            return reason
        name = CONTROL_NAMES[raw["Command"]]
        self.control_applied[CONTROL_KEY[name]] += 1
        if name == "SetGrade":  # % -> rad (100 tan)
            self.grade = math.atan(float(phys(CTRL_SIG["GradeValue"], raw["GradeValue"])) / 100.0)
        elif name == "ReleaseGrade":
            self.grade = None
        elif name == "SetSOC":
            self.soc_set = float(phys(CTRL_SIG["SOCValue"], raw["SOCValue"]) / 100)
        elif name == "Reset":
            # plant to its initial state, grade override and Pause dropped; the monitor to
            # Ready with no command and no counter reference, its timer armed now, and
            # recover_count valid commands needed before Running
            self.state, self.cmd, self.ref, self.streak, self.need = READY, None, None, 0, True
            self.last_valid = c
            self.paused, self.grade, self.t, self.soc_set = False, None, 0.0, self.initial_soc
        elif name == "Pause":
            self.paused = True
        elif name == "Resume":
            self.paused = False
        return "OK"

    # ---- the cycle ----
    def end_cycle(self, c: int) -> None:
        """After cycle ``c``'s frames: the cycle's timeout check, then its plant step."""
        self.tick(c)
        if not self.paused:
            self.t += self.step_s


class Generator:
    """Frames of every category, from one numpy Generator; the ECU part follows the
    oracle's counter reference so its frames are valid unless crafted not to be."""

    #: category -> weight (per frame)
    WEIGHTS = {
        "random_any_id": 0.27,      # any 11-bit id, any length, any data
        "random_command_id": 0.18,  # 0x100, any length, any data
        "random_control_id": 0.05,  # 0x180, any length, any data
        "crc_random_fields": 0.10,  # 0x100, valid CRC, every field random (raw), reserved
                                    # bits zero in 70 % of them
        "out_of_range": 0.08,       # valid CRC and counter, torque/speed/mode beyond limits
        "counter_repeat": 0.05,     # valid CRC, counter = reference
        "counter_jump": 0.05,       # valid CRC, counter = reference + 2..15
        "wrong_length": 0.05,       # 0x100 with DLC 0..7 (valid CRC over what is there)
        "short_data": 0.02,         # 0x100 with DLC 8 but fewer data bytes
        "bad_checksum": 0.04,       # valid frame with one bit of the CRC or payload flipped
        "reserved_bits": 0.04,      # valid frame (CRC, counter, ranges) with reserved bits set
        "ext_err": 0.03,            # extended (also ids 0x100, 0x180) and error frames
        "rtr_fd": 0.03,             # remote and CAN FD frames on 0x100 / 0x180 / any id
        "control_crafted": 0.03,    # 0x180, DLC 8, Command 0..255, grade and SOC in range,
                                    # at and beyond the bounds, reserved bytes now and then
    }
    #: crafted categories that can be accepted (in range, counter fitting by chance or with
    #: no reference): replaced by out_of_range while the ECU is silent, so a silence is a
    #: real loss of valid commands and the timeout fires
    CAN_BE_VALID = {"crc_random_fields", "counter_repeat", "counter_jump"}
    #: categories that are never a MotorCommand (they cannot restart a recovery count) nor
    #: a valid PlantControl Reset (but by a 2**-24 chance); in a clean window every other
    #: category becomes random_other_id
    OTHER_IDS = {"random_other_id", "random_control_id", "ext_err"}

    def __init__(self, rng: np.random.Generator, oracle: Oracle, frames_per_cycle: int,
                 weights: dict[str, float] | None = None):
        self.rng = rng
        self.oracle = oracle
        self.n = frames_per_cycle
        weights = dict(self.WEIGHTS if weights is None else weights)
        self.cats = list(weights)
        w = np.array(list(weights.values()))
        self.p = w / w.sum()
        # the ECU's silences: 110..300 cycles (always longer than the timeout), each followed
        # by a clean window of 40 cycles, then 100..300 cycles of normal traffic
        self.next_silence = int(rng.integers(50, 300))
        self.silent_until = -1
        self.clean_until = -1
        self.windows = 0
        o = oracle
        # the limits and bounds in raw units (exact)
        self.t_lim = int(o.torque_limit / dec(CMD_SIG["TorqueRequest"].scale))
        self.s_lim = int(o.speed_limit / dec(CMD_SIG["SpeedRequest"].scale))
        soc_scale = dec(CTRL_SIG["SOCValue"].scale) / 100  # raw -> fraction
        self.soc_lo = math.ceil(o.soc_min / soc_scale)
        self.soc_hi = math.floor(o.soc_max / soc_scale)
        self.soc_top = int(dec(CTRL_SIG["SOCValue"].maximum) / dec(CTRL_SIG["SOCValue"].scale))
        grade = CTRL_SIG["GradeValue"]
        self.grade_lim = int(dec(grade.maximum) / dec(grade.scale))

    def _rand_bytes(self, n: int) -> bytes:
        return self.rng.integers(0, 256, n, dtype=np.uint8).tobytes()

    def _next_counter(self) -> int:
        ref = self.oracle.ref
        return int(self.rng.integers(0, 16)) if ref is None else (ref + 1) % 16

    def _pick(self, lo: int, hi: int, bounds: tuple[int, ...], raw_lo: int, raw_hi: int) -> int:
        """In [lo, hi] mostly, else one of *bounds* (on and just beyond), else any raw value."""
        u = self.rng.random()
        if u < 0.6:
            return int(self.rng.integers(lo, hi + 1))
        if u < 0.8:
            return int(self.rng.choice(bounds))
        return int(self.rng.choice([raw_lo, raw_hi, int(self.rng.integers(raw_lo, raw_hi + 1))]))

    def _valid(self, reserved: int = 0) -> bytes:
        r = self.rng
        mode = int(r.choice([0, 1, 1, 1, 2]))
        if r.random() < 0.05:  # exactly at the configured limits (accepted)
            t, s = int(r.choice([-1, 1])) * self.t_lim, int(r.choice([-1, 1])) * self.s_lim
        else:  # +-300 N*m, +-6000 rpm: a physical request
            t, s = int(r.integers(-3000, 3001)), int(r.integers(-6000, 6001))
        return command_bytes(t, s, mode, int(r.random() < 0.9), self._next_counter(), reserved)

    def message(self, cat: str) -> can.Message:
        r = self.rng
        ext = rtr = err = fd = brs = False
        if cat == "random_any_id":
            fid, dlc = int(r.integers(0, 0x800)), int(r.integers(0, 9))
            data = self._rand_bytes(dlc)
        elif cat == "random_other_id":  # any 11-bit id but the command's
            fid, dlc = int(r.integers(0, 0x7FF)), int(r.integers(0, 9))
            fid += fid >= CMD_ID
            data = self._rand_bytes(dlc)
        elif cat == "random_command_id":
            fid, dlc = CMD_ID, int(r.integers(0, 9))
            data = self._rand_bytes(dlc)
        elif cat == "random_control_id":
            fid, dlc = CTRL_ID, int(r.integers(0, 9))
            data = self._rand_bytes(dlc)
        elif cat == "crc_random_fields":
            fid, dlc = CMD_ID, 8
            reserved = 0 if r.random() < 0.7 else int(r.integers(0, 1 << 15))
            data = command_bytes(int(r.integers(-32768, 32768)), int(r.integers(-32768, 32768)),
                                 int(r.integers(0, 16)), int(r.integers(0, 2)),
                                 int(r.integers(0, 16)), reserved)
        elif cat == "out_of_range":
            fid, dlc = CMD_ID, 8
            t, s, m = 0, 0, 1
            which = int(r.integers(0, 4))
            # just beyond the configured limit .. the raw extreme
            big_t = int(r.choice([-1, 1])) * int(r.choice([self.t_lim + 1,
                                                           r.integers(self.t_lim + 1, 32768)]))
            big_s = int(r.choice([-1, 1])) * int(r.choice([self.s_lim + 1,
                                                           r.integers(self.s_lim + 1, 32768)]))
            if which == 0:
                t = big_t
            elif which == 1:
                s = big_s
            elif which == 2:
                m = int(r.integers(3, 16))
            else:  # everything at once, the raw extremes included
                t, s, m = int(r.choice([-32768, 32767])), int(r.choice([-32768, 32767])), 15
            data = command_bytes(t, s, m, 1, self._next_counter())
        elif cat == "counter_repeat":
            fid, dlc = CMD_ID, 8
            ref = self.oracle.ref
            data = command_bytes(100, 0, 1, 1, int(r.integers(0, 16)) if ref is None else ref)
        elif cat == "counter_jump":
            fid, dlc = CMD_ID, 8
            ref = self.oracle.ref
            c = int(r.integers(0, 16)) if ref is None else (ref + int(r.integers(2, 16))) % 16
            data = command_bytes(100, 0, 1, 1, c)
        elif cat == "wrong_length":
            fid = CMD_ID
            dlc = int(r.integers(0, 8))
            data = self._valid()[:dlc]
            if dlc >= 2:  # a CRC over the bytes that are there, in the last one
                data = data[:-1] + bytes([crc8_j1850(data[:-1])])
        elif cat == "short_data":
            fid, dlc = CMD_ID, 8
            data = self._valid()[:int(r.integers(0, 8))]
        elif cat == "bad_checksum":
            fid, dlc = CMD_ID, 8
            b = bytearray(self._valid())
            bit = int(r.integers(0, 64))
            b[bit // 8] ^= 1 << (bit % 8)
            data = bytes(b)
        elif cat == "reserved_bits":
            fid, dlc = CMD_ID, 8
            reserved = 0
            while not reserved:  # one bit, or any pattern
                reserved = (1 << int(r.integers(0, 15)) if r.random() < 0.5
                            else int(r.integers(1, 1 << 15)))
            data = self._valid(reserved)
        elif cat == "ext_err":
            dlc = int(r.integers(0, 9))
            data = self._valid()[:dlc]
            if r.random() < 0.6:
                ext, fid = True, int(r.choice([CMD_ID, CTRL_ID, int(r.integers(0, 1 << 29))]))
            else:
                err, fid = True, int(r.choice([CMD_ID, CTRL_ID, 0]))
                ext = bool(r.random() < 0.3)
        elif cat == "rtr_fd":
            fid = int(r.choice([CMD_ID, CMD_ID, CTRL_ID, int(r.integers(0, 0x800))]))
            ext = bool(r.random() < 0.15)
            kind = int(r.integers(0, 4))
            rtr, fd = kind in (0, 3), kind in (1, 2, 3)
            brs = fd and bool(r.random() < 0.5)
            if kind == 0:  # a remote frame: a DLC, no data
                dlc, data = int(r.integers(0, 9)), b""
            elif kind == 1:  # an FD frame with a valid MotorCommand / PlantControl payload
                data = (self._valid() if fid != CTRL_ID else
                        control_bytes(int(r.integers(0, 7)), 0, 5000))
                dlc = 8
            else:  # FD with any FD length (kind 3: FD and RTR at once, not a legal frame)
                dlc = int(r.choice([0, 8, 12, 16, 20, 24, 32, 48, 64]))
                data = self._rand_bytes(dlc)
        elif cat == "control_crafted":
            fid, dlc = CTRL_ID, 8
            u = r.random()  # Reset rarely (it re-arms the timeout): see control_reset
            cmd = (int(r.choice([0, 1, 2, 3, 5, 6])) if u < 0.87 else 4 if u < 0.88
                   else int(r.integers(7, 256)))
            g = self.grade_lim
            grade = self._pick(-g, g, (-g, g, -g - 1, g + 1), -32768, 32767)
            soc = self._pick(self.soc_lo, self.soc_hi,
                             (self.soc_lo, self.soc_hi, self.soc_lo - 1, self.soc_hi + 1, 0,
                              self.soc_top, self.soc_top + 1), 0, 65535)
            tail = bytes(3) if r.random() < 0.9 else self._rand_bytes(3)
            data = control_bytes(cmd, grade, soc, tail)
        elif cat == "control_reset":  # a valid Reset
            fid, dlc = CTRL_ID, 8
            data = control_bytes(4, 0, (self.soc_lo + self.soc_hi) // 2)
        elif cat == "ecu_valid":
            fid, dlc = CMD_ID, 8
            data = self._valid()
        else:  # pragma: no cover
            raise AssertionError(cat)
        return can.Message(arbitration_id=fid, data=data, dlc=dlc, is_extended_id=ext,
                           is_remote_frame=rtr, is_error_frame=err, is_fd=fd,
                           bitrate_switch=brs, check=False)

    def batch(self, k: int):
        """Frames to queue after cycle ``k``, made one by one (each after the oracle has
        seen the previous one, so "reference + 1" is the reference at that frame)."""
        r = self.rng
        n = int(r.integers(0, 2 * self.n + 1))
        cats = [self.cats[i] for i in r.choice(len(self.cats), size=n, p=self.p)]
        # the ECU: one valid command every 10 cycles, silent for 110..300 cycles now and then
        # and then 40 cycles without any frame on 0x100 but its own (any rejected frame
        # restarts the recovery count, so under constant garbage the plant rightly stays
        # safe); every other clean window starts with a PlantControl Reset, so the
        # recover_count after a Reset is exercised too (with PlantControl enabled)
        if k >= self.next_silence:
            self.silent_until = k + int(r.integers(110, 300))
            self.clean_until = self.silent_until + 40
            self.next_silence = self.clean_until + int(r.integers(100, 300))
            self.windows += 1
        if k < self.silent_until:
            cats = ["out_of_range" if c in self.CAN_BE_VALID else c for c in cats]
        elif k < self.clean_until:
            cats = [c if c in self.OTHER_IDS else "random_other_id" for c in cats]
            if k == self.silent_until and self.windows % 2 == 1:
                cats.insert(0, "control_reset")
            if k % 10 == 0:
                cats.insert(int(r.integers(0, len(cats) + 1)), "ecu_valid")
        elif k % 10 == 0:
            cats.insert(int(r.integers(0, len(cats) + 1)), "ecu_valid")
        for c in cats:
            yield c, self.message(c)


class FuzzBus(can.BusABC):
    """In-memory bus: ``rx`` queue the loop drains, ``sent`` everything it sent."""

    def __init__(self):
        self.rx: collections.deque = collections.deque()
        self.sent: list[can.Message] = []
        self.channel_info = "fuzz"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False

    def _recv_internal(self, timeout):
        return (self.rx.popleft() if self.rx else None), True

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def shutdown(self):
        self._is_shutdown = True


def check_published(sent: list[can.Message], seed: int) -> dict[str, int]:
    """Every frame the plant sent: a status id, DLC 8, and every signal (decoded with
    cantools, scaling on) finite and inside its DBC [min|max]. Returns frames per message."""
    per = collections.Counter()
    for i, m in enumerate(sent):
        assert m.arbitration_id in STATUS_IDS and not m.is_extended_id, (seed, i, m)
        msg = DB.get_message_by_frame_id(m.arbitration_id)
        assert m.dlc == msg.length == len(m.data), (seed, i, m)
        values = msg.decode(bytes(m.data), decode_choices=False, scaling=True)
        for sig in msg.signals:
            v = values[sig.name]
            assert math.isfinite(v), f"seed {seed}: frame {i} {msg.name}.{sig.name} = {v}"
            assert sig.minimum <= v <= sig.maximum, (
                f"seed {seed}: frame {i} {msg.name}.{sig.name} = {v} outside "
                f"[{sig.minimum}, {sig.maximum}]")
        per[msg.name] += 1
    return dict(per)


def _column(m: int, reason: str | None, is_error: bool) -> str:
    """Table column of a frame: its MotorCommand reason, "C:" + its PlantControl reason,
    OTHER (another message) or ERROR (an error frame)."""
    if m == MSG_COMMAND:
        return reason
    if m == MSG_CONTROL:
        return "C:" + reason
    return ERROR if is_error else OTHER


def run_fuzz(seed: int, cycles: int, frames_per_cycle: int, control_enabled: bool,
             weights: dict[str, float] | None = None, **overrides):
    """One deterministic fuzz run; returns (loop, result, oracle, table, mismatches, bus,
    cycles by state, fault cycles)."""
    rng = np.random.default_rng(seed)
    # a batch is at most 2 n + 2 frames (+ the ECU's, + a Reset): the loop takes all of it
    cfg = with_overrides(Config(), loop={"max_rx_per_cycle": 2 * frames_per_cycle + 3},
                         control={"plant_control_enabled": control_enabled}, **overrides)
    rate = cfg.loop.rate_hz
    T = round(cfg.loop.command_timeout_s * rate)
    assert abs(T - cfg.loop.command_timeout_s * rate) < 1e-9
    bus = FuzzBus()
    loop = HilLoop(cfg, bus, clock=ManualClock(100.0), duration_s=cycles / rate,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    oracle = Oracle(cfg, T, loop.plant.step_s)
    gen = Generator(rng, oracle, frames_per_cycle, weights)
    table: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    queued: dict[int, list] = {}  # cycle -> [(category, message, expected msg, reason)]
    bad: list[str] = []
    state_log = collections.Counter()
    faults = {"cycles": 0}

    def mismatch(text: str) -> None:
        if len(bad) < 10:
            bad.append(text)

    def hook(lp: HilLoop) -> None:
        k = lp.sched.k
        # what cycle k did with the batch queued after k - 1, frame by frame
        expected = queued.pop(k, [])
        recs = lp.node.rx_meta[:lp.last_nrx]
        if len(recs) != len(expected):
            mismatch(f"cycle {k}: took in {len(recs)} frames, {len(expected)} were queued")
        for i, (rec, (cat, msg, exp_m, exp_reason)) in enumerate(zip(recs, expected)):
            code = int(rec[kn.R_REASON])
            got = (int(rec[kn.R_ID]), int(rec[kn.R_MSG]),
                   kn.REASON_NAMES[code] if code >= 0 else None)
            if got != (msg.arbitration_id, exp_m, exp_reason):
                mismatch(f"cycle {k} frame {i}: {cat} {describe(msg)} got (id, message, reason) "
                         f"{got}, oracle {(msg.arbitration_id, exp_m, exp_reason)}")
        oracle.end_cycle(k)  # the cycle's own timeout check and plant step
        if lp.fault:
            faults["cycles"] += 1
            expected_state, expected_cmd = FAULT, (ix.MODE_OFF, 0.0, 0.0)
        else:
            expected_state, expected_cmd = oracle.state, oracle.expected_plant_command()
        state_log[int(lp.state)] += 1
        u = lp.plant.u
        got_cmd = (float(u[ix.U_MODE]), float(u[ix.U_TORQUE]), float(u[ix.U_SPEED]))
        if int(lp.state) != expected_state or not all(
                math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
                for a, b in zip(got_cmd, expected_cmd)):
            mismatch(f"cycle {k}: state {int(lp.state)} command {got_cmd}, oracle "
                     f"state {expected_state} command {expected_cmd}")
        if not math.isclose(lp.plant.t, oracle.t, rel_tol=0.0, abs_tol=1e-12):
            mismatch(f"cycle {k}: plant time {lp.plant.t}, oracle {oracle.t} "
                     f"(paused {oracle.paused})")
        grade = float(u[ix.U_GRADE])
        if (not math.isnan(grade) if oracle.grade is None else
                not math.isclose(grade, oracle.grade, rel_tol=1e-12, abs_tol=1e-15)):
            mismatch(f"cycle {k}: grade override {grade}, oracle {oracle.grade}")
        if oracle.soc_set is not None:  # set in this cycle, then at most one plant step
            if abs(lp.plant.soc - oracle.soc_set) > 1e-4:
                mismatch(f"cycle {k}: SOC {lp.plant.soc} after SetSOC/Reset, oracle "
                         f"{oracle.soc_set}")
            oracle.soc_set = None
        if k + 1 >= cycles:
            return  # nothing is received after the last cycle
        batch = []
        for cat, msg in gen.batch(k):
            m, reason = oracle.frame(k + 1, msg)
            table[cat][_column(m, reason, msg.is_error_frame)] += 1
            batch.append((cat, msg, m, reason))
            bus.rx.append(msg)
        if batch:
            queued[k + 1] = batch

    loop.on_cycle = hook
    try:
        res = loop.run()
    finally:
        bus.shutdown()
    assert not queued and not bus.rx
    return loop, res, oracle, table, bad, bus, state_log, faults


def _seed_banner(seed: int, what: str) -> None:
    print(f"\n{what}: BEVHIL_FUZZ_SEED={seed}")


def _nonzero(d) -> dict:
    return {k: v for k, v in d.items() if v}


def _check_counts(res, oracle, table, seed):
    """The totals against the oracle's; every injected frame is accounted for exactly once:
    a MotorCommand reason, another id, an error frame, or a PlantControl frame (applied or
    rejected). The UNKNOWN count of control_applied is the caller's."""
    injected = sum(sum(c.values()) for c in table.values())
    assert _nonzero(res.command_reasons) == _nonzero(oracle.command_reasons), f"seed {seed}"
    assert _nonzero(res.control_reasons) == _nonzero(oracle.control_reasons), f"seed {seed}"
    assert res.rx_frames == injected, f"seed {seed}"
    assert res.rx_other == oracle.rx_other, f"seed {seed}"
    assert res.rx_error_frames == oracle.rx_error_frames, f"seed {seed}"
    assert res.control_rejected == oracle.control_rejected, f"seed {seed}"
    assert res.rx_limit_hits == 0
    applied = {k: v for k, v in _nonzero(res.control_applied).items() if k != "UNKNOWN"}
    assert applied == {k: v for k, v in _nonzero(oracle.control_applied).items()
                       if k != "UNKNOWN"}, f"seed {seed}"
    assert (sum(res.command_reasons.values()) + res.rx_other + res.rx_error_frames
            + sum(applied.values()) + res.control_rejected) == injected, f"seed {seed}"
    if oracle.control_enabled:  # every control frame has its reason
        assert res.control_reasons["OK"] == sum(applied.values()), f"seed {seed}"
        assert sum(res.control_reasons.values()) - res.control_reasons["OK"] \
            == res.control_rejected, f"seed {seed}"
    return injected


def _print_table(table, res, oracle, bus_counts, state_log):
    names = {c for t in table.values() for c in t}
    cols = [r for r in REASONS if r in names] + sorted(n for n in names if n.startswith("C:")) \
        + [c for c in (OTHER, ERROR) if c in names]
    print(f"{'category':<18}" + "".join(f"{c:>{max(len(c) + 1, 7)}}" for c in cols))
    for cat, t in sorted(table.items()):
        print(f"{cat:<18}" + "".join(f"{t.get(c, 0):>{max(len(c) + 1, 7)}}" for c in cols))
    print(f"rx_frames {res.rx_frames}  rx_other {res.rx_other}  rx_error_frames "
          f"{res.rx_error_frames}  control_rejected {res.control_rejected}")
    print(f"control_applied {_nonzero(res.control_applied)}  oracle "
          f"{_nonzero(oracle.control_applied)}")
    print(f"timeouts {oracle.timeouts}  recoveries {oracle.recoveries}  after Reset "
          f"{oracle.reset_recoveries}  cycles by state {dict(state_log)}  published {bus_counts}")


@pytest.mark.slow
def test_fuzz_frames_under_a_manual_clock():
    seed = fuzz_seed()
    _seed_banner(seed, "fuzz (PlantControl disabled)")
    cycles = int(os.environ.get("BEVHIL_FUZZ_CYCLES", "2500"))
    loop, res, oracle, table, bad, bus, state_log, faults = run_fuzz(
        seed, cycles, frames_per_cycle=50, control_enabled=False)
    published = check_published(bus.sent, seed)
    _print_table(table, res, oracle, published, state_log)
    assert not bad, f"seed {seed}: " + "; ".join(bad)
    injected = _check_counts(res, oracle, table, seed)
    if cycles >= 2500:
        assert injected >= 100_000, injected
    assert res.cycles == cycles and res.overruns == 0
    assert res.nonfinite_steps == 0 and faults["cycles"] == 0, f"seed {seed}"
    assert not _nonzero(res.control_applied) and not _nonzero(res.control_reasons)
    # each rule was exercised, and the crafted categories got the reason they were made for
    for reason in REASONS:
        if reason not in ("NON_FINITE", "WRONG_ID"):
            assert oracle.command_reasons[reason] > 0, f"seed {seed}: no {reason} frame"
    assert set(table["out_of_range"]) == {"OUT_OF_RANGE"}
    assert set(table["wrong_length"]) == {"WRONG_LENGTH"}
    assert set(table["short_data"]) == {"WRONG_LENGTH"}
    assert set(table["bad_checksum"]) == {"BAD_CHECKSUM"}
    assert set(table["reserved_bits"]) == {"RESERVED_BITS"}
    assert set(table["counter_repeat"]) <= {"COUNTER_REPEAT", "OK"}
    assert set(table["counter_jump"]) <= {"COUNTER_JUMP", "OK"}
    assert set(table["random_control_id"]) == {"C:WRONG_ID"}
    assert set(table["ext_err"]) == {OTHER, ERROR}
    assert set(table["rtr_fd"]) == {"WRONG_FORMAT", "C:WRONG_ID", OTHER}
    assert min(state_log[s] for s in (READY, RUNNING, SAFE)) > 0, f"seed {seed}"
    if cycles >= 2500:  # at least 4 silences begin, and 3 clean windows end, by cycle 2220
        assert oracle.timeouts >= 3 and oracle.recoveries >= 3, f"seed {seed}"
    else:
        assert oracle.timeouts >= 1, f"seed {seed}"
    # statuses went on at their cycle times throughout (1 kHz: 10, 10, 20, 100, 100 ms)
    assert published["MotorStatus"] == published["BatteryStatus"] == cycles // 10


@pytest.mark.slow
def test_fuzz_frames_with_plant_control_enabled():
    """The same with PlantControl accepted: random and crafted SetGrade/SetSOC/Reset/Pause
    frames (in range, at and beyond the DBC and SOC bounds) on top of the command fuzz, with
    a SOC window narrower than the DBC's so SetSOC's own check is exercised. A non-finite
    plant step would be the plant's Fault (zero torque): allowed by the rules, counted, and
    reported."""
    seed = fuzz_seed()
    _seed_banner(seed, "fuzz (PlantControl enabled)")
    cycles = int(os.environ.get("BEVHIL_FUZZ_CYCLES_CONTROL", "1000"))
    loop, res, oracle, table, bad, bus, state_log, faults = run_fuzz(
        seed, cycles, frames_per_cycle=20, control_enabled=True,
        battery={"soc_min": 0.1, "soc_max": 0.9})
    published = check_published(bus.sent, seed)
    _print_table(table, res, oracle, published, state_log)
    assert not bad, f"seed {seed}: " + "; ".join(bad)
    _check_counts(res, oracle, table, seed)
    assert math.isfinite(loop.plant.t) and np.all(np.isfinite(loop.plant.x)), f"seed {seed}"
    assert 0.0 <= loop.plant.soc <= 1.0
    if cycles >= 1000:
        for key in ("SET_GRADE", "RELEASE_GRADE", "SET_SOC", "RESET", "PAUSE", "RESUME"):
            assert oracle.control_applied[key] > 0, f"seed {seed}: no {key} applied"
        for reason in ("OK", "WRONG_LENGTH", "WRONG_FORMAT", "RESERVED_BITS", "OUT_OF_RANGE"):
            assert oracle.control_reasons[reason] > 0, f"seed {seed}: no PlantControl {reason}"
        assert oracle.soc_limit_rejects > 0 and oracle.control_applied["UNKNOWN"] > 0
        # the first clean window (over by cycle 640) starts with a Reset: Ready until the
        # recover_count-th valid command
        assert oracle.reset_recoveries >= 1 and state_log[RUNNING] > 0, f"seed {seed}"
    assert set(table["rtr_fd"]) <= {"WRONG_FORMAT", "C:WRONG_FORMAT", OTHER}
    assert set(table["control_reset"]) <= {"C:OK"}
    # UNKNOWN counts the PlantControl frames whose Command is not in the value table (and
    # nothing else: a known Command with a GradeValue / SOCValue out of range is rejected
    # as OUT_OF_RANGE, but it is not an unknown command)
    assert res.control_applied["UNKNOWN"] == oracle.control_applied["UNKNOWN"], (
        f"seed {seed}: control_applied UNKNOWN {res.control_applied['UNKNOWN']}, oracle "
        f"{oracle.control_applied['UNKNOWN']} (frames with an unknown Command)")


def test_oracle_crc_and_builder_match_the_documented_examples():
    """The test's own CRC, frame builder and reserved bits against docs/can-interface.md."""
    assert crc8_j1850(b"123456789") == 0x4B
    assert command_bytes(1500, 3000, 1, 1, 5).hex(" ").upper() == "DC 05 B8 0B 11 00 05 97"
    assert command_bytes(-500, -1500, 2, 1, 6).hex(" ").upper() == "0C FE 24 FA 12 00 06 AA"
    # MotorCommand bits 37..47 and 52..55; PlantControl bytes 5..7
    assert CMD_RESERVED == bytes([0, 0, 0, 0, 0xE0, 0xFF, 0xF0, 0])
    assert CTRL_RESERVED == bytes(5) + b"\xff\xff\xff"
    all_reserved = command_bytes(0, 0, 0, 0, 0, reserved=(1 << 15) - 1)
    assert bytes(b & m for b, m in zip(all_reserved, CMD_RESERVED)) == CMD_RESERVED
    assert all_reserved[:4] == bytes(4) and all_reserved[4] & 0x1F == 0
    assert all_reserved[6] & 0x0F == 0
    assert REASONS == tuple(kn.REASON_NAMES)  # the names of the rx records' stable codes


def test_no_frame_is_non_finite_and_the_largest_raw_requests_are_out_of_range():
    """NON_FINITE cannot come from the bus (integer signals): the largest raw values
    (+-3276.7 N*m, +-32767 rpm) are OUT_OF_RANGE in the compiled node even with the limits
    at the top of their range; the DBC range's ends (3000 N*m, 20000 rpm) pass."""
    cfg = with_overrides(Config(), loop={"command_torque_limit_nm": 3000.0,
                                         "command_speed_limit_rpm": 20000.0})
    node = PlantNode(build_tables(mapping_for(cfg), 1e-3), Plant(cfg, 1e-3), cfg)
    got = []
    cases = ((30000, 20000, 2, "OK"), (-30000, -20000, 1, "OK"), (30001, 0, 1, "OUT_OF_RANGE"),
             (0, 20001, 2, "OUT_OF_RANGE"), (32767, 0, 1, "OUT_OF_RANGE"),
             (-32768, 0, 1, "OUT_OF_RANGE"), (0, 32767, 2, "OUT_OF_RANGE"),
             (0, -32768, 2, "OUT_OF_RANGE"), (-32768, -32768, 1, "OUT_OF_RANGE"))
    for i, (t_raw, s_raw, mode, _) in enumerate(cases):
        data = command_bytes(t_raw, s_raw, mode, 1, i)
        node.rx_meta[0, :4] = (0, CMD_ID, 0, 8)
        node.rx_data[0, :8] = np.frombuffer(data, dtype=np.uint8)
        node.cycle(1, i * 1e-3, i, 0, 0.0, False)
        got.append(REASONS[node.rx_meta[0, kn.R_REASON]])
    assert got == [want for *_, want in cases]
    assert node.counts["NON_FINITE"] == 0
