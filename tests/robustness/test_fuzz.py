"""Fuzzing the bus (issue 7 §1), deterministic: the loop under a ManualClock, frames
injected through its ``on_cycle`` hook into an in-memory bus.

Every cycle a batch of frames (random ids 0..0x7FF, lengths 0..8 and data; random frames on
the command ids; crafted MotorCommands with a valid CRC but out-of-range torque/speed,
ControlMode outside the value table, counter repeats and jumps, wrong lengths; extended,
remote and error frames; and a well-behaved ECU that goes silent now and then so the
timeout and the recovery are exercised) is queued after cycle ``k`` and drained in cycle
``k + 1``. An independent oracle (bit-wise CRC from docs/can-interface.md, cantools for
the decode, its own model of the counter, timeout and recovery rules, in cycle indices)
gives the expected reason of every frame. Asserted:

* the loop never raises and the plant never faults (test A);
* every frame the plant sent decodes with cantools to finite values inside the DBC
  ``[min|max]`` of its signal;
* the reason of each MotorCommand, frame by frame, and the totals by reason
  (``LoopResult.command_reasons``), ``rx_other`` and ``control_rejected`` equal the
  oracle's, so the counts add up exactly to what was injected, per category;
* after every cycle the plant's state and command are the oracle's: the last valid
  command in Running, mode Off at 0 N*m otherwise, so no invalid frame reaches the plant.

Seeded: the seed is printed and named in every failure; ``BEVHIL_FUZZ_SEED=<n>`` replays a
run, ``BEVHIL_FUZZ_CYCLES`` changes its length. The real-time half of §1 (deadlines under
fuzz on the virtual bus) is in ``test_fuzz_realtime.py``.
"""

from __future__ import annotations

import collections
import math
import os
import secrets
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from bevhil.canio.codec import Codec
from bevhil.canio.dbc import load_and_check
from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.plant import indices as ix
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest

REPO = Path(__file__).resolve().parents[2]
DBC_PATH = REPO / "dbc" / "bevhil.dbc"
DB = cantools.database.load_file(str(DBC_PATH), strict=True)
CMD = DB.get_message_by_name("MotorCommand")
CTRL = DB.get_message_by_name("PlantControl")
CMD_ID, CTRL_ID = CMD.frame_id, CTRL.frame_id
_SIG = {s.name: s for s in CMD.signals}
TORQUE_MAX = max(abs(_SIG["TorqueRequest"].minimum), abs(_SIG["TorqueRequest"].maximum))
SPEED_MAX = max(abs(_SIG["SpeedRequest"].minimum), abs(_SIG["SpeedRequest"].maximum))
MODES = frozenset(int(k) for k in _SIG["ControlMode"].choices)
CONTROL_NAMES = {int(k): str(v) for k, v in CTRL.get_signal_by_name("Command").choices.items()}
#: DBC name of a PlantControl command -> LoopResult.control_applied key.
CONTROL_KEY = {"NoOp": "NOOP", "SetGrade": "SET_GRADE", "ReleaseGrade": "RELEASE_GRADE",
               "SetSOC": "SET_SOC", "Reset": "RESET", "Pause": "PAUSE", "Resume": "RESUME"}
STATUS_IDS = {m.frame_id for m in DB.messages if "PLANT" in m.senders}
RPM = 2.0 * math.pi / 60.0
PLANT_MODE = {0: ix.MODE_OFF, 1: ix.MODE_TORQUE, 2: ix.MODE_SPEED}
READY, RUNNING, SAFE = 1, 2, 3
REASONS = ("OK", "WRONG_LENGTH", "BAD_CHECKSUM", "COUNTER_REPEAT", "COUNTER_JUMP",
           "OUT_OF_RANGE", "NON_FINITE", "WRONG_ID")


def fuzz_seed() -> int:
    env = os.environ.get("BEVHIL_FUZZ_SEED", "").strip()
    return int(env, 0) if env else secrets.randbits(32)


