"""Issue 15: recordings that are never overwritten, never silently short.

Run folders (new or empty only), a bounded loop-side buffer with counted drops, a deadline
on the final drain when the writer hangs, one failing file (``ulimit -f``) that does not stop
the others, exact counts per file in meta.json, the writer deaf to SIGTERM/SIGHUP/SIGINT,
events.jsonl. The writer is a real process throughout; nothing here asserts a wall-clock
time (a stop that hangs fails by the join timeout instead).
"""

from __future__ import annotations

import errno
import importlib.util
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bevhil.rt.recorder import Recorder, _ByteQueue
from bevhil.rt.timing import read_timing
from bevhil.rundir import RunDirError, claim_run_dir, new_run_dir, open_run, point_latest

needs_mf4 = pytest.mark.skipif(importlib.util.find_spec("asammdf") is None,
                               reason="asammdf not installed (pip install 'bevhil[mf4]')")


def _meta(run: Path) -> dict:
    return json.loads((run / "meta.json").read_text())


# ---- the loop-side buffer ----
def test_byte_queue_is_fixed_and_keeps_order():
    """Random puts and partial consumes (as the pipe takes them) against a reference: the
    bytes come out in order, a put that does not fit is refused whole, the store never
    grows."""
    rnd = random.Random(5)
    q = _ByteQueue(4096)
    store = q.buf
    ref = bytearray()
    refused = 0
    for i in range(20000):
        if rnd.random() < 0.55:
            data = bytes([i % 251]) * rnd.randint(1, 300)
            if q.put(data):
                ref += data
            else:
                refused += 1
                assert len(ref) + len(data) > 4096 - 64
        else:
            n = min(len(q), rnd.randint(0, 700))
            assert bytes(q.view()[:n]) == bytes(ref[:n])
            q.consume(n)
            del ref[:n]
        assert len(q) == len(ref) <= 4096 - 64
    assert refused > 0 and q.buf is store and len(store) == 4096
    assert bytes(q.view()) == bytes(ref)


