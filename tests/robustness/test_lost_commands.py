"""Lost commands (issue 7 §2): randomised timeout and recovery trials, seeded.

Each trial draws a loop rate among the allowed ones (100..5000 Hz, a whole number of
periods in every DBC cycle time: the multiples of 100 Hz), a ``loop.command_timeout_s`` in
its valid range (whole microseconds, log-uniform), a ``loop.recover_count``, and wake
lateness (the time the loop stamps a frame with: the wake time of the cycle that drains
it) either zero or random within the first half of each cycle. The expected cycles come
from exact rational arithmetic (``fractions.Fraction``) on the documented rules, never from
the plant's code:

* SafeState at the first cycle whose wake time is at or after ``t_last + timeout``
  (``t_last`` = the wake of the cycle that accepted the last valid frame), so at most one
  cycle after the timeout deadline; with on-time wakes exactly
  ``c_last + ceil(timeout * rate)``; zero torque from that cycle on, CommandTimeout set;
* leaving it: ``recover_count`` consecutive valid frames with a progressing AliveCounter;
  on the last one Running (Enable=1, mode Torque/Speed: the plant gets that command) or
  Ready; with fewer, or with a rejected frame or a timeout gap in between, SafeState stays.

``BEVHIL_FUZZ_SEED`` replays; ``BEVHIL_LOST_TRIALS`` changes the number of loop trials.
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
from crccheck.crc import Crc8SaeJ1850

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.node import kernel as kn
from bevhil.node.mapping import mapping_for
from bevhil.node.node import PlantNode
from bevhil.node.quantities import Fault
from bevhil.node.tables import build_tables
from bevhil.plant import indices as ix
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.sim.plant import Plant
from bevhil.testing.membus import MemoryBus

REPO = Path(__file__).resolve().parents[2]
DB = cantools.database.load_file(str(REPO / "dbc" / "bevhil.dbc"), strict=True)
CMD = DB.get_message_by_name("MotorCommand")
CMD_ID = CMD.frame_id
MAPPING = mapping_for(Config())
#: every loop rate the loop accepts whose period divides all DBC cycle times (10, 20, 100 ms)
RATES = [r for r in range(100, 5001, 100)
         if all((m.cycle_time * r) % 1000 == 0 for m in DB.messages if m.cycle_time)]
JITTER_STEPS = 64  # wake lateness in units of period / 64, at most 31 of them
T0 = 100.0
READY, RUNNING, SAFE = 1, 2, 3


def command(torque: float, counter: int, mode: int = 1, enable: int = 1) -> bytes:
    """A MotorCommand built with cantools, its CRC-8 SAE J1850 (byte 7) by crccheck:
    independent of the node's encoder (*mode* may be off the value table)."""
    data = bytearray(CMD.encode({"TorqueRequest": torque, "SpeedRequest": 0.0,
                                 "ControlMode": mode, "Enable": enable,
                                 "AliveCounter": counter, "Checksum": 0}, strict=False))
    data[7] = Crc8SaeJ1850.calc(data[:7])
    return bytes(data)


def fuzz_seed() -> int:
    env = os.environ.get("BEVHIL_FUZZ_SEED", "").strip()
    return int(env, 0) if env else secrets.randbits(32)


class JitterClock(ManualClock):
    """ManualClock whose wake (``spin_until``) is ``due + m * period / 64`` with ``m`` from
    a list per call (0 when the list is exhausted)."""

    __slots__ = ("late", "period", "t0")

    def __init__(self, t0, period, late):
        super().__init__(t0)
        self.t0, self.period, self.late = t0, period, late

    def spin_until(self, t):
        k = round((t - self.t0) / self.period)  # the deadline's cycle index
        m = self.late[k] if k < len(self.late) else 0
        self.t = max(self.t, t + m * self.period / JITTER_STEPS)
        return self.t


def frame(data: bytes) -> can.Message:
    return can.Message(arbitration_id=CMD_ID, data=data, is_extended_id=False, check=False)


