"""What a fault costs the cycle (issue 17: at most 2 us of CPU p99 each). Prints numbers;
asserts nothing.

The node's compiled cycle (``PlantNode.cycle``: frame checks, monitor, plant step, tx
encoding) offline, without a bus or a scheduler, at 1 kHz cycle indices with a valid
MotorCommand every 10 cycles (bevhil's DBC). For each fault kind, blocks of ``--cycles``
cycles alternate: no fault (the baseline), then the fault active; ``--rounds`` rounds.
Per cycle: the thread CPU time of the call (CLOCK_THREAD_CPUTIME_ID, ``time.thread_time_ns``
around it: its own cost of about 0.1 us is in every figure alike). Per kind: the median
over rounds of p50 and p99, and their differences to the baseline blocks next to them.

Usage: ``.venv/bin/python bench/bench_faults.py [--cycles 5000] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import time

import can
import numpy as np

from bevhil.config import Config
from bevhil.node.codec import TableCodec
from bevhil.rt.loop import HilLoop

FAULTS = [
    ("stuck", dict(message="BatteryStatus", signal="SOC", value=50.0)),
    ("hold", dict(message="MotorStatus", signal="MotorSpeed")),
    ("offset", dict(message="VehicleStatus", signal="Grade", offset=1.0)),
    ("gain", dict(message="BatteryStatus", signal="PackVoltage", gain=0.9)),
    ("noise", dict(message="BatteryStatus", signal="PackVoltage", sigma=1.0)),
    ("ramp", dict(message="VehicleStatus", signal="Grade", rate=1.0)),
    ("raw", dict(message="BatteryStatus", signal="SOC", raw=1)),
    ("value", dict(message="PlantStatus", signal="PlantState", name="Fault")),
    ("drop", dict(message="BatteryStatus")),
    ("drop_every", dict(message="BatteryStatus", every=3)),
    ("stop", dict(message="BatteryStatus")),
    ("delay", dict(message="BatteryStatus", delay_ms=20.0)),
    ("duplicate", dict(message="BatteryStatus")),
    ("length", dict(message="BatteryStatus", length=5)),
    ("wrong_id", dict(message="BatteryStatus", id=0x7F0)),
    ("ignore", dict(message="MotorCommand")),
    ("contactor_open", {}),
    ("weak_string", dict(fraction=0.25)),
    ("motor_derate", dict(current_a=50.0)),
    ("converter_derate", dict(current_a=50.0)),
    ("stuck_brake", dict(force_n=100.0)),
    ("grade", dict(percent=3.0)),
]


class Driver:
    def __init__(self):
        cfg = Config()
        self.bus = can.Bus(interface="virtual", channel="bench-faults")
        self.loop = HilLoop(cfg, self.bus)
        self.loop.prepare()
        self.node = self.loop.node
        codec = TableCodec(self.loop.mapping, self.loop.period)
        self.cmd_id = self.loop.mapping.command.frame_id
        self.frames = [codec.encode("MotorCommand", {"torque_request": 30.0, "mode": "torque",
                                                     "enable": 1}, counter=c) for c in range(16)]
        self.k = 0

    def run(self, n: int) -> np.ndarray:
        node = self.node
        meta, data = node.rx_meta, node.rx_data
        out = np.empty(n)
        cycle = node.cycle
        tt = time.thread_time_ns
        period = self.loop.period
        for i in range(n):
            k = self.k
            nrx = 0
            if k % 10 == 0:
                f = self.frames[(k // 10) % 16]
                meta[0, 0] = 0
                meta[0, 1] = self.cmd_id
                meta[0, 2] = 0
                meta[0, 3] = len(f)
                data[0, :len(f)] = np.frombuffer(f, dtype=np.uint8)
                nrx = 1
            t0 = tt()
            cycle(nrx, k * period, k, 0, 0.0, False)
            out[i] = (tt() - t0) * 1e-3
            self.k += 1
            if node.take_events():
                self.loop.faults.service()
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    d = Driver()
    d.run(3000)  # warm: the plant rolling, caches and branch predictors
    eng = d.loop.faults
    print(f"cycle CPU (us), {args.rounds} rounds x {args.cycles} cycles per block; "
          f"median over rounds")
    print(f"{'fault':18s} {'p50':>7s} {'p99':>7s} {'base p50':>9s} {'base p99':>9s} "
          f"{'d p50':>7s} {'d p99':>7s}")
    worst = 0.0
    for kind, params in FAULTS:
        p50, p99, b50, b99 = [], [], [], []
        for _ in range(args.rounds):
            base = d.run(args.cycles)
            h = eng.apply({"kind": kind, **params})
            d.run(2)  # started (its first cycle's event handled)
            x = d.run(args.cycles)
            eng.clear(h.id)
            d.run(20)
            b50.append(np.percentile(base, 50))
            b99.append(np.percentile(base, 99))
            p50.append(np.percentile(x, 50))
            p99.append(np.percentile(x, 99))
        m = [float(np.median(v)) for v in (p50, p99, b50, b99)]
        worst = max(worst, m[1] - m[3])
        print(f"{kind:18s} {m[0]:7.2f} {m[1]:7.2f} {m[2]:9.2f} {m[3]:9.2f} "
              f"{m[0] - m[2]:+7.2f} {m[1] - m[3]:+7.2f}")
    print(f"largest p99 increase: {worst:+.2f} us (target <= 2 us each)")
    d.bus.shutdown()


if __name__ == "__main__":
    main()
