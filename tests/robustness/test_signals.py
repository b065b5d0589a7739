"""Signals and data (issue 7 §4) with real signals on a real ``bevhil run`` process on
python-can's virtual bus, recording. Complements tests/cli/test_run.py (SIGTERM with
sd_notify, SIGKILL with .log/.blf) with: SIGINT as well as SIGTERM, the last record complete
in every file, and SIGKILL with each of .asc, .blf and .log, checking that the data of the
last second before the kill is there (flush at least every recording.flush_interval_s).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from bevhil.config.schema import Recording
from bevhil.rt.timing import read_timing

BEVHIL = [sys.executable, "-m", "bevhil"]
HEADER_SIZE = 256


def start(run_dir: Path, log: str) -> subprocess.Popen:
    return subprocess.Popen([*BEVHIL, "run", "--interface", "virtual", "--channel",
                             uuid.uuid4().hex, "--record", str(run_dir), "--can-log", log],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_running(run_dir: Path, proc: subprocess.Popen, seconds: float, timeout=120.0):
    """Until the loop has run ``seconds`` of cycles (rows in timing.bin), then return."""
    t_end = time.monotonic() + timeout
    path = run_dir / "timing.bin"
    while time.monotonic() < t_end:
        assert proc.poll() is None, proc.communicate()
        if path.exists() and path.stat().st_size > HEADER_SIZE:
            break
        time.sleep(0.05)
    else:
        pytest.fail("the loop did not start")
    t_first = time.time()  # the first flushed rows: the loop began at most a flush earlier
    time.sleep(seconds)
    return t_first


def check_timing_whole(run_dir: Path) -> np.ndarray:
    hdr, rows = read_timing(run_dir / "timing.bin")
    size = (run_dir / "timing.bin").stat().st_size
    assert hdr["header_size"] == HEADER_SIZE
    return hdr, rows, (size - HEADER_SIZE) % (8 * len(hdr["columns"]))


def check_trace(run_dir: Path, complete: bool) -> list[list[float]]:
    text = (run_dir / "trace.csv").read_text()
    lines = text.split("\n")
    header = lines[0].split(",")
    assert header[:2] == ["t_s", "soc"]
    body = lines[1:]
    if complete:
        assert text.endswith("\n"), "trace.csv does not end with a full row"
        body = body[:-1]
    elif body and body[-1] and not text.endswith("\n"):
        body = body[:-1]  # after SIGKILL the last line may be partial: ignore it
    body = [ln for ln in body if ln]
    rows = [[float(x) for x in ln.split(",")] for ln in body]
    assert all(len(r) == len(header) for r in rows), "a trace row of the wrong width"
    return rows


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.parametrize("log", ["can.asc", "can.blf", "can.log"])
def test_sigterm_sigint_stop_cleanly_with_complete_files(tmp_path, sig, log):
    run_dir = tmp_path / "run"
    proc = start(run_dir, log)
    try:
        wait_running(run_dir, proc, 1.2)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert f"run directory: {run_dir}" in out
    meta = json.loads((run_dir / "meta.json").read_text())  # complete JSON
    loop = meta["loop"]
    assert loop["stop_reason"] == sig.name
    assert meta["recording"]["dropped_frames"] == 0
    assert meta["recording"].get("dropped_rows", 0) == 0
    assert not meta["recording"].get("writer_error")
    # timing.bin: whole rows only, one per executed cycle, the last cycle included
    hdr, rows, partial = check_timing_whole(run_dir)
    assert partial == 0
    assert rows.shape[0] == loop["cycles"] > 0
    assert rows[-1, 0] == loop["last_cycle"]
    # trace.csv: ends with a full row; the last row is the plant time at the stop
    trace = check_trace(run_dir, complete=True)
    every = meta["loop_settings"]["trace_every_cycles"]
    # one row per trace slot (k // every) an executed cycle fell in: a stall that made the
    # loop drop deadlines across a slot leaves that slot out (seen once in CI: 168 of 172)
    slots = np.unique(rows[:, 0].astype(np.int64) // every)
    assert len(trace) == slots.size
    assert slots[-1] == loop["last_cycle"] // every
    assert trace[-1][0] <= loop["sim_time_s"] + 1e-9
    assert loop["sim_time_s"] - trace[-1][0] < every * meta["loop_settings"]["period_s"] + 1e-9
    # CAN log: readable to the end, every sent frame in it
    msgs = list(can.LogReader(str(run_dir / log)))
    assert len(msgs) == loop["tx_frames"] == meta["recording"]["frames_logged"]


def test_flush_interval_is_bounded_to_a_second():
    """The config cannot ask for less than one flush a second."""
    import dataclasses

    f = {x.name: x for x in dataclasses.fields(Recording)}["flush_interval_s"]
    assert f.metadata["check"].hi <= 1.0
    assert Recording().flush_interval_s <= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("log", ["can.asc", "can.blf", "can.log"])
def test_sigkill_keeps_everything_up_to_the_last_flush(tmp_path, log):
    run_dir = tmp_path / "run"
    proc = start(run_dir, log)
    try:
        t_first = wait_running(run_dir, proc, 2.5)
        t_kill = time.time()
        proc.kill()
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    meta = json.loads((run_dir / "meta.json").read_text())  # the start version: valid JSON
    flush = meta["config"]["recording"]["flush_interval_s"]
    assert flush <= 1.0
    period = meta["loop_settings"]["period_s"]
    # timing.bin: whole rows are readable (a trailing partial row is ignored)
    hdr, rows, _ = check_timing_whole(run_dir)
    assert rows.shape[0] > 0 and np.all(np.diff(rows[:, 0]) > 0)
    # CAN log: readable to its end; frames within ~1 s (flush + margin) of the kill present
    msgs = list(can.LogReader(str(run_dir / log)))
    assert len(msgs) > 0
    assert all(a.timestamp <= b.timestamp + 1e-3 for a, b in zip(msgs, msgs[1:]))
    # timestamps are relative after a kill in .asc and .blf (the BLF's provisional header
    # has no start time), so compare the span the log covers with the wall time run
    span = msgs[-1].timestamp - msgs[0].timestamp
    ran = t_kill - t_first
    assert span > ran - flush - 1.0, f"log covers {span:.2f} s of a run of > {ran:.2f} s"
    # trace.csv: complete rows up to the last flush, and recent: the trace reaches the last
    # flushed timing rows to within one flush interval of plant time
    trace = check_trace(run_dir, complete=False)
    assert len(trace) > 0
    t_trace = trace[-1][0]
    t_timing = (rows[-1, 0] + 1) * period  # plant time after the last recorded cycle
    assert t_timing - t_trace < flush + 1.0, (t_timing, t_trace)
    # and the run had been going for > 2 s: at least that much plant time is kept
    assert t_trace > 1.0