def draw_trial(rng: np.random.Generator) -> dict:
    rate = int(rng.choice(RATES))
    # whole microseconds in [5 ms, 10 s], at most 3000 cycles (trial length)
    hi = min(10.0, 3000.0 / rate)
    timeout_us = int(round(math.exp(rng.uniform(math.log(0.005), math.log(hi))) * 1e6))
    timeout_us = min(max(timeout_us, 5000), 10_000_000)
    recover = int(rng.choice([1, 2, 3, 3, 3, 4, 5, 8, int(rng.integers(1, 101))]))
    jitter = bool(rng.random() < 0.5)
    return {"rate": rate, "timeout_us": timeout_us, "recover": recover, "jitter": jitter}


def run_trial(rng: np.random.Generator, tr: dict) -> dict:
    """One timeout + recovery trial through the real loop; returns what it found."""
    rate, R = tr["rate"], tr["recover"]
    P = Fraction(1, rate)
    timeout = Fraction(tr["timeout_us"], 1_000_000)
    cfg = with_overrides(Config(), loop={"rate_hz": float(rate), "spin_s": 0.0,
                                         "command_timeout_s": tr["timeout_us"] / 1e6,
                                         "recover_count": R,
                                         "max_rx_per_cycle": 1000})
    t_cycles = math.ceil(timeout * rate)
    n_cycles = 3 * t_cycles + 12 * (R + 4) + 200  # more than the schedule below needs
    late = [int(rng.integers(0, JITTER_STEPS // 2)) if tr["jitter"] else 0
            for _ in range(n_cycles + 10)]
    late[0] = 0  # cycle 0 starts at the clock's reading (the monitor is armed there)
    # wake of cycle k (exact); the loop's t0 is the clock's reading at start (T0)
    wake = lambda k: k * P + late[k] * P / JITTER_STEPS  # noqa: E731
    # gap (in cycles) that is safely below the timeout whatever the lateness
    safe_gap = max(0, math.floor((timeout - P / 2) / P))
    ecu_counter = int(rng.integers(0, 16))
    plan: dict[int, list] = collections.defaultdict(list)

    def put(k, data):
        plan[k].append(data)

    def valid(torque, mode=1, enable=1):
        nonlocal ecu_counter
        data = command(torque, ecu_counter, mode, enable)
        ecu_counter = (ecu_counter + 1) % 16
        return data

    # phase A: a few valid commands (Running); the first is queued before the run
    # (received in cycle 0, "inject cycle" -1), the last is received in cycle c_last
    n_a = int(rng.integers(1, 5))
    k = -1
    for i in range(n_a):
        put(k, valid(float(rng.integers(1, 200))))
        if i < n_a - 1:
            k += int(rng.integers(0, min(safe_gap, 20) + 1))
    c_last = k + 1
    # expected SafeState cycle: the first c > c_last with wake(c) - wake(c_last) >= timeout
    c_safe = c_last + 1
    while wake(c_safe) - wake(c_last) < timeout:
        c_safe += 1
    # phase B: recovery frames starting a few cycles after SafeState
    start = c_safe + int(rng.integers(0, 20))
    kind = str(rng.choice(["exact", "fewer", "rejected_between", "gap_between", "more"],
                          p=[0.4, 0.2, 0.15, 0.1, 0.15]))
    if kind == "fewer" and R == 1:
        kind = "exact"
    if kind in ("rejected_between", "gap_between") and R == 1:
        kind = "more"
    sp = int(rng.integers(0, min(safe_gap, 5) + 1))  # spacing of recovery frames, cycles
    ecu_counter = int(rng.integers(0, 16))  # a restarted ECU: any counter is taken first
    rec_frames = []  # (inject cycle, data, valid?)
    kb = start
    n_valid = {"exact": R, "fewer": int(rng.integers(1, R)) if R > 1 else 0,
               "more": R + int(rng.integers(1, 4))}.get(kind, R)
    enable = int(rng.random() < 0.8)
    mode = int(rng.choice([0, 1, 2])) if rng.random() < 0.3 else 1
    if kind in ("exact", "fewer", "more"):
        for i in range(n_valid):
            rec_frames.append((kb, valid(50.0 + i, mode, enable)))
            kb += sp
        expect_recover_at_frame = R if n_valid >= R else None
    elif kind == "rejected_between":
        j = int(rng.integers(1, R))  # j valid, one rejected, then R valid
        for i in range(j):
            rec_frames.append((kb, valid(50.0 + i, mode, enable)))
            kb += sp
        bad = str(rng.choice(["crc", "jump", "repeat", "range"]))
        if bad == "crc":
            b = bytearray(valid(0.0))
            b[7] ^= 0x5A
            ecu_counter = (ecu_counter - 1) % 16  # the reference did not move
        elif bad == "jump":
            ecu_counter = (ecu_counter + int(rng.integers(1, 15))) % 16
            b = valid(0.0)  # the reference re-synchronises to it
        elif bad == "repeat":
            ecu_counter = (ecu_counter - 1) % 16
            b = valid(0.0)
        else:
            b = valid(0.0, mode=int(rng.integers(3, 16)))  # ControlMode off the table
        rec_frames.append((kb, bytes(b)))
        kb += sp
        for i in range(R):
            rec_frames.append((kb, valid(80.0 + i, mode, enable)))
            kb += sp
        expect_recover_at_frame = j + 1 + R
    else:  # gap_between: j valid, a silence >= timeout, then R valid
        j = int(rng.integers(1, R))
        for i in range(j):
            rec_frames.append((kb, valid(50.0 + i, mode, enable)))
            kb += sp
        kb += t_cycles + 1
        for i in range(R):
            rec_frames.append((kb, valid(80.0 + i, mode, enable)))
            kb += sp
        expect_recover_at_frame = j + R
    for kk, data in rec_frames:
        put(kk, data)
    end = kb + 5
    assert end < n_cycles

    states, cmds = {}, {}

    def hook(lp):
        k = lp.sched.k
        states[k] = int(lp.state)
        u = lp.plant.u
        cmds[k] = (float(u[ix.U_MODE]), float(u[ix.U_TORQUE]))
        for data in plan.get(k, ()):
            lp.bus.rx.append(frame(data))

    bus = MemoryBus(keep_sent=False, channel_info="trials")
    for data in plan.pop(-1, ()):
        bus.rx.append(frame(data))
    clock = JitterClock(T0, 1.0 / rate, late)
    loop = HilLoop(cfg, bus, clock=clock, duration_s=end / rate, on_cycle=hook,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    try:
        loop.run()
    finally:
        bus.shutdown()
    return {"states": states, "cmds": cmds, "c_last": c_last, "c_safe": c_safe,
            "t_cycles": t_cycles, "rec_frames": rec_frames, "kind": kind,
            "recover_frame": expect_recover_at_frame, "mode": mode, "enable": enable,
            "wake": wake, "timeout": timeout, "P": P, "res": loop.result, "end": end,
            "faults": loop.monitor.faults}


def check_trial(tr: dict, out: dict, where: str) -> str:
    """Assert one trial; returns the outcome name for the tally."""
    st, cmds = out["states"], out["cmds"]
    c_last, c_safe = out["c_last"], out["c_safe"]
    wake, timeout, P = out["wake"], out["timeout"], out["P"]
    assert st[c_last] == RUNNING, where
    assert all(st[k] == RUNNING for k in range(c_last, c_safe)), where
    assert st[c_safe] == SAFE, f"{where}: state {st[c_safe]} at the expected SafeState cycle"
    # the rule, restated: the timeout deadline lies within the cycle before SafeState
    deadline = wake(c_last) + timeout
    assert wake(c_safe - 1) < deadline <= wake(c_safe), where
    if not tr["jitter"]:
        assert c_safe - c_last == math.ceil(timeout / P), where  # exact cycle index
    assert cmds[c_safe] == (ix.MODE_OFF, 0.0), where
    # recovery: the cycle receiving the n-th recovery frame is (its inject cycle) + 1
    rx_cycles = [k + 1 for k, _ in out["rec_frames"]]
    first_rx = rx_cycles[0]
    assert all(st[k] == SAFE for k in range(c_safe, first_rx)), where
    n = out["recover_frame"]
    if n is None:  # fewer than recover_count: SafeState to the end, zero torque
        assert all(st[k] == SAFE and cmds[k] == (ix.MODE_OFF, 0.0)
                   for k in range(c_safe, out["end"])), where
        return "stayed_safe"
    k_rec = rx_cycles[n - 1]
    # several frames in one cycle: the state is seen at the end of the cycle
    assert all(st[k] == SAFE and cmds[k] == (ix.MODE_OFF, 0.0)
               for k in range(c_safe, k_rec)), f"{where}: left SafeState early"
    active = out["enable"] and out["mode"] != 0
    assert st[k_rec] == (RUNNING if active else READY), f"{where}: {st[k_rec]} at {k_rec}"
    if active and all(k != k_rec for k in rx_cycles[n:]):
        mode = {1: ix.MODE_TORQUE, 2: ix.MODE_SPEED}[out["mode"]]
        base = 80 if out["kind"] in ("rejected_between", "gap_between") else 50
        want_t = float(base + tr["recover"] - 1)  # the R-th valid frame of the last streak
        assert cmds[k_rec] == (mode, want_t), f"{where}: {cmds[k_rec]}"
    elif not active:
        assert cmds[k_rec] == (ix.MODE_OFF, 0.0), where
    return "recovered_running" if active else "recovered_ready"


@pytest.mark.slow
def test_timeout_and_recovery_trials_through_the_loop():
    seed = fuzz_seed()
    n_trials = int(os.environ.get("BEVHIL_LOST_TRIALS", "1000"))
    print(f"\nlost-command trials: BEVHIL_FUZZ_SEED={seed} BEVHIL_LOST_TRIALS={n_trials}")
    rng = np.random.default_rng(seed)
    tally = collections.Counter()
    rates, kinds = collections.Counter(), collections.Counter()
    tmin, tmax = math.inf, 0.0
    for i in range(n_trials):
        tr = draw_trial(rng)
        where = f"seed {seed} trial {i} {tr}"
        out = run_trial(rng, tr)
        tally[check_trial(tr, out, where)] += 1
        kinds[out["kind"]] += 1
        rates[tr["rate"]] += 1
        tmin, tmax = min(tmin, tr["timeout_us"]), max(tmax, tr["timeout_us"])
        assert out["res"].rx_limit_hits == 0 and out["res"].nonfinite_steps == 0, where
    print(f"trials {n_trials}: outcomes {dict(tally)}; kinds {dict(kinds)}; "
          f"{len(rates)} rates; timeouts {tmin / 1e3:g}..{tmax / 1e3:g} ms")
    assert sum(tally.values()) == n_trials >= 1


class NodeCycles:
    """The compiled node (``PlantNode``) of one trial's config, cycled by hand at explicit
    wake times: no loop, no clock, no bus. Its plant is shared per rate (it takes ~25 ms to
    build; the monitor does not read it)."""

    _plants: dict[int, Plant] = {}

    def __init__(self, rate: int, timeout_us: int, recover: int):
        cfg = with_overrides(Config(), loop={"command_timeout_s": timeout_us / 1e6,
                                             "recover_count": recover})
        plant = self._plants.get(rate)
        if plant is None:
            plant = self._plants[rate] = Plant(Config(), 1.0 / rate)
        self.node = PlantNode(build_tables(MAPPING, 1.0 / rate), plant, cfg)
        assert self.node.par[kn.P_TIMEOUT] == timeout_us / 1e6
        self.k = 0

    def reset(self, now: float) -> None:
        self.node.reset_monitor(now)

    def cycle(self, now: float, frame: bytes | None = None) -> int:
        """One cycle woken at *now* (taking *frame*, if any); returns the frame's reason."""
        node = self.node
        nrx = 0
        if frame is not None:
            node.rx_meta[0, :4] = (0, CMD_ID, 0, len(frame))
            node.rx_data[0, :len(frame)] = np.frombuffer(frame, dtype=np.uint8)
            nrx = 1
        node.cycle(nrx, now, self.k, 0, 0.0, False)
        self.k += 1
        return int(node.rx_meta[0, kn.R_REASON]) if nrx else -1

    @property
    def state(self) -> int:
        return self.node.state

    @property
    def effective(self) -> tuple[float, float]:
        """(mode, torque) the plant got this cycle."""
        u = self.node.plant.u
        return float(u[ix.U_MODE]), float(u[ix.U_TORQUE])


def test_monitor_trials_with_random_frame_times_within_a_cycle():
    """The compiled node's monitor alone (it never reads a clock; the cycles are called
    with explicit wake times): 2,000 trials with the last valid frame at a random time
    inside a cycle (k + j/1000 periods), the full timeout range up to 10 s, a cycle at
    every cycle deadline around the expected one. SafeState at the first deadline at or
    after t_last + timeout, i.e. within timeout + one cycle of the frame."""
    seed = fuzz_seed()
    print(f"\nmonitor trials: BEVHIL_FUZZ_SEED={seed}")
    rng = np.random.default_rng(seed)
    for i in range(2000):
        rate = int(rng.choice(RATES))
        P = Fraction(1, rate)
        timeout = Fraction(int(rng.integers(5000, 10_000_001)), 1_000_000)
        R = int(rng.integers(1, 10))
        m = NodeCycles(rate, int(timeout * 1_000_000), R)
        t0 = 50.0
        ctr = int(rng.integers(0, 16))
        c_f = int(rng.integers(0, 50))
        frac = Fraction(int(rng.integers(0, 1000)), 1000)
        t_f = (c_f + frac) * P
        m.reset(t0 + float(t_f))  # armed at the frame: it is Running, not late
        where = f"seed {seed} trial {i}: rate {rate}, timeout {float(timeout)}, frame at " \
                f"{float(t_f)} s"
        assert m.cycle(t0 + float(t_f), command(10.0, ctr)) == kn.OK, where
        assert m.state == RUNNING and m.effective == (ix.MODE_TORQUE, 10.0), where
        c_exp = math.ceil((t_f + timeout) / P)  # first deadline at or after
        assert c_exp * P - (t_f + timeout) < P  # within timeout + one cycle of the frame
        for c in sorted({c_f + 1, max(c_f + 1, c_exp - 2), max(c_f + 1, c_exp - 1)}):
            if c < c_exp:
                m.cycle(t0 + float(c * P))
                assert m.state == RUNNING, f"{where}: c {c}"
        m.cycle(t0 + float(c_exp * P))
        assert m.state == SAFE, where
        assert m.effective == (ix.MODE_OFF, 0.0), where
        assert m.node.faults & Fault.COMMAND_TIMEOUT, where
        # recovery: R consecutive valid frames within the timeout of each other
        t = c_exp * P
        ctr = int(rng.integers(0, 16))
        for j in range(R):
            t += min(timeout / 2, P * int(rng.integers(0, 4)))
            m.cycle(t0 + float(t))
            assert m.cycle(t0 + float(t), command(20.0 + j, ctr)) == kn.OK, where
            ctr = (ctr + 1) % 16
            want = RUNNING if j == R - 1 else SAFE
            assert m.state == want, f"{where}: after {j + 1} of {R} frames"
        assert m.effective == (ix.MODE_TORQUE, 20.0 + R - 1), where