def crc8_j1850(data: bytes) -> int:
    """Bit-wise CRC-8 SAE J1850, straight from docs/can-interface.md (not the table)."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def command_bytes(t_raw: int, s_raw: int, mode: int, enable: int, counter: int,
                  reserved: int = 0) -> bytes:
    """A MotorCommand from raw field values, with its CRC (independent of the codec)."""
    word = ((t_raw & 0xFFFF) | (s_raw & 0xFFFF) << 16 | (mode & 0xF) << 32
            | (enable & 1) << 36 | (counter & 0xF) << 48)
    # reserved bits 37..47 and 52..55 (covered by the CRC, ignored by the plant)
    word |= ((reserved & 0x7FF) << 37) | (((reserved >> 11) & 0xF) << 52)
    head = word.to_bytes(7, "little")
    return head + bytes([crc8_j1850(head)])


class Oracle:
    """The documented rules of docs/can-interface.md, in cycle indices (timeout ``T``
    cycles), written without the plant's code: the expected reason of each MotorCommand,
    and the state and effective command after each cycle."""

    def __init__(self, timeout_cycles: int, recover_count: int, control_enabled: bool,
                 torque_limit: float = TORQUE_MAX, speed_limit: float = SPEED_MAX):
        self.torque_limit, self.speed_limit = torque_limit, speed_limit
        self.T = timeout_cycles
        self.R = recover_count
        self.control_enabled = control_enabled
        self.ref: int | None = None
        self.last_valid = 0  # the monitor is armed at the first deadline (cycle 0)
        self.state = READY
        self.streak = 0
        self.cmd: dict | None = None
        self.paused = False
        self.control_applied: collections.Counter = collections.Counter()
        self.control_rejected = 0
        self.rx_other = 0
        self.timeouts = 0
        self.recoveries = 0

    def tick(self, c: int) -> None:
        """The monitor's timeout rule at cycle ``c`` (before each frame and each cycle)."""
        if c - self.last_valid >= self.T:
            if self.state != SAFE:
                self.state = SAFE
                self.timeouts += 1
            self.streak = 0
            self.ref = None

    def frame(self, c: int, msg: can.Message) -> str | None:
        """Expected handling of one received frame at cycle ``c``: a Reason name for a
        MotorCommand, None otherwise (counted in rx_other / control_*)."""
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.rx_other += 1
            return None
        if msg.arbitration_id == CMD_ID:
            return self.command(c, msg.dlc, bytes(msg.data))
        if msg.arbitration_id == CTRL_ID:
            self.control(c, msg)
            return None
        self.rx_other += 1
        return None

    def command(self, c: int, dlc: int, data: bytes) -> str:
        self.tick(c)
        if dlc != 8 or len(data) != 8:
            self.streak = 0
            return "WRONG_LENGTH"
        if crc8_j1850(data[:7]) != data[7]:
            self.streak = 0
            return "BAD_CHECKSUM"
        v = DB.decode_message(CMD_ID, data, decode_choices=False)
        ref, self.ref = self.ref, v["AliveCounter"]
        if ref is not None:
            delta = (v["AliveCounter"] - ref) % 16
            if delta == 0:
                self.streak = 0
                return "COUNTER_REPEAT"
            if delta > 1:
                self.streak = 0
                return "COUNTER_JUMP"
        if (abs(v["TorqueRequest"]) > self.torque_limit
                or abs(v["SpeedRequest"]) > self.speed_limit
                or v["ControlMode"] not in MODES):
            self.streak = 0
            return "OUT_OF_RANGE"
        self.last_valid = c
        self.cmd = v
        if self.state == SAFE:
            self.streak += 1
            if self.streak < self.R:
                return "OK"
            self.streak = 0
            self.recoveries += 1
        self.state = RUNNING if v["Enable"] and v["ControlMode"] != 0 else READY
        return "OK"

    def control(self, c: int, msg: can.Message) -> None:
        if not self.control_enabled or msg.dlc != 8:
            self.control_rejected += 1
            return
        name = CONTROL_NAMES.get(msg.data[0] if len(msg.data) else 0)
        if name is None:
            self.control_applied["UNKNOWN"] += 1
            self.control_rejected += 1
            return
        self.control_applied[CONTROL_KEY[name]] += 1
        if name == "Reset":  # monitor back to Ready, counter reference dropped, timer armed
            self.state, self.cmd, self.ref, self.streak, self.last_valid = READY, None, None, 0, c
        elif name == "Pause":
            self.paused = True
        elif name == "Resume":
            self.paused = False

    def expected_plant_command(self) -> tuple[float, float, float]:
        if self.state == RUNNING:
            v = self.cmd
            return (PLANT_MODE[v["ControlMode"]], float(v["TorqueRequest"]),
                    float(v["SpeedRequest"]) * RPM)
        return (ix.MODE_OFF, 0.0, 0.0)


