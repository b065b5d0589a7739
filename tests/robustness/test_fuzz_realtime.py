"""Fuzzing the bus in real time (issue 7 §1, "keeps its deadlines"): a quiet run and a
fuzzed run of the same length on python-can's virtual bus at 1 kHz, a scripted ECU thread
sending valid MotorCommands every 10 ms in both, and in the fuzzed one a second thread
sending random frames (any id including 0x100 and 0x180, any length and data) at a bounded
rate (500 frames/s here). Asserted: nothing crashes or faults, nothing is lost in the
recording (dropped frames and rows 0, every received and sent frame in the CAN log), the
fuzz frames arrive. The overruns of both runs are printed, not asserted: they are
wall-clock figures, and two quiet runs on the shared 2-CPU machine differ by several
percent (docs/reliability.md). The comparison with numbers is
bench/bench_fuzz.py (prints numbers, asserts nothing about time).

``BEVHIL_FUZZ_SEED`` replays the fuzz frames; ``BEVHIL_FUZZ_RT_SECONDS`` (default 3) sets
the length of each run.
"""

from __future__ import annotations

import json
import os
import secrets
import threading
import time
import uuid
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.rt.recorder import Recorder

REPO = Path(__file__).resolve().parents[2]
FUZZ_RATE = 500.0  # frames/s
CMD = cantools.database.load_file(str(REPO / "dbc" / "bevhil.dbc"), strict=True).get_message_by_name(
    "MotorCommand")


class Ecu(threading.Thread):
    def __init__(self, channel: str):
        super().__init__(name="ecu", daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.stop = threading.Event()
        self.sent = 0
        self.frames: set[tuple[int, bytes]] = set()

    def run(self):
        due, ctr = time.monotonic(), 0
        try:
            while not self.stop.is_set():
                data = bytearray(CMD.encode({"TorqueRequest": 60.0, "SpeedRequest": 0.0,
                                             "ControlMode": 1, "Enable": 1,
                                             "AliveCounter": ctr, "Checksum": 0}))
                data[7] = Crc8SaeJ1850.calc(data[:7])
                self.frames.add((CMD.frame_id, bytes(data)))
                self.bus.send(can.Message(arbitration_id=CMD.frame_id, data=bytes(data),
                                          is_extended_id=False))
                ctr, self.sent = (ctr + 1) % 16, self.sent + 1
                due += 0.01
                self.stop.wait(max(0.0, due - time.monotonic()))
        finally:
            self.bus.shutdown()


class Fuzzer(threading.Thread):
    """Random frames at ``rate`` frames/s (absolute deadlines, in bursts of ``burst``)."""

    def __init__(self, channel: str, seed: int, rate: float, burst: int = 5):
        super().__init__(name="fuzzer", daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.rng = np.random.default_rng(seed)
        self.rate, self.burst = rate, burst
        self.stop = threading.Event()
        self.sent = 0
        self.frames: list[tuple[int, bytes]] = []  # in the order sent

    def run(self):
        r = self.rng
        due = time.monotonic()
        try:
            while not self.stop.is_set():
                for _ in range(self.burst):
                    u = r.random()
                    fid = 0x100 if u < 0.4 else 0x180 if u < 0.5 else int(r.integers(0, 0x800))
                    dlc = int(r.integers(0, 9))
                    data = r.integers(0, 256, dlc, dtype=np.uint8).tobytes()
                    self.frames.append((fid, data))
                    self.bus.send(can.Message(arbitration_id=fid, is_extended_id=False,
                                              data=data, dlc=dlc, check=False))
                    self.sent += 1
                due += self.burst / self.rate
                self.stop.wait(max(0.0, due - time.monotonic()))
        finally:
            self.bus.shutdown()


def one_run(run_dir: Path, seconds: float, fuzz_rate: float, seed: int) -> dict:
    channel = uuid.uuid4().hex
    cfg = with_overrides(Config(), loop={"max_rx_per_cycle": 64})
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rec = Recorder(run_dir, can_log="can.blf", period_s=1e-3,
                   flush_interval_s=cfg.recording.flush_interval_s)
    loop = HilLoop(cfg, bus, recorder=rec, duration_s=seconds,
                   realtime=RealtimeRequest(fifo_priority=0))
    loop.prepare()
    ecu = Ecu(channel)
    fz = Fuzzer(channel, seed, fuzz_rate) if fuzz_rate > 0 else None
    ecu.start()
    if fz:
        fz.start()
    try:
        res = loop.run()
    finally:
        ecu.stop.set()
        if fz:
            fz.stop.set()
        ecu.join(5)
        if fz:
            fz.join(5)
        bus.shutdown()
    meta = json.loads((run_dir / "meta.json").read_text())
    logged = list(can.LogReader(str(run_dir / "can.blf")))
    # the frames the plant received that the ECU did not send, in the order received
    fuzz_rx = [(m.arbitration_id, bytes(m.data)) for m in logged if m.is_rx
               and (m.arbitration_id, bytes(m.data)) not in ecu.frames]
    return {"res": res, "meta": meta, "fuzz_sent": fz.sent if fz else 0, "ecu_sent": ecu.sent,
            "logged": len(logged), "fuzz_rx": fuzz_rx, "fuzz_frames": fz.frames if fz else []}


@pytest.mark.slow
def test_deadlines_under_fuzz_on_the_virtual_bus(tmp_path):
    env = os.environ.get("BEVHIL_FUZZ_SEED", "").strip()
    seed = int(env, 0) if env else secrets.randbits(32)
    seconds = float(os.environ.get("BEVHIL_FUZZ_RT_SECONDS", "3"))
    print(f"\nrealtime fuzz: BEVHIL_FUZZ_SEED={seed}")
    quiet = one_run(tmp_path / "quiet", seconds, 0.0, seed)
    fuzz = one_run(tmp_path / "fuzz", seconds, FUZZ_RATE, seed)
    for name, r in (("quiet", quiet), ("fuzz", fuzz)):
        res = r["res"]
        print(f"{name}: cycles {res.cycles} overruns {res.overruns} skipped {res.skipped} "
              f"rx {res.rx_frames} tx {res.tx_frames} reasons "
              f"{ {k: v for k, v in res.command_reasons.items() if v} } logged {r['logged']}")
        assert res.nonfinite_steps == 0 and res.final_state != "FAULT"
        rec = r["meta"]["recording"]
        assert rec["dropped_frames"] == 0 and rec.get("dropped_rows", 0) == 0, rec
        assert r["logged"] == rec["frames_logged"] == res.rx_frames + res.tx_frames
    n = fuzz["res"].cycles + fuzz["res"].skipped
    assert fuzz["fuzz_sent"] > 0.5 * FUZZ_RATE * seconds  # the fuzzer did run
    # the fuzz frames arrive, none lost or reordered in between: those the plant received are
    # the first ones the fuzzer sent (the fuzzer starts before the loop and stops after it, so
    # its last frames go out when nothing reads the bus any more; how many depends on the load)
    got = fuzz["fuzz_rx"]
    print(f"fuzz frames: sent {fuzz['fuzz_sent']}, received {len(got)} (the first ones)")
    assert len(got) > 0.5 * FUZZ_RATE * seconds
    assert got == fuzz["fuzz_frames"][:len(got)]
    # Overrun counts are wall-clock figures: on a shared machine they swing by several
    # percent between two quiet runs, so the test records them and bench/bench_fuzz.py
    # compares them (docs/reliability.md); it asserts only what the fuzz must never do.
    print(f"overruns: quiet {quiet['res'].overruns}, fuzzed {fuzz['res'].overruns} "
          f"of {n} deadlines")