# ---- run folders ----
def test_a_non_empty_folder_is_refused_in_one_line(tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    (run / "can.blf").write_bytes(b"earlier run")
    with pytest.raises(RunDirError) as ei:
        claim_run_dir(run, what="--record")
    msg = str(ei.value)
    assert msg.startswith(f"--record {run}: expected a new or empty folder, but got one "
                          f"holding can.blf (a run is never overwritten; --record-in ")
    assert "\n" not in msg
    assert (run / "can.blf").read_bytes() == b"earlier run"
    rec = Recorder(run, can_log="can.blf")
    with pytest.raises(RunDirError, match="run directory .*: expected a new or empty folder"):
        rec.start({})
    assert (run / "can.blf").read_bytes() == b"earlier run" and not (run / "meta.json").exists()


def test_a_writer_that_cannot_start_is_one_error_and_a_marked_run(tmp_path, monkeypatch):
    from bevhil.errors import BevhilError

    monkeypatch.setattr(sys, "executable", "/bin/false")  # the writer exits at once
    rec = Recorder(tmp_path / "n", can_log="can.log", start_timeout_s=10)
    with pytest.raises(BevhilError, match=r"^run directory .*n: expected the writer process "
                                          r"to open its files, but got no answer$"):
        rec.start({})
    monkeypatch.undo()
    r = open_run(tmp_path / "n")
    assert r.state == "not-started" and r.losses()[0]["reason"].startswith(
        "the recorder could not start: no answer")


def test_two_recorders_never_share_a_folder(tmp_path):
    a = Recorder(tmp_path / "x", can_log="can.log")
    a.start({})
    try:
        with pytest.raises(RunDirError, match="expected a new or empty folder"):
            Recorder(tmp_path / "x", can_log="can.log").start({})
    finally:
        a.stop()
    assert _meta(tmp_path / "x")["recording"]["state"] == "stopped"


def test_new_run_folders_are_never_reused_and_latest_follows(tmp_path):
    t = 1.8e9
    a = new_run_dir(tmp_path / "runs", t=t)
    b = new_run_dir(tmp_path / "runs", t=t)  # a restart within the same second
    c = new_run_dir(tmp_path / "runs", t=t + 1)
    assert a.name == "20270115-080000" and b.name == a.name + "-2" and c.name == "20270115-080001"
    assert point_latest(a) == tmp_path / "runs" / "latest"
    assert os.readlink(tmp_path / "runs" / "latest") == a.name
    point_latest(c)
    assert os.readlink(tmp_path / "runs" / "latest") == c.name
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == [a.name, b.name, c.name,
                                                                     "latest"]


# ---- a hung writer ----
def test_a_hung_writer_never_grows_the_loop_buffer_and_stop_keeps_its_deadline(tmp_path):
    """The writer stops (SIGSTOP: a hung disk) for 600,000 cycles: the loop's buffer stays
    at its cap, every row and frame that did not fit is counted, stop() gives up at its
    deadline and kills the writer, and meta.json's counts match the files exactly."""
    run = tmp_path / "h"
    cap = 1 << 20
    rec = Recorder(run, can_log="can.log", period_s=1e-3, max_buffer_bytes=cap,
                   stop_timeout_s=3.0, push_interval_s=0.0, flush_interval_s=0.05)
    rec.start({})
    rec.arm_flush(0.0)
    # a few cycles reach the files first
    for k in range(200):
        _cycle(rec, k)
    rec.tick(0.2)  # a flush interval: the partial chunks go out
    _wait_rows(run, 200)
    os.kill(rec.native_id, signal.SIGSTOP)
    n = 600_000
    for k in range(200, n):
        _cycle(rec, k)
        assert rec.buffered_bytes <= cap
    assert len(rec._q.buf) == cap and rec.peak_buffered_bytes <= cap
    tm = rec.timing
    assert tm.rows_total == n and tm.dropped_rows > 500_000
    assert rec.dropped_frames > 50_000
    done = threading.Event()
    threading.Thread(target=lambda: (rec.stop(), done.set()), daemon=True).start()
    assert done.wait(120), "stop() did not return with the writer stopped"
    meta = _meta(run)["recording"]
    assert meta["drain"]["writer_finished"] is False and meta["loss"] is True
    assert [e["message"] for e in meta["errors"]] == [
        "the writer did not take everything within 3 s: " + meta["errors"][0]["message"]
        .split(": ", 1)[1], "the writer process did not finish within 3 s: killed"]
    _, rows = read_timing(run / "timing.bin")
    f = meta["files"]["timing.bin"]
    assert f["counted_on_disk"] and f["written"] == rows.shape[0] >= 200
    assert f["offered"] == n and f["missing"] == n - rows.shape[0]
    assert f["dropped_in_loop"] == tm.dropped_rows
    st = meta["streams"]["timing"]
    assert st["offered"] == st["dropped_in_loop"] + st["queued"]
    fr = meta["streams"]["frames"]
    assert fr["offered"] == n // 10 == fr["dropped_in_loop"] + fr["queued"]
    assert meta["files"]["trace.csv"]["written"] == len(open_run(run).trace()["t_s"])
    losses = {e["file"]: e for e in open_run(run).losses()}
    assert losses["timing.bin"]["count"] == n - rows.shape[0]
    print(f"\nhung writer: {n} cycles, buffer peak {rec.peak_buffered_bytes} of {cap} bytes; "
          f"timing dropped in the loop {tm.dropped_rows}, on disk {rows.shape[0]}; frames "
          f"offered {fr['offered']}, dropped {fr['dropped_in_loop']}; stop took "
          f"{meta['drain']['seconds']} s (deadline 3 s)")
    assert "dropped in the loop's process" in losses["timing.bin"]["reason"]


def _cycle(rec: Recorder, k: int) -> None:
    tb = rec.timing
    tb.cur[tb.n, :] = k
    tb.commit()
    if k % 10 == 0:
        tr = rec.trace
        tr.cur[tr.n, :] = k
        tr.commit()
        rec.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x200,
                              data=bytes(8), is_rx=False, channel="vcan0"))
    rec.tick(k * 1e-3)


