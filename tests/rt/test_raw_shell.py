"""The raw path's two threads: the compiled loop hands ring sets to the Python shell, which
drains them from another thread (bevhil.rt.loop, bevhil.rt.rawio.hand_over). A shell that
falls behind costs the loop deadlines (it waits for a free set) but never rows or frames;
the loop thread keeps the real-time scheduling, the shell does not."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time

import can
import numpy as np
import pytest

from bevhil.config import Config
from bevhil.rt import rawio
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import TIMING_COLUMNS, read_timing


@pytest.fixture
def pair():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    b.setblocking(False)
    yield a, b
    a.close()
    b.close()


def _drain(sock) -> int:
    n = 0
    while True:
        try:
            sock.recv(72)
            n += 1
        except BlockingIOError:
            return n


def test_hand_over_alternates_sets_and_keeps_the_open_row():
    ctl = np.zeros(rawio.NCTL, dtype=np.int64)
    hand = np.zeros((rawio.NSETS, rawio.NH), dtype=np.int64)
    timing = np.zeros((rawio.NSETS, 8, rawio.TIMING_COLS))
    timing[0, :3, 0] = [10, 11, 12]
    ctl[rawio.C_TIMING], ctl[rawio.C_FRAMES], ctl[rawio.C_K] = 3, 5, 12
    assert rawio.hand_over(ctl, hand, timing, False)
    assert list(hand[0, [rawio.H_SEQ, rawio.H_NF, rawio.H_NT, rawio.H_K]]) == [1, 5, 2, 12]
    assert ctl[rawio.C_SET] == 1 and ctl[rawio.C_TIMING] == 1 and ctl[rawio.C_FRAMES] == 0
    assert timing[1, 0, 0] == 12  # the last row moves on: the next wait completes it
    assert not rawio.set_free(hand, 0)
    assert not rawio.hand_over(ctl, hand, timing, False)  # set 0 not drained yet
    hand[0, rawio.H_SEQ] = 0
    assert rawio.hand_over(ctl, hand, timing, True)  # final: every row
    assert hand[1, rawio.H_SEQ] == 2 and hand[1, rawio.H_NT] == 1 and ctl[rawio.C_SET] == 0


def test_a_late_shell_costs_deadlines_but_loses_no_row_or_frame(pair, tmp_path, monkeypatch):
    a, b = pair
    monkeypatch.setattr(rawio, "TIMING_RING", 48)  # small sets: the stall fills both
    rec = Recorder(tmp_path / "run", can_log="can.blf", period_s=1e-3)
    loop = HilLoop(Config(), rawio.RawSocket.from_socket(a, "pair0"), recorder=rec,
                   duration_s=1.0, realtime=RealtimeRequest(freeze_gc=False))
    assert loop._rings[3].shape == (2, 48, rawio.TIMING_COLS)
    stalls = []

    def slow(lp):  # the shell thread sleeps 200 ms in three of its drains
        if len(stalls) < 3 and lp.sched.cycles > 100:
            stalls.append(threading.current_thread().name)
            time.sleep(0.2)

    loop.on_cycle = slow
    res = loop.run()
    assert len(stalls) == 3 and "bevhil-loop" not in stalls
    assert res.skipped > 300  # the loop waited for a free set three times
    _, rows = read_timing(tmp_path / "run" / "timing.bin")
    col = {n: i for i, n in enumerate(TIMING_COLUMNS)}
    cyc, skipped = rows[:, col["cycle"]].astype(int), rows[:, col["skipped"]].astype(int)
    assert len(rows) == res.cycles
    assert np.all(cyc[1:] - cyc[:-1] == 1 + skipped[:-1])
    frames = list(can.LogReader(str(tmp_path / "run" / "can.blf")))
    assert len(frames) == res.tx_frames == _drain(b)


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root (CAP_SYS_NICE)")
def test_the_loop_thread_runs_fifo_and_the_shell_does_not(pair):
    a, b = pair
    seen = {}

    def look(lp):
        if not seen:
            tid = lp.result.realtime["loop_thread"]
            seen["loop"] = os.sched_getscheduler(tid)
            seen["loop_prio"] = os.sched_getparam(tid).sched_priority
            seen["shell"] = os.sched_getscheduler(0)
            seen["shell_thread"] = threading.current_thread() is threading.main_thread()

    loop = HilLoop(Config(), rawio.RawSocket.from_socket(a, "pair0"), duration_s=0.3,
                   realtime=RealtimeRequest(fifo_priority=20, freeze_gc=False), on_cycle=look)
    before = os.sched_getscheduler(0)
    res = loop.run()
    assert res.realtime["scheduler"] == "SCHED_FIFO"
    assert seen == {"loop": os.SCHED_FIFO, "loop_prio": 20, "shell": os.SCHED_OTHER,
                    "shell_thread": True}
    assert os.sched_getscheduler(0) == before  # the caller's scheduling is back


def test_request_stop_from_the_shell_ends_the_compiled_loop_within_a_cycle(pair):
    a, b = pair
    loop = HilLoop(Config(), rawio.RawSocket.from_socket(a, "pair0"), duration_s=30.0,
                   realtime=RealtimeRequest(freeze_gc=False))
    timer = threading.Timer(0.5, loop.request_stop, args=("test stop",))
    t0 = time.monotonic()
    timer.start()
    res = loop.run()
    assert time.monotonic() - t0 < 10.0
    assert res.stop_reason == "test stop" and 300 < res.cycles + res.skipped < 5000


def test_sigterm_stops_the_compiled_loop_promptly(pair):
    a, b = pair
    loop = HilLoop(Config(), rawio.RawSocket.from_socket(a, "pair0"), duration_s=30.0,
                   realtime=RealtimeRequest(freeze_gc=False))
    loop.prepare()
    old = signal.signal(signal.SIGTERM, lambda *_: loop.request_stop("SIGTERM"))
    try:
        threading.Timer(0.5, os.kill, args=(os.getpid(), signal.SIGTERM)).start()
        res = loop.run()
    finally:
        signal.signal(signal.SIGTERM, old)
    assert res.stop_reason == "SIGTERM"
    assert res.cycles + res.skipped < 2500  # stopped within ~2 s of the signal, not at 30 s


def test_a_shell_that_fails_with_both_sets_full_ends_the_run(pair, monkeypatch):
    a, b = pair
    monkeypatch.setattr(rawio, "TIMING_RING", 32)
    loop = HilLoop(Config(), rawio.RawSocket.from_socket(a, "pair0"), duration_s=30.0,
                   realtime=RealtimeRequest(freeze_gc=False))

    def fail(lp):  # stall until the loop waits for a free set, then fail
        time.sleep(0.3)
        raise RuntimeError("shell broke")

    loop.on_cycle = fail
    box = {}

    def body():
        try:
            loop.run()
        except RuntimeError as exc:
            box["exc"] = exc

    t = threading.Thread(target=body)
    t.start()
    t.join(60.0)
    assert not t.is_alive(), "run() hung after the shell failed"
    assert str(box.get("exc")) == "shell broke"
