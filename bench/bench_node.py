"""The plant node: cycle CPU, deadline misses and status timing on both I/O paths (prints
numbers; asserts nothing).

In one run, one phase after the other, with the same scheduling (``--fifo``, ``--cpu``):

1. ``cyclictest -m -i 1000 -l N -q -h 2000`` (bench_loop.py's helper): the machine's own
   late-wake floor: wakes later than 90 % of the period, as a percentage of wakes;
2. the **raw fast path** at 1 kHz (``bevhil.rt.rawio``) on one end of an ``AF_UNIX``
   ``SOCK_SEQPACKET`` pair carrying ``struct can_frame`` records (this kernel has no
   ``AF_CAN``; same calls and sizes). A peer process on the other end plays the ECU:
   MotorCommand every 10 ms, and it reads every status with ``recvmsg`` and
   ``SO_TIMESTAMPNS``. Three phases: bevhil's DBC quiet; the same under a flood of
   ``--flood`` frames/s of other ids (0x400..0x4FF) from the peer through the same pair (on
   AF_CAN the kernel's id filters would drop them before the loop sees them; the pair has no
   filters, so the loop receives and counts every one); a generated 20-message, two-bus
   mapping (bench/node_two_bus.py: bevhil's five statuses on bus ``main``, 15 BMS messages
   on bus ``bms``, two socket pairs);
3. the **python-can path** at 1 kHz on python-can's ``virtual`` bus, the ECU a thread of
   this process (SCHED_FIFO ``--fifo`` - 10), quiet and under the same flood (a thread),
   both ways: behind the bridge (``loop.python_can_path = "bridge"``, the default: the
   compiled loop, frames moved by bevhil.canio.bridge's threads, whose CPU per frame is
   printed beside) and inline (the cycle in Python);
   then the same two phases on the code of ``--old-rev`` (default 05140e8, the loop before
   the plant node, extracted with ``git archive``; a child process with ``PYTHONPATH`` on
   it; that code has no per-cycle CPU hook, so only its wall compute time; ``--skip-old``);
4. hilspy's Rust periodic sender (``Channel.every``, PyPI ``hilspy``) sending BatteryStatus
   every 10 ms over UDP on 127.0.0.1 from its own process (SCHED_FIFO ``--fifo``,
   inherited by its sender thread), received here with ``SO_TIMESTAMPNS``: the period
   std to compare bevhil's 10 ms statuses with; skipped, with the reason, when hilspy
   cannot be imported;
5. cyclictest at 10 kHz (``-i 100``) and the raw path at 10 kHz (``loop.rate_hz`` 10000,
   ``loop.spin_s`` ``--spin-10k``, default 50 us): quiet, flood, two-bus;
6. ``bevhil demo`` once (30 s, python-can virtual bus, normal scheduling, as ``make demo``):
   its overruns from meta.json and its BatteryStatus count and period std from report.json,
   then the same with the ``--old-rev`` code (``--skip-demo``);
7. instructions per cycle under valgrind's callgrind (``--skip-callgrind``): the driver
   bench/node_callgrind_driver.py builds a ``HilLoop`` on an in-memory bus under a manual
   clock and runs ``--callgrind-cycles`` cycles with a MotorCommand every 10 cycles, once
   with this tree's code (a copy of src/, so that edits meanwhile cannot change it) and once
   with the code of ``--old-rev``, each
   also with 0 and 2N cycles: instructions per cycle = (I(N) - I(0)) / N, and the marginal
   (I(2N) - I(N)) / N, which also leaves out ``run()``'s one-off set-up. Both snapshots are
   compiled for ``NUMBA_CPU_NAME=generic`` (valgrind's CPU has no AVX-512, and numba's
   cache is keyed by CPU name and features) and warmed outside valgrind first;
   ``PYTHONHASHSEED=0``, ``OPENBLAS_NUM_THREADS=1`` (callgrind counts every thread). The
   same driver with ``--raw`` (this tree only: the old code has no raw path) counts the
   raw path's instructions per cycle, on the wall clock under the catch-up policy.

Per phase: **cycle CPU** (the loop thread's CPU time per cycle, CLOCK_THREAD_CPUTIME_ID,
from the wake-up to the end of the cycle's work: ``HilLoop.cycle_cpu``) p50/p99/p99.9/max,
the wall-clock compute time of timing.bin beside it, wake lateness p99, overruns against
cyclictest's floor of the same rate, the host's steal time (/proc/stat) during the phase;
on the raw path also the shell thread's CPU time per drained 10 ms ring set (not the loop's);
per status message at the peer: received / expected, period mean/std/min/max, the std
after the first second, and a robust std (1.4826 x the median absolute deviation: the
typical jitter, without the machine's rare multi-millisecond stalls).

Usage: ``.venv/bin/python bench/bench_node.py [--seconds 20] [--fifo 80] [--cpu 1]
[--flood 5000] [--spin-1k S] [--spin-10k S] [--spin-pycan S] [--skip-callgrind] [--skip-demo] [--skip-10k]
[--skip-old] [--ab-warm N]`` (``--fifo 0`` for normal scheduling;
the default is 80 as root, else 0). Numbers go into docs/performance.md by hand.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from bench_loop import Flood, _gil_sharer_priority, cyclictest, pct, steal_s
from ecu_side import motor_commands
from node_two_bus import write_two_bus_mapping

from bevhil.canio.dbcpath import resolve_dbc_path
from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import TC, read_timing

SO_TIMESTAMPNS = 35
SCM_TIMESTAMPNS = 35
FLOOD_BASE = 0x400
TORQUE_NM = 20.0
TARGETS_US = {"raw": 20.0, "raw flood": 30.0, "raw two-bus": 40.0, "python-can": 100.0}


def bevhil_dbc() -> Path:
    return resolve_dbc_path(Config().bus.dbc)


def command_frames(dbc) -> tuple[int, list[bytes]]:
    """MotorCommand (20 N*m, torque mode, enabled) for AliveCounter 0..15, checksummed
    (bench/ecu_side.py: cantools and crccheck, the same for every tree under test)."""
    return motor_commands(TORQUE_NM, dbc)


# ---------------------------------------------------------------- the raw path's peer


def run_raw_peer(spec: dict) -> None:
    """``--role raw-peer``: the ECU on the other end of the socket pairs, until SIGINT.

    Sends MotorCommand every 10 ms on pair 0 and ``flood`` frames/s of ids 0x400..0x4FF
    (in 1 ms ticks); drains every pair each tick with recvmsg and keeps the kernel's
    SO_TIMESTAMPNS stamp of each record (AF_UNIX stamps a record when the sender queues it,
    so these are the plant's send instants, not this process's wake-ups). Writes
    {"rx": {"bus:id": [stamps]}, "commands": n, "flood": n} to ``out``."""
    from bevhil.rt import rawio

    socks = [socket.socket(fileno=fd) for fd in spec["fds"]]
    for s in socks:
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    cmd_id, cmds = command_frames(spec["dbc"])
    cmd_recs = [rawio.pack_frame(cmd_id, d) for d in cmds]
    flood_recs = [rawio.pack_frame(FLOOD_BASE + i, bytes(8)) for i in range(256)]
    if spec["prio"] > 0:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(spec["prio"]))
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    rx: dict[str, list[float]] = {}
    unpack_ts = struct.Struct("=qq").unpack_from
    cmsg_space = socket.CMSG_SPACE(16)
    main = socks[0]

    def drain():
        for b, s in enumerate(socks):
            while True:
                try:
                    rec, anc, _, _ = s.recvmsg(72, cmsg_space)
                except BlockingIOError:
                    break
                fid = int.from_bytes(rec[0:4], "little") & 0x1FFFFFFF
                ts = math.nan
                for lvl, typ, data in anc:
                    if lvl == socket.SOL_SOCKET and typ == SCM_TIMESTAMPNS:
                        sec, ns = unpack_ts(data)
                        ts = sec + ns * 1e-9
                rx.setdefault(f"{b}:{fid}", []).append(ts)

    per_ms = spec["flood"] / 1000.0
    acc = 0.0
    n_cmd = n_flood = 0
    t = time.monotonic()
    next_cmd = t
    print("ready", flush=True)
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_cmd:
            try:
                main.send(cmd_recs[n_cmd % 16])
                n_cmd += 1
            except BlockingIOError:
                pass
            next_cmd += 0.01
        acc += per_ms
        while acc >= 1.0:
            try:
                main.send(flood_recs[n_flood & 0xFF])
                n_flood += 1
            except BlockingIOError:
                pass
            acc -= 1.0
        drain()
        t += 0.001
        left = t - time.monotonic()
        if left > 0:
            time.sleep(left)
        elif left < -0.05:  # far behind (a stall): do not burst to catch up
            t = time.monotonic()
    end = time.monotonic() + 0.2
    while time.monotonic() < end:
        drain()
        time.sleep(0.002)
    Path(spec["out"]).write_text(json.dumps({"rx": rx, "commands": n_cmd, "flood": n_flood}))


class RawPeer:
    def __init__(self, socks, flood: float, prio: int, out: Path, dbc: Path):
        spec = {"fds": [s.fileno() for s in socks], "flood": flood, "prio": prio,
                "out": str(out), "dbc": str(dbc)}
        self.out = out
        self.proc = subprocess.Popen([sys.executable, __file__, "--role", "raw-peer",
                                      "--spec", json.dumps(spec)],
                                     pass_fds=spec["fds"], stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            raise RuntimeError(f"raw peer did not start (said {line!r})")

    def finish(self) -> dict:
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(30)
        return json.loads(self.out.read_text())


# ---------------------------------------------------------------- the python-can ECU


class PyEcu(threading.Thread):
    """The ECU as a thread on python-can's virtual bus: MotorCommand every 10 ms; keeps the
    timestamp of every frame received (the virtual bus stamps a frame with time.time() when
    it is sent: the plant's send instants, as the AF_UNIX stamps on the raw path)."""

    def __init__(self, channel: str, prio: int):
        super().__init__(name="ecu", daemon=True)
        self.prio = prio
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.cmd_id, self.cmds = command_frames(bevhil_dbc())
        self.stop = threading.Event()
        self.rx: dict[str, list[float]] = {}
        self.sent = 0

    def run(self):
        _gil_sharer_priority(self.prio)
        due = time.monotonic()
        rx = self.rx
        while not self.stop.is_set():
            self.bus.send(can.Message(arbitration_id=self.cmd_id, data=self.cmds[self.sent % 16],
                                      is_extended_id=False))
            self.sent += 1
            due += 0.01
            while (left := due - time.monotonic()) > 0:
                msg = self.bus.recv(left)
                if msg is not None and msg.arbitration_id < FLOOD_BASE:
                    rx.setdefault(f"0:{msg.arbitration_id}", []).append(msg.timestamp)
        end = time.monotonic() + 0.2
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is not None and msg.arbitration_id < FLOOD_BASE:
                rx.setdefault(f"0:{msg.arbitration_id}", []).append(msg.timestamp)
        self.bus.shutdown()


# ---------------------------------------------------------------- phases


def _realtime(prio: int, cpu: int | None) -> RealtimeRequest:
    return RealtimeRequest(fifo_priority=prio, cpus=(cpu,) if cpu is not None else (),
                           freeze_gc=True)


def _status_table(loop: HilLoop, rx: dict, deadlines: int) -> list[dict]:
    """Per tx message: received at the peer vs expected from the schedule, period stats.

    Code before the plant node has no ``loop.tables``: its statuses (bus 0) are taken from
    the DBC's cycle times, the phase unknown (expected = deadlines / period, rounded)."""
    rows = []
    if hasattr(loop, "tables"):
        from bevhil.node.tables import M_BUS

        t = loop.tables
        sched = [(name, fid, every, phase, int(t.msg[t.index(name), M_BUS]), t.bus_names)
                 for name, fid, every, phase in t.schedule()]
    else:
        import cantools

        db = cantools.database.load_file(str(bevhil_dbc()))
        sched = [(m.name, m.frame_id, round(m.cycle_time * 1e-3 * loop.rate_hz), None, 0,
                  ("main",)) for m in db.messages if m.senders == ["PLANT"] and m.cycle_time]
    for name, fid, every, phase, bus, bus_names in sched:
        expected = (round(deadlines / every) if phase is None else
                    max(0, (deadlines - phase + every - 1) // every))
        stamps = np.array([s for s in rx.get(f"{bus}:{fid}", []) if math.isfinite(s)])
        d = np.diff(stamps) * 1e3 if stamps.size > 1 else np.zeros(0)
        steady = np.diff(stamps[stamps >= stamps[0] + 1.0]) * 1e3 if stamps.size > 1 else d
        mad = (1.4826 * float(np.median(np.abs(d - np.median(d)))) if d.size else math.nan)
        rows.append({"std_steady": float(steady.std()) if steady.size else math.nan, "mad": mad,
                     "name": name, "bus": bus_names[bus], "every_ms": every * 1e3 / loop.rate_hz,
                     "got": len(rx.get(f"{bus}:{fid}", [])), "expected": expected,
                     "mean": float(d.mean()) if d.size else math.nan,
                     "std": float(d.std()) if d.size else math.nan,
                     "min": float(d.min()) if d.size else math.nan,
                     "max": float(d.max()) if d.size else math.nan})
    return rows


def _finish_phase(tag, loop, res, run_dir, steal, rx, extra) -> dict:
    _, d = read_timing(run_dir / "timing.bin")
    deadlines = res.last_cycle + 1
    cpu = np.array(loop.cycle_cpu or [], dtype=float) * 1e6
    nrx = d[:, TC["rx"]][:cpu.size]
    fit = (np.polyfit(nrx, cpu[:nrx.size], 1) if nrx.size > 10 and np.ptp(nrx) > 0
           else [math.nan, math.nan])
    out = {"tag": tag, "rate": loop.rate_hz, "res": res, "cpu": cpu,
           "per_rx_us": float(fit[0]), "first_late_ms": float(d[0, TC["late_s"]] * 1e3),
           "first_gap": int(d[1, TC["cycle"]] - d[0, TC["cycle"]]) if len(d) > 1 else 0,
           "comp": d[:, TC["compute_s"]] * 1e6, "late": d[:, TC["late_s"]] * 1e6,
           "deadlines": deadlines, "miss_pct": 100.0 * res.overruns / max(1, deadlines),
           "steal_s": steal, "status": _status_table(loop, rx, deadlines),
           "rt": res.realtime}
    out.update(extra)
    return out


def run_raw(tag, rate, seconds, prio, cpu, flood, two_bus, workdir: Path, spin_s,
            warm=True) -> dict:
    """One raw-path phase (see the module docstring)."""
    from bevhil.node.mapping import load_mapping
    from bevhil.rt import rawio

    cfg = with_overrides(Config(), loop={"rate_hz": rate, "spin_s": spin_s})
    run_dir = workdir / tag.replace(" ", "-")
    pairs = [socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)]
    mapping = None
    buses = None
    dbc = bevhil_dbc()
    if two_bus:
        mp, dbc = write_two_bus_mapping(workdir / "two-bus", bms_channel="pair1")
        mapping = load_mapping(mp)
        pairs.append(socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET))
        buses = {"bms": rawio.RawSocket.from_socket(pairs[1][0], "pair1")}
    bus = rawio.RawSocket.from_socket(pairs[0][0], "pair0")
    rec = Recorder(run_dir, can_log="can.blf", period_s=1.0 / rate)
    loop = HilLoop(cfg, bus, mapping=mapping, buses=buses, recorder=rec, duration_s=seconds,
                   realtime=_realtime(prio, cpu))
    if not loop.raw:
        raise RuntimeError("expected HilLoop on the raw fast path")
    loop.cycle_cpu = []
    loop.shell_cpu = []  # the shell thread's CPU time per drained ring set (s)
    loop.raw_warm = warm and spin_s > 0.0  # the dry plant step in the spin window
    loop.prepare()  # compile / load the kernels before the peer starts sending
    peer = RawPeer([p[1] for p in pairs], flood, max(0, prio - 10) if prio > 10 else 0,
                   workdir / f"{tag.replace(' ', '-')}-peer.json", dbc)
    for p in pairs:
        p[1].close()
    st0 = steal_s()
    try:
        res = loop.run()
    finally:
        steal = steal_s() - st0
        peer_res = peer.finish()
        for p in pairs:
            p[0].close()
    return _finish_phase(tag, loop, res, run_dir, steal, peer_res["rx"],
                         {"shell_cpu": np.array(loop.shell_cpu) * 1e6,
                          "chunk": loop.raw_chunk, "flood_sent": peer_res["flood"],
                          "commands": peer_res["commands"], "spin_s": spin_s})


def ab_warm(n: int, seconds: float, prio: int, cpu, spin) -> None:
    """The pre-deadline warm-up, A/B: *n* pairs of raw 1 kHz phases, on then off, so both
    see the same machine; prints each phase's cycle CPU p50/p99 and the medians."""
    spin = Config().loop.spin_s if spin is None else spin
    p99 = {True: [], False: []}
    with tempfile.TemporaryDirectory(prefix="bench-node-ab-") as tmp:
        for r in range(n):
            for warm in (True, False):
                p = run_raw(f"ab {r} {'on' if warm else 'off'}", 1000.0, seconds, prio, cpu,
                            0.0, False, Path(tmp), spin, warm)
                c50, c99 = pct(p["cpu"], (50, 99))
                p99[warm].append(c99)
                print(f"pair {r}: warm-up {'on ' if warm else 'off'}: cycle CPU p50 {c50:.1f} "
                      f"us, p99 {c99:.1f} us", flush=True)
    for warm in (True, False):
        print(f"warm-up {'on ' if warm else 'off'}: p99 median {np.median(p99[warm]):.1f} us "
              f"({', '.join(f'{x:.1f}' for x in p99[warm])})")


def run_pycan(tag, rate, seconds, prio, cpu, flood, workdir: Path, spin_s=None,
              warm=False, path=None) -> dict:
    """One python-can phase: *path* ``"bridge"`` (the compiled loop behind
    bevhil.canio.bridge) or ``"inline"`` (the cycle in Python); None: the code's default
    (code before the bridge has no such setting)."""
    loop_cfg = {"rate_hz": rate}
    if spin_s is not None:
        loop_cfg["spin_s"] = spin_s
    if path is not None:
        loop_cfg["python_can_path"] = path
    cfg = with_overrides(Config(), loop=loop_cfg)
    channel = f"bench-node-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    run_dir = workdir / tag.replace(" ", "-")
    ecu = PyEcu(channel, prio)
    fl = Flood(channel, flood, prio=prio) if flood else None
    rec = Recorder(run_dir, can_log="can.blf", period_s=1.0 / rate)
    loop = HilLoop(cfg, bus, recorder=rec, duration_s=seconds,
                   realtime=_realtime(prio, cpu))
    if warm:
        loop.sched.warm = loop.node.warm_caches  # a dry plant step in the spin window
    loop.cycle_cpu = []
    if getattr(loop, "bridges", None):
        loop.shell_cpu = []
    loop.prepare()
    ecu.start()
    if fl:
        fl.start()
    st0 = steal_s()
    try:
        res = loop.run()
    finally:
        steal = steal_s() - st0
        ecu.stop.set()
        if fl:
            fl.stop.set()
        ecu.join(5)
        if fl:
            fl.join(5)
        bus.shutdown()
    extra = {"flood_sent": fl.sent if fl else 0, "commands": ecu.sent,
             "spin_s": cfg.loop.spin_s}
    bridge = getattr(res, "bridge", None)
    if bridge:
        b = bridge["main"]
        extra["bridge"] = b
        extra["shell_cpu"] = np.array(loop.shell_cpu or []) * 1e6
        extra["chunk"] = loop.raw_chunk
    return _finish_phase(tag, loop, res, run_dir, steal, ecu.rx, extra)


def run_pycan_child(spec: dict) -> None:
    """``--role pycan``: :func:`run_pycan` in this process (``PYTHONPATH`` picks the code),
    the phase's figures as JSON to ``spec["out"]``."""
    import bevhil

    p = run_pycan(spec["tag"], spec["rate"], spec["seconds"], spec["prio"], spec["cpu"],
                  spec["flood"], Path(spec["workdir"]))
    res = p.pop("res")
    keys = ("cycles", "overruns", "skipped", "rx_frames", "rx_other", "tx_frames", "tx_errors",
            "command_reasons", "final_state", "realtime")
    p["res"] = {k: getattr(res, k) for k in keys}
    for k in ("cpu", "comp", "late"):
        p[k] = p[k].tolist()
    p["bevhil"] = bevhil.__file__
    Path(spec["out"]).write_text(json.dumps(p))


def run_pycan_code(tag, src: Path, rate, seconds, prio, cpu, flood, workdir: Path) -> dict:
    """:func:`run_pycan` on the code at *src* (another bevhil), in a child process."""
    from types import SimpleNamespace

    out = workdir / f"{tag.replace(' ', '-')}.json"
    spec = {"tag": tag, "rate": rate, "seconds": seconds, "prio": prio, "cpu": cpu,
            "flood": flood, "workdir": str(workdir), "out": str(out)}
    env = dict(os.environ, PYTHONPATH=str(src))
    subprocess.run([sys.executable, __file__, "--role", "pycan", "--spec", json.dumps(spec)],
                   env=env, check=True, timeout=seconds * 5 + 600)
    p = json.loads(out.read_text())
    p["res"] = SimpleNamespace(**p["res"])
    for k in ("cpu", "comp", "late"):
        p[k] = np.array(p[k], dtype=float)
    return p


def extract_rev(rev: str, folder: Path) -> Path:
    """The ``src`` folder of commit *rev*, extracted with ``git archive`` (read-only on the
    repository; files keep the commit's time, so numba's cache stays valid across runs)."""
    folder.mkdir(parents=True, exist_ok=True)
    arch = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev, "src"],
                          capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=arch, check=True)
    return folder / "src"