def _wait_rows(run: Path, rows: int, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if (run / "timing.bin").stat().st_size >= 256 + 72 * rows:
            return
        time.sleep(0.02)
    pytest.fail("the writer did not write the first rows")


# ---- one failing file ----
_FSIZE = r"""
import resource, sys
import can
from bevhil.rt.recorder import Recorder
rec = Recorder(sys.argv[1], can_log="can.blf", period_s=1e-3, flush_interval_s=0.05)
resource.setrlimit(resource.RLIMIT_FSIZE, (100 * 1024, resource.RLIM_INFINITY))  # ulimit -f 100
rec.start({"test": "fsize"})
rec.arm_flush(0.0)
for k in range(3000):
    tb = rec.timing
    tb.cur[tb.n, :] = k
    tb.commit()
    if k % 10 == 0:
        tr = rec.trace
        tr.cur[tr.n, :] = k % 7
        tr.commit()
        rec.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x200 + k % 3,
                              data=bytes([k % 256] * 8), is_rx=False, channel="vcan0"))
    rec.tick(k * 1e-3)
rec.stop()
"""


def test_one_file_over_ulimit_f_stops_alone_with_exact_counts(tmp_path):
    """``ulimit -f 100``: timing.bin (72 B a cycle) hits 100 KiB after 1,418 rows and fails
    with EFBIG; the trace and the CAN log go on to the end; meta.json gives per file what was
    offered and written, and the errno and file of the failure."""
    run = tmp_path / "f"
    p = subprocess.run([sys.executable, "-c", _FSIZE, str(run)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "timing.bin: EFBIG (File too large)" in p.stderr  # on stderr (the journal) too
    meta = _meta(run)["recording"]
    tm = meta["files"]["timing.bin"]
    assert tm["error"]["errno"] == errno.EFBIG and tm["error"]["code"] == "EFBIG"
    assert tm["error"]["file"] == "timing.bin"
    assert tm["offered"] == 3000 and tm["written"] == (100 * 1024 - 256) // 72 == 1418
    assert tm["missing"] == 3000 - 1418 and tm["dropped_in_loop"] == 0
    assert read_timing(run / "timing.bin")[1].shape[0] == 1418
    tr = meta["files"]["trace.csv"]
    assert tr["error"] is None and tr["offered"] == tr["written"] == 300
    assert len(open_run(run).trace()["t_s"]) == 300
    cl = meta["files"]["can.blf"]
    assert cl["error"] is None and cl["offered"] == cl["written"] == 300
    msgs = list(can.LogReader(str(run / "can.blf")))
    assert [m.data[0] for m in msgs] == [k % 256 for k in range(0, 3000, 10)]
    assert msgs[0].timestamp == pytest.approx(1.7e9, abs=1e-3)  # the BLF's final header
    assert meta["frames_logged"] == 300 and meta["dropped_frames"] == 0
    assert meta["timing_dropped_rows"] == 1582 and meta["trace_dropped_rows"] == 0
    assert meta["writer_error"] == "timing.bin: EFBIG (File too large)"
    assert meta["loss"] is True and meta["state"] == "stopped"
    ev = open_run(run).events()
    assert any(e["level"] == "ERROR" and e.get("code") == "EFBIG" and e["file"] == "timing.bin"
               for e in ev)
    losses = open_run(run).losses()
    assert [(e["file"], e["count"]) for e in losses] == [("timing.bin", 1582)]
    assert "EFBIG (File too large) while writing" in losses[0]["reason"]


# ---- the writer's signals and the loop's death ----
def test_the_writer_ignores_sigterm_sighup_sigint_and_sigabrt(tmp_path):
    """KillMode=control-group sends SIGTERM (and the watchdog's SIGABRT) to every process,
    a dropped SSH session SIGHUP to the process group, Ctrl-C SIGINT: the writer keeps
    writing until the loop stops."""
    run = tmp_path / "s"
    rec = Recorder(run, can_log="can.blf", period_s=1e-3, push_interval_s=0.0)
    rec.start({})
    rec.arm_flush(0.0)
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT, signal.SIGABRT):
        os.kill(rec.native_id, sig)
    time.sleep(0.2)
    assert rec._proc.poll() is None
    for k in range(1000):
        _cycle(rec, k)
    rec.stop()
    meta = _meta(run)["recording"]
    assert meta["loss"] is False and meta["writer"]["reported_end"] is True
    assert meta["files"]["can.blf"]["written"] == 100 and meta["timing_rows"] == 1000
    assert open_run(run).losses() == []


_KILL_LOOP = r"""
import os, signal, sys, time
import can
from bevhil.rt.recorder import Recorder
rec = Recorder(sys.argv[1], can_log=sys.argv[2].split(","), period_s=1e-3)
rec.start({"test": "kill"})
for i in range(500):
    rec.frame(can.Message(timestamp=1.7e9 + i * 1e-3, arbitration_id=0x200 + i % 3,
                          data=bytes([i % 256] * 8), is_rx=False, channel="vcan0"))
    tb = rec.timing
    tb.cur[tb.n, :] = i
    tb.commit()
rec.timing.hand_over()
assert rec._push_until(time.monotonic() + 30)
print(rec.native_id, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def _wait_gone(pid: int, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    pytest.fail("the writer process did not finish after its loop process died")


@pytest.mark.parametrize("logs", ["can.blf", pytest.param("can.blf,can.mf4",
                                                           marks=needs_mf4)])
def test_a_killed_loop_leaves_a_writer_finished_run(tmp_path, logs):
    """SIGKILL of the loop's process (a crash; the watchdog's SIGABRT): the writer writes all
    it received, an MF4 included, and the final part of meta.json itself, saying so."""
    run = tmp_path / "k"
    p = subprocess.run([sys.executable, "-c", _KILL_LOOP, str(run), logs],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == -9, p.stderr
    _wait_gone(int(p.stdout.split()[0]))
    r = open_run(run)
    assert r.state == "writer-finished" and not r.complete
    meta = r.recording
    assert meta["files"]["can.blf"]["written"] == 500 and meta["timing_rows"] == 500
    assert _meta(run)["test"] == "kill"
    for name in logs.split(","):
        assert len(r.frames(name)) == 500
    assert r.losses()[0]["reason"].startswith("the loop's process ended without stopping")


# ---- events ----
def test_events_of_the_loop_thread_reach_events_jsonl(tmp_path):
    import logging

    run = tmp_path / "e"
    rec = Recorder(run, can_log="can.log", period_s=1e-3, flush_interval_s=0.05)
    rec.start({})
    rec.arm_flush(0.0)
    logging.getLogger("bevhil.rt.loop").warning("bus can0 lost: ENETDOWN")
    th = threading.Thread(target=lambda: logging.getLogger("bevhil.ecu").warning("other"))
    th.start()
    th.join()
    rec.tick(0.1)
    rec.stop()
    ev = open_run(run).events()
    assert [(e["level"], e["source"], e["message"]) for e in ev] == [
        ("WARNING", "bevhil.rt.loop", "bus can0 lost: ENETDOWN")]
    f = _meta(run)["recording"]["files"]["events.jsonl"]
    assert f["offered"] == f["written"] == 1


def test_meta_json_is_replaced_atomically(tmp_path, monkeypatch):
    """A failing write of meta.json leaves the previous one whole (no partial JSON)."""
    import bevhil.rundir.atomic as atomic

    run = tmp_path / "m"
    rec = Recorder(run, can_log="can.log")
    rec.start({"first": 1})
    before = (run / "meta.json").read_text()
    real = os.write

    def failing(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".json"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(atomic.os, "write", failing)
    with pytest.raises(OSError):
        rec.write_meta({"second": 2})
    monkeypatch.undo()
    assert (run / "meta.json").read_text() == before
    assert not [p for p in run.iterdir() if p.name.startswith(".meta")]
    rec.stop()
    assert _meta(run)["second"] == 2 and _meta(run)["recording"]["state"] == "stopped"


@needs_mf4
def test_stats_account_for_every_record(tmp_path):
    """offered = dropped in the loop + queued; queued = received by the writer; received =
    written (no failure): for frames, trace and timing."""
    run = tmp_path / "a"
    rec = Recorder(run, can_log=("can.asc", "can.mf4"), period_s=1e-3, queue_size=5,
                   push_interval_s=1.0)
    rec.start({})
    rec.arm_flush(0.0)
    for k in range(100):  # frames pile up (push every 1 s): beyond 5 waiting they drop
        _cycle(rec, k)
    rec.stop()
    meta = _meta(run)["recording"]
    fr = meta["streams"]["frames"]
    assert fr["offered"] == 10 and fr["dropped_in_loop"] == 5 and fr["queued"] == 5
    assert fr["received"] == 5 and fr["not_delivered"] == 0
    for name in ("can.asc", "can.mf4"):
        f = meta["files"][name]
        assert f["written"] == 5 and f["missing"] == 5 and f["error"] is None
        assert len(open_run(run).frames(name)) == 5
    assert meta["files"]["timing.bin"]["missing"] == 0 == meta["files"]["trace.csv"]["missing"]
    assert not (run / "can.mf4.part").exists()
    np.testing.assert_array_equal(read_timing(run / "timing.bin")[1][:, 0], np.arange(100))
