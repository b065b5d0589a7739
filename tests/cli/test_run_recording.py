"""Issue 15 through real ``bevhil run`` processes: run folders that are never reused, bad
--duration/--rate-hz/CAN log names refused before anything starts (one line, exit 2),
SIGHUP and a process-group SIGTERM (``KillMode=control-group``) stop cleanly, and a killed
main process still leaves a finished, honest run."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest

from bevhil.rt.timing import read_timing
from bevhil.rundir import open_run

BEVHIL = [sys.executable, "-m", "bevhil"]


def bevhil(*args, **kw):
    return subprocess.run([*BEVHIL, *map(str, args)], capture_output=True, text=True,
                          timeout=180, **kw)


def one_line(r) -> str:
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stdout == "" and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    return r.stderr.rstrip("\n")


def _run_args(*extra):
    return ["run", "--interface", "virtual", "--channel", uuid.uuid4().hex, *extra]


def test_record_refuses_a_folder_with_an_earlier_run(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "can.blf").write_bytes(b"the evidence")
    # the bus does not exist: the folder is refused before the bus is opened
    r = bevhil("run", "--interface", "socketcan", "--channel", "nosuchcan9", "--duration",
               "0.2", "--record", run)
    assert one_line(r) == (f"error: --record {run}: expected a new or empty folder, but got "
                           f"one holding can.blf (a run is never overwritten; --record-in "
                           f"{tmp_path} makes a new folder per start)")
    assert (run / "can.blf").read_bytes() == b"the evidence" and len(os.listdir(run)) == 1


def test_record_in_makes_a_new_folder_per_start(tmp_path):
    runs = tmp_path / "runs"
    dirs = []
    for _ in range(2):
        r = bevhil(*_run_args("--duration", "0.3", "--record-in", runs))
        assert r.returncode == 0, r.stderr
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("run directory: ")]
        dirs.append(Path(line[0].split(": ", 1)[1]))
    a, b = dirs
    assert a != b and a.parent == b.parent == runs
    assert os.readlink(runs / "latest") == b.name
    for d in dirs:  # each run whole: the second start did not touch the first
        meta = json.loads((d / "meta.json").read_text())
        assert meta["recording"]["state"] == "stopped" and meta["recording"]["loss"] is False
        assert read_timing(d / "timing.bin")[1].shape[0] == meta["loop"]["cycles"]
    assert sorted(p.name for p in runs.iterdir()) == sorted([a.name, b.name, "latest"])


@pytest.mark.parametrize("args, line", [
    (("--duration", "nan"), "error: --duration: expected a finite number > 0 (s), but got nan"),
    (("--duration", "inf"), "error: --duration: expected a finite number > 0 (s), but got inf"),
    (("--duration", "0"), "error: --duration: expected a number > 0 (s), but got 0"),
    (("--rate-hz", "0"), "error: --rate-hz: expected a loop rate from 100 to 10000 Hz, but "
                         "got 0"),
    (("--rate-hz", "nan"), "error: --rate-hz: expected a loop rate from 100 to 10000 Hz, but "
                           "got nan"),
    (("--can-log", "trace.csv"), "error: --can-log: expected a name other than bevhil's own "
                                 "trace.csv, but got 'trace.csv'"),
    (("--can-log", "x.foo"), "error: --can-log: expected a file name ending in .asc, .blf, "
                             ".csv, .log, .mf4 or .trc, but got 'x.foo'"),
    (("--can-log", "../x.blf"), "error: --can-log: expected a plain file name inside the run "
                                "directory (no folder, not hidden), but got '../x.blf'"),
])
def test_bad_values_are_refused_before_anything_starts(tmp_path, args, line):
    runs = tmp_path / "runs"
    r = bevhil(*_run_args("--record-in", runs, *args))
    assert one_line(r) == line
    assert not runs.exists()  # no run folder for a run that never started


def test_a_bad_can_log_in_the_config_is_refused_with_its_file(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[recording]\ncan_log = "timing.bin"\n')
    r = bevhil(*_run_args("--config", cfg, "--record-in", tmp_path / "runs"))
    assert one_line(r).startswith(f"error: {cfg}: recording.can_log: expected a file name "
                                  f"ending in .asc, .blf")
    from bevhil.config import load_config
    from bevhil.errors import ConfigError
    from bevhil.rundir import check_recording

    cfg.write_text('[recording]\ncan_log = "trace.csv"\n')
    with pytest.raises(ConfigError, match=rf"^{cfg}: recording.can_log: expected a name other "
                                          rf"than bevhil's own trace.csv, but got 'trace.csv'"):
        check_recording(load_config(cfg))
    cfg.write_text('[recording]\ncan_log = "run.mf4"\n')
    assert check_recording(load_config(cfg)) == ("run.mf4",)


def _wait_rows(run_dir: Path, proc, rows: int = 300, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.communicate()
        p = run_dir / "timing.bin"
        if p.exists() and p.stat().st_size >= 256 + 72 * rows:
            return
        time.sleep(0.05)
    pytest.fail("the loop did not start recording")


def _writer_pid(pid: int) -> int:
    kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    assert len(kids) == 1, kids
    return int(kids[0])


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGTERM])
def test_a_signal_to_the_whole_group_stops_cleanly(tmp_path, sig):
    """SIGHUP (the SSH session dropped) and SIGTERM (``systemctl stop`` with
    KillMode=control-group) reach the loop's process and the writer at once: exit 0, the
    final meta.json, every file complete, the BLF with its final header (absolute times)."""
    run = tmp_path / "run"
    proc = subprocess.Popen([*BEVHIL, *_run_args("--record", str(run), "--can-log",
                                                 "can.blf")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _wait_rows(run, proc)
        os.killpg(proc.pid, sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err
    meta = json.loads((run / "meta.json").read_text())
    assert meta["loop"]["stop_reason"] == signal.Signals(sig).name
    rec = meta["recording"]
    assert rec["state"] == "stopped" and rec["loss"] is False and rec["writer"]["reported_end"]
    msgs = list(can.LogReader(str(run / "can.blf")))
    assert len(msgs) == meta["loop"]["tx_frames"] == rec["frames_logged"] > 0
    assert msgs[0].timestamp > 1e9  # not from 0: the writer closed the BLF properly
    assert read_timing(run / "timing.bin")[1].shape[0] == meta["loop"]["cycles"]
    assert open_run(run).losses() == []


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is None,
                    reason="asammdf not installed (pip install 'bevhil[mf4]')")
def test_a_killed_main_process_leaves_a_finished_run(tmp_path):
    """The main process dies (SIGKILL: a crash, or the watchdog) and systemd's stop then
    sends SIGTERM to what is left (KillMode=control-group): the writer ignores it, writes
    every record it received, closes the BLF properly and writes meta.json's final part."""
    run = tmp_path / "run"
    proc = subprocess.Popen([*BEVHIL, *_run_args("--record", str(run), "--can-log",
                                                 "can.blf", "--can-log", "can.mf4")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_rows(run, proc)
        writer = _writer_pid(proc.pid)
        proc.kill()
        proc.wait(10)
        os.kill(writer, signal.SIGTERM)
        end = time.monotonic() + 30  # TimeoutStopSec of the unit
        while time.monotonic() < end:
            try:
                os.kill(writer, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            pytest.fail("the writer did not finish within TimeoutStopSec")
    finally:
        if proc.poll() is None:
            proc.kill()
    r = open_run(run)
    assert r.state == "writer-finished"
    files = r.recording["files"]
    blf = list(can.LogReader(str(run / "can.blf")))
    assert len(blf) == files["can.blf"]["written"] == files["can.mf4"]["written"] > 0
    assert blf[0].timestamp > 1e9
    assert len(list(can.LogReader(str(run / "can.mf4")))) == len(blf)
    assert read_timing(run / "timing.bin")[1].shape[0] == files["timing.bin"]["written"]
    assert r.summary()["loss"] is True  # what the loop had not handed over is uncounted