def run_hilspy_sender(port: int, seconds: float, prio: int, dbc: str) -> None:
    """``--role hilspy``: BatteryStatus every 10 ms from hilspy's Rust thread, to UDP port."""
    os.environ.pop("OTEL_EXPORTER_OTLP_ENDPOINT", None)  # no telemetry export, ever
    if prio > 0:  # before the channel opens: its sender thread inherits SCHED_FIFO
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    import hilspy

    ch = hilspy.open(f"udp://127.0.0.1:{port}", f"dbc:{dbc}")
    per = ch.every(0.01, "BatteryStatus", {"PackVoltage": 300.0, "PackCurrent": 10.0, "SOC": 80.0})
    print("ready", flush=True)
    time.sleep(seconds)
    per.stop()
    print(json.dumps({"sent": per.sent_count, "error": per.last_error,
                      "version": hilspy.__version__}), flush=True)
    ch.close()


def run_hilspy(seconds: float, prio: int, cpu: int | None) -> dict:
    try:
        import hilspy  # noqa: F401
    except ImportError as exc:
        return {"error": f"hilspy cannot be imported ({exc}); `pip install hilspy` into the venv"}
    rsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rsock.bind(("127.0.0.1", 0))
    rsock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    rsock.settimeout(0.05)
    port = rsock.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("OTEL_")}
    cmd = [sys.executable, __file__, "--role", "hilspy", "--port", str(port),
           "--seconds", str(seconds), "--fifo", str(prio)]
    if cpu is not None:
        cmd = ["taskset", "-c", str(cpu)] + cmd
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    if proc.stdout.readline().strip() != "ready":
        proc.wait(10)
        return {"error": "the hilspy sender did not start"}
    policies = {}
    st0 = steal_s()
    stamps = []
    unpack_ts = struct.Struct("=qq").unpack_from
    checked = False
    while proc.poll() is None:
        if not checked and stamps:
            for tid in os.listdir(f"/proc/{proc.pid}/task"):
                try:
                    comm = Path(f"/proc/{proc.pid}/task/{tid}/comm").read_text().strip()
                    pol = os.sched_getscheduler(int(tid))
                    policies[comm] = policies.get(comm, set()) | {
                        "FIFO" if pol == os.SCHED_FIFO else "OTHER" if pol == os.SCHED_OTHER else str(pol)}
                except OSError:
                    pass
            checked = True
        try:
            _, anc, _, _ = rsock.recvmsg(256, socket.CMSG_SPACE(16))
        except TimeoutError:
            continue
        for lvl, typ, data in anc:
            if lvl == socket.SOL_SOCKET and typ == SCM_TIMESTAMPNS:
                sec, ns = unpack_ts(data)
                stamps.append(sec + ns * 1e-9)
    steal = steal_s() - st0
    out = proc.stdout.read().strip().splitlines()
    info = json.loads(out[-1]) if out else {}
    rsock.close()
    st = np.array(stamps)
    d = np.diff(st) * 1e3
    steady = np.diff(st[st >= st[0] + 1.0]) * 1e3 if st.size > 1 else d
    mad = 1.4826 * float(np.median(np.abs(d - np.median(d)))) if d.size else math.nan
    return {"got": len(stamps), "std_steady": float(steady.std()) if steady.size else math.nan,
            "mad": mad, "sent": info.get("sent"), "version": info.get("version"),
            "mean": float(d.mean()) if d.size else math.nan,
            "std": float(d.std()) if d.size else math.nan,
            "min": float(d.min()) if d.size else math.nan,
            "max": float(d.max()) if d.size else math.nan, "steal_s": steal,
            "threads": {k: sorted(v) for k, v in policies.items()}}