class Generator:
    """Frames of every category, from one numpy Generator; the ECU part follows the
    oracle's counter reference so its frames are valid unless crafted not to be."""

    #: category -> weight (per frame)
    WEIGHTS = {
        "random_any_id": 0.30,      # any 11-bit id, any length, any data
        "random_command_id": 0.20,  # 0x100, any length, any data
        "random_control_id": 0.05,  # 0x180, any length, any data
        "crc_random_fields": 0.10,  # 0x100, valid CRC, every field random (raw)
        "out_of_range": 0.08,       # valid CRC and counter, torque/speed/mode beyond limits
        "counter_repeat": 0.05,     # valid CRC, counter = reference
        "counter_jump": 0.05,       # valid CRC, counter = reference + 2..15
        "wrong_length": 0.07,       # 0x100 with DLC 0..7 (valid CRC over what is there),
                                    # or DLC 8 with fewer data bytes
        "bad_checksum": 0.04,       # valid frame with one bit of the CRC or payload flipped
        "ext_rtr_err": 0.04,        # extended (also id 0x100), remote, error frames
        "control_crafted": 0.02,    # 0x180, DLC 8, Command 0..9, extreme values
    }

    def __init__(self, rng: np.random.Generator, oracle: Oracle, frames_per_cycle: int):
        self.rng = rng
        self.oracle = oracle
        self.n = frames_per_cycle
        self.cats = list(self.WEIGHTS)
        w = np.array(list(self.WEIGHTS.values()))
        self.p = w / w.sum()
        self.silent_until = -1
        self.clean_until = -1

    def _rand_bytes(self, n: int) -> bytes:
        return self.rng.integers(0, 256, n, dtype=np.uint8).tobytes()

    def _next_counter(self) -> int:
        ref = self.oracle.ref
        return int(self.rng.integers(0, 16)) if ref is None else (ref + 1) % 16

    def _valid(self) -> bytes:
        r = self.rng
        mode = int(r.choice([0, 1, 1, 1, 2]))
        return command_bytes(int(r.integers(-3000, 3001)),  # +-300 N*m: a physical request
                             int(r.integers(-6000, 6001)), mode, int(r.random() < 0.9),
                             self._next_counter())

    def message(self, cat: str) -> can.Message:
        r = self.rng
        ext = rtr = err = False
        if cat == "random_any_id":
            fid, dlc = int(r.integers(0, 0x800)), int(r.integers(0, 9))
            data = self._rand_bytes(dlc)
        elif cat == "random_command_id":
            fid, dlc = CMD_ID, int(r.integers(0, 9))
            data = self._rand_bytes(dlc)
        elif cat == "random_control_id":
            fid, dlc = CTRL_ID, int(r.integers(0, 9))
            data = self._rand_bytes(dlc)
        elif cat == "crc_random_fields":
            fid, dlc = CMD_ID, 8
            data = command_bytes(int(r.integers(-32768, 32768)), int(r.integers(-32768, 32768)),
                                 int(r.integers(0, 16)), int(r.integers(0, 2)),
                                 int(r.integers(0, 16)), int(r.integers(0, 1 << 15)))
        elif cat == "out_of_range":
            fid, dlc = CMD_ID, 8
            t, s, m = 0, 0, 1
            which = int(r.integers(0, 4))
            o = self.oracle  # just beyond the configured limit .. the raw extreme
            big_t = int(r.choice([-1, 1])) * int(r.integers(int(o.torque_limit * 10) + 1, 32768))
            big_s = int(r.choice([-1, 1])) * int(r.integers(int(o.speed_limit) + 1, 32768))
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
            full = self._valid()
            if r.random() < 0.5:
                dlc = int(r.integers(0, 8))
                data = full[:dlc]
                if dlc >= 2:  # a CRC over the bytes that are there, in the last one
                    data = data[:-1] + bytes([crc8_j1850(data[:-1])])
            else:
                dlc = 8
                data = full[:int(r.integers(0, 8))]
        elif cat == "bad_checksum":
            fid, dlc = CMD_ID, 8
            b = bytearray(self._valid())
            bit = int(r.integers(0, 64))
            b[bit // 8] ^= 1 << (bit % 8)
            data = bytes(b)
        elif cat == "ext_rtr_err":
            kind = int(r.integers(0, 3))
            dlc = int(r.integers(0, 9))
            data = self._valid()[:dlc] if kind != 1 else b""
            if kind == 0:
                ext, fid = True, int(r.choice([CMD_ID, CTRL_ID, int(r.integers(0, 1 << 29))]))
            elif kind == 1:
                rtr, fid = True, int(r.choice([CMD_ID, CTRL_ID]))
            else:
                err, fid = True, int(r.choice([CMD_ID, 0]))
        elif cat == "control_crafted":
            fid, dlc = CTRL_ID, 8
            cmd = int(r.integers(0, 10))
            grade = int(r.choice([-32768, 32767, int(r.integers(-32768, 32768))]))
            soc = int(r.choice([0, 65535, int(r.integers(0, 65536))]))
            data = bytes([cmd]) + (grade & 0xFFFF).to_bytes(2, "little") + \
                soc.to_bytes(2, "little") + bytes(3)
        elif cat == "ecu_valid":
            fid, dlc = CMD_ID, 8
            data = self._valid()
        else:  # pragma: no cover
            raise AssertionError(cat)
        return can.Message(arbitration_id=fid, data=data, dlc=dlc, is_extended_id=ext,
                           is_remote_frame=rtr, is_error_frame=err, check=False)

    #: crafted categories that can be accepted (in range, counter fitting by chance or with
    #: no reference): replaced by out_of_range while the ECU is silent, so a silence is a
    #: real loss of valid commands and the timeout fires
    CAN_BE_VALID = {"crc_random_fields", "counter_repeat", "counter_jump"}
    #: categories that are not MotorCommands
    OTHER_IDS = {"random_any_id", "random_control_id", "ext_rtr_err", "control_crafted"}

    def batch(self, k: int):
        """Frames to queue after cycle ``k``, made one by one (each after the oracle has
        seen the previous one, so "reference + 1" is the reference at that frame)."""
        r = self.rng
        n = int(r.integers(0, 2 * self.n + 1))
        cats = [self.cats[i] for i in r.choice(len(self.cats), size=n, p=self.p)]
        # the ECU: one valid command every 10 cycles, silent for 50..300 cycles now and then
        # and then 40 cycles without rejected frames on 0x100 (any rejected frame restarts
        # the recovery count, so under constant garbage the plant rightly stays safe)
        if k >= self.clean_until and r.random() < 0.004:
            self.silent_until = k + int(r.integers(50, 300))
            self.clean_until = self.silent_until + 40
        if k < self.silent_until:
            cats = ["out_of_range" if c in self.CAN_BE_VALID else c for c in cats]
        elif k < self.clean_until:
            cats = [c if c in self.OTHER_IDS else "random_any_id" for c in cats]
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


def run_fuzz(seed: int, cycles: int, frames_per_cycle: int, control_enabled: bool):
    """One deterministic fuzz run; returns (loop, oracle, table, per-frame mismatches)."""
    rng = np.random.default_rng(seed)
    codec = Codec(load_and_check(DBC_PATH)[0])
    cfg = with_overrides(Config(), loop={"max_rx_per_cycle": 2 * frames_per_cycle + 2},
                         control={"plant_control_enabled": control_enabled})
    rate = cfg.loop.rate_hz
    T = round(cfg.loop.command_timeout_s * rate)
    assert abs(T - cfg.loop.command_timeout_s * rate) < 1e-9
    # the command limits: [loop] command_*_limit where the config has them, else the DBC's
    oracle = Oracle(T, cfg.loop.recover_count, control_enabled,
                    getattr(cfg.loop, "command_torque_limit_nm", TORQUE_MAX),
                    getattr(cfg.loop, "command_speed_limit_rpm", SPEED_MAX))
    gen = Generator(rng, oracle, frames_per_cycle)
    bus = FuzzBus()
    table: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    expected_reasons: collections.deque = collections.deque()
    bad: list[str] = []
    state_log = collections.Counter()
    faults = {"cycles": 0}

    loop = HilLoop(cfg, bus, clock=ManualClock(100.0), codec=codec, duration_s=cycles / rate,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    real_on_frame = loop.monitor.on_frame
    got_reasons: list[tuple[int, str]] = []

    def on_frame(data, dlc, now):  # instrumentation only: record the reason of each frame
        reason = real_on_frame(data, dlc, now)
        got_reasons.append((loop.sched.k, reason.name))
        return reason

    loop.monitor.on_frame = on_frame

    def hook(lp: HilLoop) -> None:
        k = lp.sched.k
        # what cycle k did with the batch queued after k - 1 (classified at queueing time)
        while got_reasons:
            ck, reason = got_reasons.pop(0)
            exp_cat, exp_reason, exp_k = expected_reasons.popleft()
            if (reason, ck) != (exp_reason, exp_k) and len(bad) < 10:
                bad.append(f"cycle {ck}: {exp_cat} frame got {reason}, oracle {exp_reason}")
        oracle.tick(k)  # the cycle's own monitor.update(now)
        if lp.fault:
            faults["cycles"] += 1
            expected_state, expected_cmd = 4, (ix.MODE_OFF, 0.0, 0.0)
        else:
            expected_state, expected_cmd = oracle.state, oracle.expected_plant_command()
        state_log[int(lp.state)] += 1
        u = lp.plant.u
        got_cmd = (float(u[ix.U_MODE]), float(u[ix.U_TORQUE]), float(u[ix.U_SPEED]))
        if int(lp.state) != expected_state or not all(
                math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
                for a, b in zip(got_cmd, expected_cmd)):
            if len(bad) < 10:
                bad.append(f"cycle {k}: state {int(lp.state)} command {got_cmd}, oracle "
                           f"state {expected_state} command {expected_cmd}")
        if k + 1 >= cycles:
            return  # nothing is received after the last cycle
        oracle.tick(k + 1)  # what the first on_frame of cycle k + 1 does first
        for cat, msg in gen.batch(k):
            reason = oracle.frame(k + 1, msg)
            table[cat][reason or "-"] += 1
            if reason is not None:
                expected_reasons.append((cat, reason, k + 1))
            bus.rx.append(msg)

    loop.on_cycle = hook
    try:
        res = loop.run()
    finally:
        bus.shutdown()
    assert not expected_reasons and not got_reasons
    return loop, res, oracle, table, bad, bus, state_log, faults


def _seed_banner(seed: int, what: str) -> None:
    print(f"\n{what}: BEVHIL_FUZZ_SEED={seed}")


def _check_counts(res, oracle, table, seed):
    injected = sum(sum(c.values()) for c in table.values())
    expected = collections.Counter()
    for c in table.values():
        expected.update({r: n for r, n in c.items() if r != "-"})
    got = {r: n for r, n in res.command_reasons.items() if n}
    assert got == {r: n for r, n in expected.items() if n}, f"seed {seed}"
    assert res.rx_frames == injected, f"seed {seed}"
    assert res.rx_other == oracle.rx_other, f"seed {seed}"
    assert res.control_rejected == oracle.control_rejected, f"seed {seed}"
    assert res.rx_limit_hits == 0
    # every injected frame is accounted for exactly once: a MotorCommand reason, another
    # id / frame type, or a PlantControl frame (applied, or rejected)
    applied = sum(n for name, n in res.control_applied.items() if name != "UNKNOWN")
    assert (sum(res.command_reasons.values()) + res.rx_other + applied
            + res.control_rejected) == injected, f"seed {seed}"
    return injected, expected


def _print_table(table, res, oracle, bus_counts, state_log):
    cols = list(REASONS[:6]) + ["-"]
    print(f"{'category':<20}" + "".join(f"{c:>15}" for c in cols))
    for cat, c in sorted(table.items()):
        print(f"{cat:<20}" + "".join(f"{c.get(r, 0):>15}" for r in cols))
    print(f"rx_frames {res.rx_frames}  rx_other {res.rx_other}  control_rejected "
          f"{res.control_rejected}  control_applied {res.control_applied}")
    print(f"timeouts {oracle.timeouts}  recoveries {oracle.recoveries}  cycles by state "
          f"{dict(state_log)}  published {bus_counts}")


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
    injected, expected = _check_counts(res, oracle, table, seed)
    if cycles >= 2500:
        assert injected >= 100_000, injected
    assert res.cycles == cycles and res.overruns == 0
    assert res.nonfinite_steps == 0 and faults["cycles"] == 0, f"seed {seed}"
    # each rule was exercised, and the crafted categories got the reason they were made for
    for reason in REASONS[:6]:
        assert expected[reason] > 0, f"seed {seed}: no {reason} frame"
    assert set(table["out_of_range"]) == {"OUT_OF_RANGE"}
    assert set(table["wrong_length"]) == {"WRONG_LENGTH"}
    assert set(table["bad_checksum"]) == {"BAD_CHECKSUM"}
    assert set(table["counter_repeat"]) <= {"COUNTER_REPEAT", "OK", "OUT_OF_RANGE"}
    assert set(table["ext_rtr_err"]) == {"-"}
    assert oracle.timeouts >= 1 and oracle.recoveries >= 1, f"seed {seed}"
    assert state_log[RUNNING] > 0 and state_log[SAFE] > 0
    # statuses went on at their cycle times throughout (1 kHz: 10, 10, 20, 100, 100 ms)
    assert published["MotorStatus"] == published["BatteryStatus"] == cycles // 10


@pytest.mark.slow
def test_fuzz_frames_with_plant_control_enabled():
    """The same with PlantControl accepted: random and crafted SetGrade/SetSOC/Reset/Pause
    frames (extreme values included) on top of the command fuzz. A non-finite plant step
    would be the plant's Fault (zero torque): allowed by the rules, counted, and reported."""
    seed = fuzz_seed()
    _seed_banner(seed, "fuzz (PlantControl enabled)")
    cycles = int(os.environ.get("BEVHIL_FUZZ_CYCLES_CONTROL", "1000"))
    loop, res, oracle, table, bad, bus, state_log, faults = run_fuzz(
        seed, cycles, frames_per_cycle=20, control_enabled=True)
    published = check_published(bus.sent, seed)
    _print_table(table, res, oracle, published, state_log)
    assert not bad, f"seed {seed}: " + "; ".join(bad)
    _check_counts(res, oracle, table, seed)
    assert {k: v for k, v in res.control_applied.items() if v} == {
        k: v for k, v in oracle.control_applied.items() if v}, f"seed {seed}"
    assert oracle.control_applied["RESET"] > 0 and oracle.control_applied["SET_GRADE"] > 0
    assert math.isfinite(loop.plant.t) and np.all(np.isfinite(loop.plant.x)), f"seed {seed}"
    assert 0.0 <= loop.plant.soc <= 1.0


def test_oracle_crc_and_builder_match_the_documented_examples():
    """The test's own CRC and frame builder against docs/can-interface.md."""
    assert crc8_j1850(b"123456789") == 0x4B
    assert command_bytes(1500, 3000, 1, 1, 5).hex(" ").upper() == "DC 05 B8 0B 11 00 05 97"
    assert command_bytes(-500, -1500, 2, 1, 6).hex(" ").upper() == "0C FE 24 FA 12 00 06 AA"


def test_non_finite_requests_are_rejected_through_the_python_api():
    """NON_FINITE cannot come from the bus (integer signals): the Python API path."""
    from bevhil.canio.command import CommandValidator, Reason

    v = CommandValidator(Codec(load_and_check(DBC_PATH)[0]))
    for t, s in ((math.nan, 0.0), (0.0, math.inf), (-math.inf, math.nan)):
        assert v.check_values(t, s, 1) == Reason.NON_FINITE
    assert v.check_values(3000.0, 20000.0, 2) == Reason.OK
    assert v.check_values(3000.1, 0.0, 1) == Reason.OUT_OF_RANGE
