"""HIL loop timing on the virtual bus against cyclictest (prints numbers; asserts nothing).

In one run, one after the other, with the same period and scheduling:

1. ``cyclictest -m -i <period us> -l <cycles> -q -h 2000 [-p PRIO] [-a CPU]``: the
   machine's own wake-up latency (the baseline);
2. the quiet loop: ``HilLoop`` at ``--rate`` on python-can's virtual bus for ``--seconds``,
   a scripted ECU thread sending MotorCommand every 10 ms: wake lateness p50/p99/p99.9/max,
   compute p99, deadline misses (overruns) %, the p99 ratio loop / cyclictest, and
   command-to-response (a command's AliveCounter appearing in CommandCounterEcho of
   MotorStatus, measured on the ECU side) against the bound 2 periods + MotorStatus period;
3. the same with a flood of ``--flood`` frames/s of unrelated ids (0x400..0x4FF) from
   another thread on the same bus: deadline misses against the quiet run.

Two ways to put the ECU and the flood on the bus (``--bus``):

``udp`` (the default where it can run: root, ``ip``): the ECU and the flood are separate
    processes, as they are on a bench, on python-can's ``udp_multicast`` bus (IPv4 group
    239.74.163.2) inside a private network namespace this script creates with only ``lo``
    (nothing leaves the machine) and deletes at the end; everything, cyclictest included,
    runs in it. The plant's process then has only the loop thread and the recorder's
    writer process shares nothing with it. udp_multicast has no kernel ID filter, so every
    flood frame is received and dropped in Python: a harder flood than socketcan's.
``virtual``: python-can's in-process bus; the ECU and the flood are threads of the plant's
    process and share its GIL (they run SCHED_FIFO 10 below the loop so that a preempted
    holder cannot stall it for a time slice).

Usage: ``.venv/bin/python bench/bench_loop.py [--seconds 60] [--fifo 80] [--cpu 1]
[--bus udp|virtual]`` (``--fifo 0`` for normal scheduling). Numbers go into
docs/performance.md by hand.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
from ecu_side import motor_commands, signal_reader

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest, set_thread_fifo
from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import TC, read_timing


def pct(a, qs=(50, 99, 99.9)):
    return [float(np.percentile(a, q)) for q in qs] if len(a) else [math.nan] * len(qs)


def cyclictest(seconds: float, period_us: int, prio: int, cpu: int | None) -> dict:
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"error": "cyclictest not installed (Debian package rt-tests)"}
    loops = int(seconds * 1e6 / period_us)
    cmd = [exe, "-m", "-i", str(period_us), "-l", str(loops), "-q", "-h", "2000"]
    if prio > 0:
        cmd += ["-p", str(prio)]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds * 3 + 60)
    hist = np.zeros(2000, dtype=np.int64)
    over = 0
    mx = None
    for line in r.stdout.splitlines():
        m = re.match(r"^(\d{6}) (\d+)", line)
        if m:
            us = int(m.group(1))
            if us < hist.size:
                hist[us] = int(m.group(2))
        elif line.startswith("# Histogram Overflows:"):
            over = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            mx = int(line.split(":")[1].split()[0])
    total = hist.sum() + over
    if total == 0:
        return {"error": f"no histogram from {' '.join(cmd)}: {r.stderr.strip()[:200]}"}
    cum = np.cumsum(hist)

    def q(p):
        idx = np.searchsorted(cum, p / 100 * total)
        return float(idx) if idx < hist.size else math.inf

    late_us = int(0.9 * period_us)  # a wake this late leaves < 10 % of the period
    return {"cmd": " ".join(cmd), "n": int(total), "p50": q(50), "p99": q(99),
            "p999": q(99.9), "max": float(mx) if mx is not None else math.nan,
            "overflows": over, "late_us": late_us,
            "n_late": int(hist[late_us:].sum() + over)}


def _gil_sharer_priority(prio: int) -> None:
    """The ECU and flood threads stand for devices outside the plant's process, but share
    its GIL here (python-can's virtual bus is in-process). With the loop under SCHED_FIFO
    they run under SCHED_FIFO 10 below it: a normal thread preempted by another task while
    holding the GIL would stall the loop for a scheduler time slice, a stall no external
    ECU can cause."""
    if prio > 10:
        set_thread_fifo(threading.get_native_id(), prio - 10, threading.current_thread().name)


UDP_GROUP = "239.74.163.2"
UDP_PORT = 43113


def open_bench_bus(kind: str, channel: str) -> can.BusABC:
    if kind == "udp":
        return can.Bus(interface="udp_multicast", channel=UDP_GROUP, port=UDP_PORT,
                       hop_limit=1, receive_own_messages=False)
    return can.Bus(interface="virtual", channel=channel)


class Ecu(threading.Thread):
    """MotorCommand every 10 ms (frames of bench/ecu_side.py: the same for every tree under
    test); the time from a command to its AliveCounter in MotorStatus' CommandCounterEcho."""

    def __init__(self, channel, torque=20.0, prio=0, kind="virtual"):
        super().__init__(name="ecu", daemon=True)
        self.prio = prio
        self.bus = open_bench_bus(kind, channel)
        self.cmd_id, self.cmds = motor_commands(torque)
        self.torque = torque
        self.stop = threading.Event()
        self.sent_at = {}  # counter -> time of the latest send
        self.latencies = []
        self.last_echo = None

    def run(self):
        _gil_sharer_priority(self.prio)
        counter = 0
        due = time.monotonic()
        status_id, echo_of = signal_reader("MotorStatus", "CommandCounterEcho")
        while not self.stop.is_set():
            self.bus.send(can.Message(arbitration_id=self.cmd_id, data=self.cmds[counter],
                                      is_extended_id=False))
            self.sent_at[counter] = time.monotonic()
            counter = (counter + 1) % 16
            due += 0.01
            while (left := due - time.monotonic()) > 0:
                msg = self.bus.recv(left)
                if msg is None or msg.arbitration_id != status_id:
                    continue
                echo = echo_of(msg.data)
                if echo != self.last_echo and echo in self.sent_at:
                    self.latencies.append(time.monotonic() - self.sent_at.pop(echo))
                self.last_echo = echo
        self.bus.shutdown()


class Flood(threading.Thread):
    def __init__(self, channel, rate, prio=0, kind="virtual"):
        super().__init__(name="flood", daemon=True)
        self.prio = prio
        self.bus = open_bench_bus(kind, channel)
        self.rate = rate
        self.stop = threading.Event()
        self.sent = 0

    def run(self):
        _gil_sharer_priority(self.prio)
        per_ms = self.rate / 1000.0
        due = time.monotonic()
        acc = 0.0
        i = 0
        while not self.stop.is_set():
            acc += per_ms
            while acc >= 1.0:
                self.bus.send(can.Message(arbitration_id=0x400 + (i & 0xFF), data=bytes(8),
                                          is_extended_id=False))
                i += 1
                acc -= 1.0
            self.sent = i
            due += 0.001
            left = due - time.monotonic()
            if left > 0:
                time.sleep(left)
        self.bus.shutdown()


class Peer:
    """The ECU or the flood as a separate process (``--role``), for the udp bus."""

    def __init__(self, role, seconds, prio, flood_rate, out):
        cmd = [sys.executable, __file__, "--role", role, "--seconds", str(seconds + 10),
               "--fifo", str(prio), "--flood", str(flood_rate), "--out", str(out)]
        self.out = Path(out)
        self.proc = subprocess.Popen(cmd)

    def finish(self) -> dict:
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(30)
        return json.loads(self.out.read_text())


def run_peer(role, seconds, prio, flood_rate, out) -> None:
    """``--role ecu|flood``: run until SIGINT (or ``seconds``), write results to ``out``."""
    th = (Ecu("", prio=0, kind="udp") if role == "ecu"
          else Flood("", flood_rate, prio=0, kind="udp"))
    if role == "ecu" and prio > 10:  # an external ECU keeps its period: real-time too
        set_thread_fifo(threading.get_native_id(), prio - 10, "bench ECU process")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    th.start()
    stop.wait(seconds)
    th.stop.set()
    th.join(5)
    res = ({"latencies": th.latencies} if role == "ecu" else {"sent": th.sent})
    Path(out).write_text(json.dumps(res))


def steal_s() -> float:
    """CPU time the hypervisor took from this VM so far (all CPUs, /proc/stat), s."""
    with open("/proc/stat") as fh:
        f = fh.readline().split()
    return int(f[8]) / os.sysconf("SC_CLK_TCK") if len(f) > 8 else math.nan


def run_loop(seconds, rate, prio, cpu, flood_rate, workdir, kind="virtual"):
    channel = f"bench-{uuid.uuid4().hex}"
    cfg = with_overrides(Config(), loop={"rate_hz": rate, "command_timeout_s": 1.0})
    bus = open_bench_bus(kind, channel)
    run_dir = Path(workdir) / ("flood" if flood_rate else "quiet")
    if kind == "udp":
        ecu = Peer("ecu", seconds, prio, 0, Path(workdir) / "ecu.json")
        flood = (Peer("flood", seconds, 0, flood_rate, Path(workdir) / "flood.json")
                 if flood_rate else None)
        time.sleep(2.0)  # both have imported and joined the group
    else:
        ecu = Ecu(channel, prio=prio)
        flood = Flood(channel, flood_rate, prio=prio) if flood_rate else None
    rec = Recorder(run_dir, can_log="can.blf", period_s=1.0 / rate)
    loop = HilLoop(cfg, bus, recorder=rec, duration_s=seconds,
                   realtime=RealtimeRequest(fifo_priority=prio,
                                            cpus=(cpu,) if cpu is not None else (),
                                            freeze_gc=True))
    loop.prepare()
    if kind != "udp":
        ecu.start()
        if flood:
            flood.start()
    steal0 = steal_s()
    try:
        res = loop.run()
    finally:
        if kind == "udp":
            e = ecu.finish()
            lat = e["latencies"]
            sent = flood.finish()["sent"] if flood else 0
        else:
            ecu.stop.set()
            if flood:
                flood.stop.set()
            ecu.join(5)
            if flood:
                flood.join(5)
            lat = ecu.latencies
            sent = flood.sent if flood else 0
        bus.shutdown()
    _, d = read_timing(run_dir / "timing.bin")
    late = d[:, TC["late_s"]] * 1e6
    comp = d[:, TC["compute_s"]] * 1e6
    deadlines = res.last_cycle + 1
    return {"res": res, "late": late, "comp": comp, "deadlines": deadlines,
            "miss_pct": 100.0 * res.overruns / max(1, deadlines),
            "lat_cmd": np.array(lat) * 1e3, "rx": res.rx_frames,
            "flood_sent": sent, "rt": res.realtime, "steal_s": steal_s() - steal0}


def in_private_netns(argv: list[str]) -> int:
    """Re-run this script with ``argv`` in a new network namespace that has only ``lo``
    (multicast on, 224.0.0.0/4 routed to it); the namespace is deleted afterwards."""
    ns = f"bevhil-bench-{os.getpid()}"
    steps = [["ip", "netns", "add", ns],
             ["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up"],
             ["ip", "netns", "exec", ns, "ip", "link", "set", "lo", "multicast", "on"],
             ["ip", "netns", "exec", ns, "ip", "route", "add", "224.0.0.0/4", "dev", "lo"]]
    try:
        for st in steps:
            subprocess.run(st, check=True, capture_output=True, text=True)
        return subprocess.call(["ip", "netns", "exec", ns, sys.executable, __file__, *argv])
    finally:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def udp_possible() -> bool:
    return os.geteuid() == 0 and shutil.which("ip") is not None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--fifo", type=int, default=80, help="SCHED_FIFO priority (0: normal)")
    ap.add_argument("--cpu", type=int, default=None)
    ap.add_argument("--flood", type=float, default=5000.0, help="frames/s of unrelated ids")
    ap.add_argument("--bus", choices=("udp", "virtual"), default=None,
                    help="udp (separate ECU and flood processes; default where possible) "
                         "or virtual (threads)")
    ap.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--role", choices=("ecu", "flood"), help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role:
        run_peer(args.role, args.seconds, args.fifo, args.flood, args.out)
        return
    kind = args.bus or ("udp" if udp_possible() else "virtual")
    if kind == "udp" and not args.inner:
        argv = list(sys.argv[1:])
        raise SystemExit(in_private_netns([*argv, "--bus", "udp", "--inner"]))
    period_us = int(round(1e6 / args.rate))
    print(f"machine: {os.uname().release}, {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.2f}; {args.seconds:g} s per run at {args.rate:g} Hz, "
          f"SCHED_FIFO {args.fifo or 'off'}, CPU {args.cpu if args.cpu is not None else 'any'}"
          f"; bus {kind} ("
          + ("ECU and flood in their own processes, private netns" if kind == "udp"
             else "ECU and flood threads in the plant process") + ")")
    st0 = steal_s()
    ct = cyclictest(args.seconds, period_us, args.fifo, args.cpu)
    ct["steal_s"] = steal_s() - st0
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as tmp:
        quiet = run_loop(args.seconds, args.rate, args.fifo, args.cpu, 0, tmp, kind)
        flood = run_loop(args.seconds, args.rate, args.fifo, args.cpu, args.flood, tmp, kind)
    print(f"scheduling obtained: {quiet['rt']['scheduler']} prio {quiet['rt']['fifo_priority']}"
          f"; errors: {quiet['rt']['errors'] or 'none'}")
    print()
    print(f"{'wake lateness, us':<28}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>10}")
    if "error" in ct:
        print(f"{'cyclictest':<28} {ct['error']}")
    else:
        print(f"{'cyclictest':<28}{ct['p50']:9.1f}{ct['p99']:9.1f}{ct['p999']:9.1f}"
              f"{ct['max']:10.1f}   ({ct['n']} samples; {ct['cmd']})")
    for name, r in (("bevhil loop (quiet)", quiet), ("bevhil loop (flood)", flood)):
        p50, p99, p999 = pct(r["late"])
        print(f"{name:<28}{p50:9.1f}{p99:9.1f}{p999:9.1f}{r['late'].max():10.1f}")
    q99 = pct(quiet["late"])[1]
    if "error" not in ct and ct["p99"] > 0:
        print(f"ratio of p99s loop/cyclictest: {q99 / ct['p99']:.2f} "
              f"(goal <= 2; cyclictest p99 {ct['p99']:.0f} us)")
    print()
    for name, r in (("quiet", quiet), ("flood", flood)):
        res = r["res"]
        c50, c99, c999 = pct(r["comp"])
        print(f"{name}: compute p50 {c50:.1f} us, p99 {c99:.1f} us, p99.9 {c999:.1f} us, "
              f"max {r['comp'].max():.1f} us (goal p99 <= 150); deadline misses "
              f"{res.overruns} of {r['deadlines']} = {r['miss_pct']:.4f} % (goal <= 0.01 %), "
              f"skipped {res.skipped}; rx {r['rx']}; the host stole {r['steal_s']:.2f} s "
              f"of CPU meanwhile"
              + (f" (flood sent {r['flood_sent']})" if r["flood_sent"] else ""))
    if "error" not in ct:
        print(f"the machine's own floor: cyclictest woke >= {ct['late_us']} us late "
              f"{ct['n_late']} times in {ct['n']} = {100.0 * ct['n_late'] / ct['n']:.4f} % "
              f"(a cycle that wakes that late misses its deadline whatever it does); "
              f"the host stole {ct['steal_s']:.2f} s of CPU during cyclictest")
    print(f"extra deadline misses under the flood: "
          f"{flood['res'].overruns - quiet['res'].overruns:+d} "
          f"({flood['miss_pct']:.4f} % vs {quiet['miss_pct']:.4f} %)")
    print()
    bound = 2 * 1e3 / args.rate + 10.0
    for name, r in (("quiet", quiet), ("flood", flood)):
        lat = r["lat_cmd"]
        if lat.size:
            p50, p99 = pct(lat, (50, 99))
            print(f"command-to-response ({name}): p50 {p50:.2f} ms, p99 {p99:.2f} ms, "
                  f"max {lat.max():.2f} ms over {lat.size} commands; bound {bound:.1f} ms "
                  f"(2 periods + MotorStatus 10 ms): p99 {'within' if p99 <= bound else 'OVER'}")


if __name__ == "__main__":
    main()