def run_demo(workdir: Path, src: Path | None = None, name: str = "demo") -> dict:
    """``bevhil demo`` once (``src``: another bevhil's code through ``PYTHONPATH``)."""
    exe = ROOT / ".venv" / "bin" / "bevhil"
    out_dir = workdir / name
    env = dict(os.environ, PYTHONPATH=str(src)) if src is not None else None
    st0 = steal_s()
    r = subprocess.run([str(exe), "demo", "--out", str(out_dir)], capture_output=True,
                       text=True, timeout=900, cwd=workdir, env=env, check=False)
    steal = steal_s() - st0
    m = re.search(r"^run directory: (.+)$", r.stdout, re.MULTILINE)
    if m is None:
        return {"error": f"bevhil demo exited {r.returncode}: {(r.stderr or r.stdout)[-300:]}"}
    run_dir = Path(m.group(1))
    meta = json.loads((run_dir / "meta.json").read_text())
    lp = meta["loop"]
    out = {"run_dir": str(run_dir), "overruns": lp["overruns"], "skipped": lp["skipped"],
           "deadlines": lp["last_cycle"] + 1, "cycles": lp["cycles"], "steal_s": steal,
           "scheduler": meta.get("realtime", {}).get("scheduler")}
    try:
        rep = json.loads((run_dir / "report.json").read_text())
        sched = {e["message"]: e for e in meta.get("loop_settings", {}).get("tx_schedule", [])}
        e = sched.get("BatteryStatus", {"every_cycles": 10, "phase": 0})
        out["battery_expected"] = max(0, (out["deadlines"] - e["phase"] + e["every_cycles"] - 1)
                                      // e["every_cycles"])
        for msg in rep["messages"]:
            if msg["name"] == "BatteryStatus":
                out["battery"] = {"count": msg["count"], "std_ms": msg["period"]["std_s"] * 1e3,
                                  "max_ms": msg["period"]["max_s"] * 1e3}
        out["compute_p99_us"] = rep["loop"]["compute_us"]["p99"]
    except (OSError, KeyError, ValueError):
        pass
    return out


# ---------------------------------------------------------------- callgrind


def _callgrind_total(path: Path) -> int:
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith(("summary:", "totals:")):
            return int(line.split()[1])
    raise RuntimeError(f"{path}: no summary line")


def run_callgrind(workdir: Path, cycles: int, old_rev: str) -> dict:
    """Instructions per cycle, this tree against ``old_rev`` (see the module docstring)."""
    vg = shutil.which("valgrind")
    if vg is None:
        return {"error": "valgrind is not installed"}
    snaps = {}
    new = workdir / "cg-new"
    shutil.copytree(ROOT / "src", new / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    snaps["new"] = new / "src"
    snaps["old"] = extract_rev(old_rev, workdir / "cg-old")
    driver = HERE / "node_callgrind_driver.py"
    dbc = ROOT / "dbc" / "bevhil.dbc"
    out = {"cycles": cycles, "old_rev": old_rev}
    variants = [("old", snaps["old"], []), ("new", snaps["new"], []),
                ("new-raw", snaps["new"], ["--raw"]), ("new-bridge", snaps["new"], ["--bridge"])]
    for name, src, flags in variants:
        # numba's cache is keyed by CPU name and features, and valgrind's CPU has no AVX-512:
        # both snapshots are compiled for the generic x86-64 CPU, outside valgrind first
        env = dict(os.environ, PYTHONPATH=str(src), PYTHONHASHSEED="0", NUMBA_CPU_NAME="generic",
                   OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        base = [sys.executable, str(driver), "--dbc", str(dbc), *flags]
        w = subprocess.run(base + ["--cycles", "50"], env=env, capture_output=True, text=True,
                           timeout=1800, check=False)  # warms (or fills) numba's cache
        if w.returncode != 0:
            out[name] = {"error": f"driver failed: {w.stderr[-400:]}"}
            continue
        totals = {}
        info = {}
        for n in (0, cycles, 2 * cycles):
            f = workdir / f"callgrind.{name}.{n}.out"
            t0 = time.monotonic()
            r = subprocess.run([vg, "--tool=callgrind", f"--callgrind-out-file={f}",
                                "--dump-instr=no", *base, "--cycles", str(n)],
                               env=env, capture_output=True, text=True, timeout=3600,
                               check=False)
            if r.returncode != 0:
                out[name] = {"error": f"valgrind exited {r.returncode}: {r.stderr[-400:]}"}
                break
            totals[n] = _callgrind_total(f)
            info[n] = {"wall_s": time.monotonic() - t0,
                       "driver": json.loads(r.stdout.strip().splitlines()[-1])}
        else:
            out[name] = {"totals": totals, "info": info,
                         "per_cycle": (totals[cycles] - totals[0]) / cycles,
                         "marginal": (totals[2 * cycles] - totals[cycles]) / cycles}
    return out


# ---------------------------------------------------------------- the report


def _fmt(v, spec="9.1f"):
    return format(v, spec) if isinstance(v, (int, float)) and math.isfinite(v) else f"{'-':>9}"


def print_phases(phases: list[dict], floors: dict) -> None:
    print(f"{'phase':<30}{'cycle CPU us: p50':>18}{'p99':>8}{'p99.9':>8}{'max':>8}"
          f"{'| wall p50':>11}{'p99':>8}{'max':>8}{'| late p99':>11}"
          f"{'| overruns':>11}{'%':>8}{'floor %':>9}{'steal s':>9}{'  target p99':>13}")
    for p in phases:
        c50, c99, c999 = pct(p["cpu"], (50, 99, 99.9))
        w50, w99 = pct(p["comp"], (50, 99))
        l99 = pct(p["late"], (99,))[0]
        fl = floors.get(p["rate"], {})
        fpct = 100.0 * fl["n_late"] / fl["n"] if fl.get("n") else math.nan
        tgt = p.get("target")
        verdict = "" if tgt is None else (f"<= {tgt:g}: " + ("met" if c99 <= tgt else "MISSED"))
        cmax = p["cpu"].max() if p["cpu"].size else math.nan
        print(f"{p['tag']:<30}{c50:18.1f}{c99:8.1f}{c999:8.1f}{cmax:8.1f}"
              f"{w50:11.1f}{w99:8.1f}{p['comp'].max():8.0f}{l99:11.1f}"
              f"{p['res'].overruns:11d}{p['miss_pct']:8.3f}{fpct:9.3f}{p['steal_s']:9.2f}"
              f"  {verdict}")
    print()
    for p in phases:
        res = p["res"]
        miss_verdict = ""
        fl = floors.get(p["rate"], {})
        if fl.get("n"):
            fpct = 100.0 * fl["n_late"] / fl["n"]
            miss_verdict = (f"; misses {p['miss_pct']:.3f} % vs floor {fpct:.3f} % + 0.01 pp: "
                            + ("within" if p["miss_pct"] <= fpct + 0.01 else "OVER"))
        extra = ""
        if "shell_cpu" in p and p["shell_cpu"].size:
            s50, s99 = pct(p["shell_cpu"], (50, 99))
            extra = (f"; shell thread per {p['chunk']}-cycle ring set: CPU p50 {s50:.0f} us, "
                     f"p99 {s99:.0f} us, max {p['shell_cpu'].max():.0f} us")
        if "bridge" in p:
            b = p["bridge"]
            nfr = max(1, b["rx_frames"] + b["tx_frames"])
            extra += (f"; bridge threads: rx {b['rx_frames']} frames, {b['rx_thread_cpu_s']:.2f} s "
                      f"CPU, tx {b['tx_frames']} frames, {b['tx_thread_cpu_s']:.2f} s CPU "
                      f"({1e6 * (b['rx_thread_cpu_s'] + b['tx_thread_cpu_s']) / nfr:.1f} us a "
                      f"frame)")
        if math.isfinite(p["per_rx_us"]):
            extra += f"; cycle CPU per received frame {p['per_rx_us']:.2f} us (linear fit)"
        extra += (f"; first cycle woke {p['first_late_ms']:.2f} ms late, next row is "
                  f"{p['first_gap']} deadlines later")
        print(f"{p['tag']}: {res.cycles} cycles of {p['deadlines']} deadlines, skipped "
              f"{res.skipped}; rx {res.rx_frames} (other ids {res.rx_other}); tx {res.tx_frames}, "
              f"tx errors {res.tx_errors}; commands OK {res.command_reasons.get('OK', 0)} of "
              f"{p['commands']} sent; flood sent {p['flood_sent']}; final {res.final_state}; "
              f"spin {p['spin_s'] * 1e6:.0f} us; {p['rt'].get('scheduler')} "
              f"{p['rt'].get('fifo_priority')} CPUs {p['rt'].get('cpus')}"
              f"{miss_verdict}{extra}")
    print()


def print_status(phases: list[dict], hil: dict) -> None:
    print("status frames at the peer (received / expected; period ms from the peer's stamps)")
    print(f"{'phase':<30}{'message':<16}{'bus':<6}{'got':>7}{'/ exp':>8}{'mean':>9}{'std':>9}"
          f"{'min':>9}{'max':>9}{'std >1 s':>10}{'MAD std':>9}")
    for p in phases:
        for r in p["status"]:
            print(f"{p['tag']:<30}{r['name']:<16}{r['bus']:<6}{r['got']:7d}{r['expected']:8d}"
                  f"{_fmt(r['mean'], '9.3f')}{_fmt(r['std'], '9.3f')}{_fmt(r['min'], '9.3f')}"
                  f"{_fmt(r['max'], '9.3f')}{_fmt(r['std_steady'], '10.3f')}{_fmt(r['mad'], '9.3f')}")
    print()
    print("10 ms period std at the receiver, same run:")
    for p in phases:
        bs = [r for r in p["status"] if r["name"] in ("BatteryStatus", "MotorStatus")]
        print(f"  bevhil {p['tag']:<30}" + ", ".join(
            f"{r['name']} {r['std'] * 1e3:.1f} us (after the first second {r['std_steady'] * 1e3:.1f}"
            f" us, 1.4826 MAD {r['mad'] * 1e3:.1f} us; max {r['max']:.3f} ms)" for r in bs))
    if "error" in hil:
        print(f"  hilspy: skipped: {hil['error']}")
    else:
        print(f"  hilspy {hil['version']} Channel.every(0.01) over UDP 127.0.0.1 "
              f"(SO_TIMESTAMPNS): {hil['got']} of {hil['sent']} sent, period mean "
              f"{hil['mean']:.4f} ms, std {hil['std'] * 1e3:.1f} us (after the first second "
              f"{hil['std_steady'] * 1e3:.1f} us, 1.4826 MAD {hil['mad'] * 1e3:.1f} us), min "
              f"{hil['min']:.3f}, max "
              f"{hil['max']:.3f} ms; threads {hil['threads']}; steal {hil['steal_s']:.2f} s")
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="per phase")
    ap.add_argument("--fifo", type=int, default=80 if os.geteuid() == 0 else 0,
                    help="SCHED_FIFO priority of the loop (0: normal); peers run 10 below")
    ap.add_argument("--cpu", type=int, default=None, help="pin the loop (and cyclictest)")
    ap.add_argument("--flood", type=float, default=5000.0, help="frames/s of other ids")
    ap.add_argument("--spin-pycan", type=float, default=None,
                    help="also a python-can 1 kHz phase with this loop.spin_s")
    ap.add_argument("--spin-1k", type=float, default=None,
                    help="loop.spin_s of the raw phases at 1 kHz (default: the config's)")
    ap.add_argument("--spin-10k", type=float, default=5e-5, help="loop.spin_s at 10 kHz")
    ap.add_argument("--callgrind-cycles", type=int, default=2000)
    ap.add_argument("--old-rev", default="05140e8", help="the code before the plant node")
    ap.add_argument("--skip-callgrind", action="store_true")
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--skip-10k", action="store_true")
    ap.add_argument("--skip-raw", action="store_true", help="no raw 1 kHz phases")
    ap.add_argument("--skip-old", action="store_true",
                    help="no python-can phases and demo on the --old-rev code")
    ap.add_argument("--ab-warm", type=int, default=0, metavar="N",
                    help="only N interleaved pairs of raw 1 kHz phases, warm-up on and off "
                         "(--seconds each), and their p50/p99")
    ap.add_argument("--role", choices=("raw-peer", "hilspy", "pycan"), help=argparse.SUPPRESS)
    ap.add_argument("--spec", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "raw-peer":
        run_raw_peer(json.loads(args.spec))
        return
    if args.role == "pycan":
        run_pycan_child(json.loads(args.spec))
        return
    if args.role == "hilspy":
        run_hilspy_sender(args.port, args.seconds, args.fifo, str(bevhil_dbc()))
        return
    cpu_model = next((ln.split(":", 1)[1].strip()
                      for ln in Path("/proc/cpuinfo").read_text().splitlines()
                      if ln.startswith("model name")), "?")
    print(f"machine: {os.uname().release}, {os.cpu_count()} CPUs ({cpu_model}), load "
          f"{os.getloadavg()[0]:.2f}; {args.seconds:g} s per phase; SCHED_FIFO "
          f"{args.fifo or 'off'}, CPU {args.cpu if args.cpu is not None else 'any'}; "
          f"flood {args.flood:g} frames/s; {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())}")
    sys.stdout.flush()
    if args.ab_warm:
        ab_warm(args.ab_warm, args.seconds, args.fifo, args.cpu, args.spin_1k)
        return
    steal_start = steal_s()
    t_start = time.monotonic()
    s, prio, cpu = args.seconds, args.fifo, args.cpu
    phases = []
    floors = {}
    with tempfile.TemporaryDirectory(prefix="bench-node-") as tmp:
        wd = Path(tmp)

        def floor(rate):
            st0 = steal_s()
            ct = cyclictest(s, round(1e6 / rate), prio, cpu)
            ct["steal_s"] = steal_s() - st0
            floors[rate] = ct
            print(f"[{time.monotonic() - t_start:6.0f} s] cyclictest {rate:g} Hz done", flush=True)

        def phase(fn, *a, target=None):
            p = fn(*a)
            p["target"] = target
            phases.append(p)
            print(f"[{time.monotonic() - t_start:6.0f} s] {p['tag']} done", flush=True)

        floor(1000.0)
        spin = Config().loop.spin_s if args.spin_1k is None else args.spin_1k
        if not args.skip_raw:
            phase(run_raw, "raw 1k", 1000.0, s, prio, cpu, 0.0, False, wd, spin, target=20.0)
            phase(run_raw, "raw 1k, no warm-up", 1000.0, s, prio, cpu, 0.0, False, wd, spin,
                  False)
            phase(run_raw, "raw 1k flood", 1000.0, s, prio, cpu, args.flood, False, wd, spin,
                  target=30.0)
            phase(run_raw, "raw 1k two-bus (20 msg)", 1000.0, s, prio, cpu, 0.0, True, wd, spin,
                  target=40.0)
        phase(run_pycan, "python-can 1k bridge", 1000.0, s, prio, cpu, 0.0, wd, None, False,
              "bridge", target=100.0)
        phase(run_pycan, "python-can 1k bridge flood", 1000.0, s, prio, cpu, args.flood, wd,
              None, False, "bridge")
        phase(run_pycan, "python-can 1k inline", 1000.0, s, prio, cpu, 0.0, wd, None, False,
              "inline")
        if args.spin_pycan is not None:
            phase(run_pycan, f"python-can 1k inline spin {args.spin_pycan * 1e3:g} ms", 1000.0,
                  s, prio, cpu, 0.0, wd, args.spin_pycan, False, "inline")
        phase(run_pycan, "python-can 1k inline flood", 1000.0, s, prio, cpu, args.flood, wd,
              None, False, "inline")
        old_src = None
        if not args.skip_old:
            old_src = extract_rev(args.old_rev, wd / "old")
            tag = f"python-can 1k {args.old_rev}"
            phase(run_pycan_code, tag, old_src, 1000.0, s, prio, cpu, 0.0, wd)
            phase(run_pycan_code, f"{tag} flood", old_src, 1000.0, s, prio, cpu, args.flood, wd)
        hil = run_hilspy(s, prio, cpu)
        print(f"[{time.monotonic() - t_start:6.0f} s] hilspy done", flush=True)
        if not args.skip_10k:
            floor(10000.0)
            sp = args.spin_10k
            phase(run_raw, "raw 10k", 10000.0, s, prio, cpu, 0.0, False, wd, sp, target=20.0)
            phase(run_raw, "raw 10k flood", 10000.0, s, prio, cpu, args.flood, False, wd, sp,
                  target=30.0)
            phase(run_raw, "raw 10k two-bus (20 msg)", 10000.0, s, prio, cpu, 0.0, True, wd, sp,
                  target=40.0)
        demo = {"error": "skipped (--skip-demo)"}
        demo_old = {"error": "skipped (--skip-demo or --skip-old)"}
        if not args.skip_demo:
            demo = run_demo(wd)
            print(f"[{time.monotonic() - t_start:6.0f} s] demo done", flush=True)
            if old_src is not None:
                demo_old = run_demo(wd, old_src, "demo-old")
                print(f"[{time.monotonic() - t_start:6.0f} s] demo ({args.old_rev}) done",
                      flush=True)
        cg = {"error": "skipped (--skip-callgrind)"}
        if not args.skip_callgrind:
            cg = run_callgrind(wd, args.callgrind_cycles, args.old_rev)
            print(f"[{time.monotonic() - t_start:6.0f} s] callgrind done", flush=True)
    print()
    print("cyclictest (the machine's floor: wakes later than 90 % of the period)")
    for rate, ct in floors.items():
        if "error" in ct:
            print(f"  {rate:g} Hz: {ct['error']}")
            continue
        print(f"  {rate:g} Hz: lateness p50 {ct['p50']:.0f} us, p99 {ct['p99']:.0f}, p99.9 "
              f"{ct['p999']:.0f}, max {ct['max']:.0f} us; >= {ct['late_us']} us late "
              f"{ct['n_late']} of {ct['n']} = {100.0 * ct['n_late'] / ct['n']:.4f} %; steal "
              f"{ct['steal_s']:.2f} s  ({ct['cmd']})")
    print()
    print_phases(phases, floors)
    print_status(phases, hil)
    for label, dm in (("this tree", demo), (args.old_rev, demo_old)):
        if "error" in dm:
            print(f"bevhil demo ({label}): {dm['error']}")
            continue
        b = dm.get("battery", {})
        how = "python-can virtual" if label == args.old_rev else "in-process pair, raw path"
        print(f"bevhil demo ({label}; 30 s, {how}, {dm['scheduler']}): overruns "
              f"{dm['overruns']} of {dm['deadlines']} deadlines "
              f"({100.0 * dm['overruns'] / max(1, dm['deadlines']):.3f} %), skipped "
              f"{dm['skipped']}; compute p99 {dm.get('compute_p99_us', math.nan):.0f} us; "
              f"BatteryStatus {b.get('count')} of {dm.get('battery_expected')} expected, period "
              f"std {b.get('std_ms', math.nan):.3f} ms, max {b.get('max_ms', math.nan):.3f} ms; "
              f"steal {dm['steal_s']:.2f} s")
    if "error" in cg:
        print(f"callgrind: {cg['error']}")
    else:
        for name in ("old", "new", "new-raw", "new-bridge"):
            r = cg.get(name, {})
            if "error" in r:
                print(f"callgrind {name}: {r['error']}")
                continue
            label = {"old": f"{cg['old_rev']} (before the node), python-can shell",
                     "new": "this tree, python-can shell",
                     "new-raw": "this tree, raw path (AF_UNIX pair, catch-up, no spin)",
                     "new-bridge": "this tree, python-can bus behind the bridge (loop + the "
                                   "bridge's threads; catch-up, no spin)"}[name]
            t, n = r["totals"], cg["cycles"]
            walls = " + ".join(f"{r['info'][k]['wall_s']:.0f}" for k in sorted(t))
            print(f"callgrind {label}: {r['per_cycle']:,.0f} instructions per cycle = "
                  f"(I({n}) {t[n]:,} - I(0) {t[0]:,}) / {n}; marginal (I({2 * n}) - I({n})) / {n} = "
                  f"{r['marginal']:,.0f}; driver {r['info'][2 * n]['driver']}; valgrind wall "
                  f"{walls} s")
        if "per_cycle" in cg.get("old", {}) and "per_cycle" in cg.get("new", {}):
            print(f"callgrind: new / old = {cg['new']['per_cycle'] / cg['old']['per_cycle']:.3f} "
                  f"(marginal {cg['new']['marginal'] / cg['old']['marginal']:.3f})")
    print()
    print(f"total {time.monotonic() - t_start:.0f} s; host steal over the whole run "
          f"{steal_s() - steal_start:.2f} s; load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
