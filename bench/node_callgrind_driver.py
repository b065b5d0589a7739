"""The workload bench/bench_node.py runs under valgrind's callgrind: N loop cycles.

A ``HilLoop`` on an in-memory bus (``bevhil.testing.membus.MemoryBus`` of this checkout,
loaded by its path: received frames from a deque, sent frames counted) under a manual
clock (``bevhil.rt.clock.ManualClock``: waiting jumps the clock to the deadline, so no
cycle sleeps or spins), no recorder, GC untouched, the default configuration at 1 kHz. A
valid MotorCommand (20 N*m, torque mode, enabled, the AliveCounter advancing; built by
bench/ecu_side.py with cantools and crccheck, not by the code under test) is queued every
10 cycles from ``on_cycle``. The same script runs against any bevhil with that API
(``PYTHONPATH`` picks the code: this tree, or the code before the plant node). With
``--cycles 0`` it stops after ``HilLoop.prepare()``: the
start-up that bench_node.py subtracts. Prints one JSON line.

``--raw`` (code with the raw fast path only): the same on ``bevhil.rt.rawio`` over an
``AF_UNIX`` seqpacket pair, on the wall clock, with ``loop.overrun_policy = "catch-up"``
and ``loop.spin_s = 0`` (under valgrind the loop runs behind its deadlines: cycles run
back to back, none is dropped, nothing spins, so every cycle does the same work as on a
bench); ``on_cycle`` (called between the compiled 10-cycle chunks) drains what the plant
sent and queues one MotorCommand per chunk: again one command every 10 cycles.

``--bridge``: the same on a python-can bus (an in-memory one whose receive blocks up to
its timeout, as python-can's do) behind ``bevhil.canio.bridge``: the compiled loop plus the
bridge's two threads, all counted (callgrind counts every thread of the process); one
command per 10-cycle chunk, queued from ``on_cycle``.

Usage: ``PYTHONPATH=<src> valgrind --tool=callgrind .venv/bin/python
bench/node_callgrind_driver.py --cycles 2000 --dbc dbc/bevhil.dbc``.
"""

from __future__ import annotations

import argparse
import json

import can
from ecu_side import MemoryBus, motor_commands

import bevhil
from bevhil.config import Config
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest


def _command_messages(dbc: str) -> list[can.Message]:
    """The 16 MotorCommands (20 N*m, torque mode, enabled), one per AliveCounter value."""
    frame_id, frames = motor_commands(20.0, dbc)
    return [can.Message(arbitration_id=frame_id, is_extended_id=False, data=d) for d in frames]


def _catch_up_config() -> Config:
    """The wall-clock runs: catch-up, no spin (back to back under valgrind, none dropped)."""
    from bevhil.config.load import with_overrides

    return with_overrides(Config(), loop={"overrun_policy": "catch-up", "spin_s": 0.0,
                                          "command_timeout_s": 1.0})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--dbc", required=True)
    ap.add_argument("--raw", action="store_true", help="the raw fast path (AF_UNIX pair)")
    ap.add_argument("--bridge", action="store_true",
                    help="the compiled loop behind the python-can bridge")
    args = ap.parse_args()
    if args.raw:
        return main_raw(args)
    if args.bridge:
        return main_bridge(args)
    cmds = _command_messages(args.dbc)
    bus = MemoryBus(keep_sent=False, channel_info="mem")
    queued = [0]

    def on_cycle(loop):
        k = loop.sched.k
        if k % 10 == 0:
            bus.put(cmds[(k // 10) % 16])
            queued[0] += 1

    rate = 1000.0
    loop = HilLoop(Config(), bus, clock=ManualClock(100.0), duration_s=max(args.cycles, 1) / rate, on_cycle=on_cycle,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    loop.prepare()
    out = {"bevhil": bevhil.__file__, "cycles": 0}
    if args.cycles > 0:
        res = loop.run()
        out.update(cycles=res.cycles, ok=res.command_reasons.get("OK", 0), queued=queued[0],
                   sent=bus.sent_count, state=res.final_state)
    bus.shutdown()
    print(json.dumps(out))


def main_raw(args) -> None:
    import socket

    from bevhil.rt import rawio

    cmds = [rawio.pack_frame(m.arbitration_id, bytes(m.data)) for m in _command_messages(args.dbc)]
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    b.setblocking(False)
    got = [0, 0]

    def on_cycle(loop):  # between chunks
        while True:
            try:
                b.recv(72)
                got[0] += 1
            except BlockingIOError:
                break
        b.send(cmds[got[1] % 16])
        got[1] += 1

    loop = HilLoop(_catch_up_config(), rawio.RawSocket.from_socket(a, "pair0"),
                   duration_s=max(args.cycles, 1) / 1000.0, on_cycle=on_cycle,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    loop.prepare()
    out = {"bevhil": bevhil.__file__, "raw": loop.raw, "cycles": 0, "chunk": loop.raw_chunk}
    if args.cycles > 0:
        res = loop.run()
        out.update(cycles=res.cycles, ok=res.command_reasons.get("OK", 0), queued=got[1],
                   sent=res.tx_frames, read=got[0], state=res.final_state,
                   overruns=res.overruns, skipped=res.skipped)
    a.close()
    b.close()
    print(json.dumps(out))


def main_bridge(args) -> None:
    cmds = _command_messages(args.dbc)
    bus = MemoryBus(blocking=True, keep_sent=False, channel_info="queue")
    queued = [0]

    def on_cycle(loop):  # between chunks
        bus.put(cmds[queued[0] % 16])
        queued[0] += 1

    loop = HilLoop(_catch_up_config(), bus, duration_s=max(args.cycles, 1) / 1000.0, on_cycle=on_cycle,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    loop.prepare()
    out = {"bevhil": bevhil.__file__, "bridged": bool(loop.bridges), "cycles": 0}
    if args.cycles > 0:
        res = loop.run()
        out.update(cycles=res.cycles, ok=res.command_reasons.get("OK", 0), queued=queued[0],
                   sent=bus.sent_count, state=res.final_state, overruns=res.overruns,
                   skipped=res.skipped)
    bus.shutdown()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
