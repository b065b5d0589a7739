"""What recording costs the loop: thread CPU time per cycle with and without MDF4 (prints
numbers; asserts nothing).

For each recording set-up (none; ``can.blf``; ``can.mf4``; ``can.blf`` + ``can.mf4``) the
same loop runs the same cycles and the loop thread's CPU time (``CLOCK_THREAD_CPUTIME_ID``)
is measured, which neither the machine's load nor the scheduler changes much:

``python-can`` path: ``HilLoop`` on an in-memory bus under a manual clock (deterministic:
    every cycle does the same work; a MotorCommand every 10 ms, its 16 frames built once by
    bench/ecu_side.py, so the plant is Running and
    all five status messages are sent and logged). Per cycle: ``loop.cycle_cpu`` (wake to
    the end of the cycle's work, the recorder's frame packing, trace row and tick
    included), p50/p99/p99.9 and mean; and the mean over the whole ``run()`` (everything
    the thread did, the timing row and the waits included).
``raw`` path (``--raw``): the raw SocketCAN fast path over an AF_UNIX socket pair with a
    peer process sending MotorCommand every 10 ms, in real time at 1 kHz: the compiled
    cycle's own CPU time (timing ring) plus the Python shell between the 10 ms chunks
    (where the recorder takes the chunk's frames and rows), per cycle.

Also per set-up: the writer process's CPU time per cycle while the loop runs (its own
process, normal scheduling; start-up and close left out) and, for MF4, the seconds it took
at close to write the MF4 from its spool.

Usage: ``.venv/bin/python bench/bench_recorder.py [--cycles 60000] [--repeat 3] [--raw]
[--raw-seconds 10] [--json out.json]`` (best of ``--repeat`` runs per set-up: the python-can
path by its run mean, the raw path by its shell time). Numbers go into docs/hil-loop.md
("Writing without blocking the loop") by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np
from ecu_side import MemoryBus, motor_commands

from bevhil.canio.dbcpath import resolve_dbc_path
from bevhil.config import Config
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.rt.recorder import Recorder

SETUPS = (("none", None), ("blf", ("can.blf",)), ("mf4", ("can.mf4",)),
          ("blf+mf4", ("can.blf", "can.mf4")))
DBC = resolve_dbc_path(Config().bus.dbc, "<defaults>")


def _stats(us: np.ndarray) -> dict:
    return {"mean": float(us.mean()), "p50": float(np.percentile(us, 50)),
            "p99": float(np.percentile(us, 99)), "p99_9": float(np.percentile(us, 99.9))}


def run_pycan(logs, cycles: int, workdir: Path, tag: str) -> dict:
    cmd_id, cmds = motor_commands(20.0, DBC)
    bus = MemoryBus(keep_sent=False, channel_info="bench")
    counter = [0]

    def hook(loop):
        if loop.sched.k % 10 == 5:
            counter[0] = (counter[0] + 1) % 16
            bus.put(can.Message(timestamp=time.time(), arbitration_id=cmd_id,
                                is_extended_id=False, data=cmds[counter[0]]))

    rec = None
    if logs:
        rec = Recorder(workdir / tag, can_log=logs, period_s=1e-3)
    loop = HilLoop(Config(), bus, clock=ManualClock(100.0), recorder=rec,
                   duration_s=cycles / 1000.0, on_cycle=hook,
                   realtime=RealtimeRequest(freeze_gc=True, switch_interval_s=None))
    loop.prepare()  # starts the writer
    loop.cycle_cpu = []
    box: dict = {}
    _watch_stop(rec, box)
    t0 = time.thread_time()
    res = loop.run()  # stops the recorder too
    thread_s = box.get("thread_s", time.thread_time()) - t0
    bus.shutdown()
    cpu = np.asarray(loop.cycle_cpu) * 1e6
    out = {"setup": tag, "cycles": res.cycles, "frames": res.rx_frames + res.tx_frames,
           "cycle_us": _stats(cpu), "run_mean_us": thread_s / res.cycles * 1e6,
           "writer_us_per_cycle": box.get("writer_run_s", 0.0) / res.cycles * 1e6}
    if rec is not None:
        meta = json.loads((workdir / tag / "meta.json").read_text())["recording"]
        out["loss"] = meta["loss"]
        out["dropped"] = {k: v["dropped_in_loop"] for k, v in meta["streams"].items()}
        mf4 = meta["files"].get("can.mf4")
        out["mf4_close_s"] = mf4.get("seconds_to_write") if mf4 else None
    return out


# ---- the raw path (a peer process on a socket pair) ----
PEER = r"""
import socket, struct, sys, time
fd, frame_id, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
frames = [bytes.fromhex(h) for h in sys.argv[4].split(",")]
s = socket.socket(fileno=fd)
s.setblocking(False)
print("ready", flush=True)
t = time.monotonic()
end = t + seconds
k = 0
while time.monotonic() < end:
    data = frames[k % 16]
    try:
        s.send(struct.pack("=IB3x8s", frame_id, 8, data))
    except (BlockingIOError, BrokenPipeError, ConnectionResetError):
        pass
    k += 1
    t += 0.01
    while True:
        try:
            if not s.recv(72):
                break
        except (BlockingIOError, ConnectionResetError):
            break
    time.sleep(max(0.0, t - time.monotonic()))
"""


def _proc_cpu(pid: int | None) -> float:
    """utime + stime of a live process, s."""
    if pid is None:
        return 0.0
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _watch_stop(rec: Recorder | None, box: dict) -> None:
    """Note the loop thread's and the writer's CPU time when the loop calls stop()."""
    if rec is None:
        return
    real = rec.stop

    def stop(*a, **kw):
        box["thread_s"] = time.thread_time()
        box["writer_run_s"] = _proc_cpu(rec.native_id) - box["writer0"]
        real(*a, **kw)

    box["writer0"] = _proc_cpu(rec.native_id)
    rec.stop = stop


def run_raw(logs, seconds: float, workdir: Path, tag: str) -> dict:
    from bevhil.rt import rawio

    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    rec = Recorder(workdir / f"raw-{tag}", can_log=logs, period_s=1e-3) if logs else None
    loop = HilLoop(Config(), rawio.RawSocket.from_socket(a, "pair0"), recorder=rec,
                   duration_s=seconds, realtime=RealtimeRequest(freeze_gc=True))
    loop.shell_cpu = []  # the shell thread's CPU time per drained ring set (s)
    loop.cycle_cpu = []
    loop.prepare()
    box: dict = {}
    _watch_stop(rec, box)
    cmd_id, cmds = motor_commands(20.0, DBC)
    peer = subprocess.Popen([sys.executable, "-c", PEER, str(b.fileno()), str(cmd_id),
                             str(seconds + 2), ",".join(d.hex() for d in cmds)],
                            pass_fds=(b.fileno(),),
                            stdout=subprocess.PIPE, text=True)
    b.close()
    peer.stdout.readline()
    res = loop.run()
    peer.wait(30)
    a.close()
    cyc = np.asarray(loop.cycle_cpu) * 1e6
    shell = np.asarray(loop.shell_cpu) * 1e9  # ns
    per_cycle = (cyc.sum() + np.sum(shell) * 1e-3) / res.cycles
    return {"setup": tag, "cycles": res.cycles, "frames": res.rx_frames + res.tx_frames,
            "compiled_cycle_us": _stats(cyc), "shell_us_per_cycle": np.sum(shell) * 1e-3
            / res.cycles, "total_us_per_cycle": per_cycle,
            "state": res.final_state,
            "writer_us_per_cycle": box.get("writer_run_s", 0.0) / res.cycles * 1e6}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=60000, help="python-can path cycles")
    ap.add_argument("--repeat", type=int, default=3, help="runs per set-up (best mean kept)")
    ap.add_argument("--raw", action="store_true", help="also the raw path (real time)")
    ap.add_argument("--raw-seconds", type=float, default=10.0)
    ap.add_argument("--json", default=None, metavar="PATH")
    args = ap.parse_args(argv)
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.2f}")
    results = {"pycan": [], "raw": []}
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
        work = Path(tmp)
        run_pycan(None, 2000, work, "warm-up")  # compile / load the kernels
        for tag, logs in SETUPS:
            runs = [run_pycan(logs, args.cycles, work, f"{tag}-{i}")
                    for i in range(args.repeat)]
            best = min(runs, key=lambda r: r["run_mean_us"])
            best["setup"] = tag
            results["pycan"].append(best)
        if args.raw:
            for tag, logs in SETUPS:
                runs = [run_raw(logs, args.raw_seconds, work, f"{tag}-{i}")
                        for i in range(args.repeat)]
                best = min(runs, key=lambda r: r["shell_us_per_cycle"])
                best["setup"] = tag
                results["raw"].append(best)
    base = results["pycan"][0]
    print(f"\npython-can path, manual clock, {args.cycles} cycles at 1 kHz, "
          f"{base['frames']} frames; loop thread CPU per cycle (us), best of {args.repeat}")
    print(f"{'setup':<9} {'p50':>7} {'p99':>7} {'p99.9':>7} {'mean':>7} {'run mean':>9} "
          f"{'+ vs none':>9} {'writer/cycle':>13} {'MF4 close s':>11}  dropped")
    for r in results["pycan"]:
        c = r["cycle_us"]
        extra = r["run_mean_us"] - base["run_mean_us"]
        close = r.get("mf4_close_s")
        print(f"{r['setup']:<9} {c['p50']:7.1f} {c['p99']:7.1f} {c['p99_9']:7.1f} "
              f"{c['mean']:7.1f} {r['run_mean_us']:9.1f} {extra:+9.1f} "
              f"{r['writer_us_per_cycle']:13.1f} "
              f"{'-' if close is None else f'{close:.2f}':>11}  "
              f"{r.get('dropped', {})}")
    if results["raw"]:
        rb = results["raw"][0]
        print(f"\nraw path, socket pair, real time, {args.raw_seconds:g} s at 1 kHz; loop thread "
              f"CPU per cycle (us), best of {args.repeat} by the shell's")
        print(f"{'setup':<9} {'cycle p50':>9} {'cycle p99':>9} {'shell/cycle':>11} "
              f"{'total/cycle':>11} {'+ vs none':>9} {'writer/cycle':>13}")
        for r in results["raw"]:
            c = r["compiled_cycle_us"]
            print(f"{r['setup']:<9} {c['p50']:9.1f} {c['p99']:9.1f} "
                  f"{r['shell_us_per_cycle']:11.2f} {r['total_us_per_cycle']:11.2f} "
                  f"{r['total_us_per_cycle'] - rb['total_us_per_cycle']:+9.2f} "
                  f"{r['writer_us_per_cycle']:13.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
