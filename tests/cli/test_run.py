"""``bevhil run`` and ``bevhil check-config`` as real subprocesses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import can
import pytest

from bevhil.rt.timing import read_timing

REPO = Path(__file__).resolve().parents[2]
BEVHIL = [sys.executable, "-m", "bevhil"]


def bevhil(*args, **kw):
    return subprocess.run([*BEVHIL, *args], capture_output=True, text=True, timeout=120, **kw)


def test_check_config_ok():
    r = bevhil("check-config", str(REPO / "configs" / "paper-2010.toml"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("OK: ") and r.stdout.count("\n") == 1
    assert str(REPO / "dbc" / "bevhil.dbc") in r.stdout


def test_check_config_dbc_relative_to_the_config_folder(tmp_path):
    (tmp_path / "my.dbc").write_text((REPO / "dbc" / "bevhil.dbc").read_text())
    cfg = tmp_path / "c.toml"
    cfg.write_text('[bus]\ndbc = "my.dbc"\n')
    r = bevhil("check-config", str(cfg), cwd="/")
    assert r.returncode == 0 and str(tmp_path / "my.dbc") in r.stdout


@pytest.mark.parametrize("text, expect", [
    ('[bus]\ndbc = "nope.dbc"\n', "error: bus.dbc: expected an existing DBC file, but "
                                  "'nope.dbc' is not in "),
    ("[loop]\nrate_hz = 333\n", "error: loop.rate_hz: expected a rate at which every DBC "
                                "cycle time is a whole number of loop periods, but got 333 Hz"),
    ("[loop]\nrate_hz = 9000\n", "error: "),
])
def test_check_config_errors_one_line(tmp_path, text, expect):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    r = bevhil("check-config", str(cfg))
    assert r.returncode == 2
    assert r.stderr.startswith(expect) and r.stderr.count("\n") == 1, r.stderr
    assert str(cfg) in r.stderr  # issue 22: an error met through the config names it
    assert r.stdout == ""


def test_check_config_bad_dbc(tmp_path):
    (tmp_path / "b.dbc").write_text((REPO / "dbc" / "bevhil.dbc").read_text()
                                    .replace("SG_ AliveCounter : 48|4@1+",
                                             "SG_ AliveCounter : 48|3@1+"))
    cfg = tmp_path / "c.toml"
    cfg.write_text('[bus]\ndbc = "b.dbc"\n')
    r = bevhil("check-config", str(cfg))
    assert r.returncode == 2
    assert 'signal "AliveCounter" in message "MotorCommand": expected 4 bits, but got 3' \
        in r.stderr
    assert r.stderr.endswith(f" (bus.dbc of {cfg})\n")  # issue 22: names the config


@pytest.mark.parametrize("log", ["can.asc", "can.blf", "can.log"])
def test_run_for_a_duration_records_and_exits_0(tmp_path, log):
    run_dir = tmp_path / "run"
    r = bevhil("run", "--interface", "virtual", "--channel", uuid.uuid4().hex,
               "--duration", "0.5", "--record", str(run_dir), "--can-log", log)
    assert r.returncode == 0, r.stderr
    assert f"run directory: {run_dir}" in r.stdout
    assert "\r" not in r.stdout  # no live status when stdout is not a terminal
    meta = json.loads((run_dir / "meta.json").read_text())
    loop = meta["loop"]
    assert loop["stop_reason"] == "duration"
    assert meta["bus_settings"]["sources"]["interface"] == "cli"
    msgs = list(can.LogReader(str(run_dir / log)))
    assert len(msgs) == loop["tx_frames"] == meta["recording"]["frames_logged"]
    _, timing = read_timing(run_dir / "timing.bin")
    assert timing.shape[0] == loop["cycles"]
    assert (run_dir / "trace.csv").read_text().startswith("t_s,soc,")


def test_bus_from_environment(tmp_path):
    env = dict(os.environ, CAN_INTERFACE="virtual", CAN_CHANNEL=uuid.uuid4().hex)
    r = bevhil("run", "--duration", "0.2", "--no-record", env=env)
    assert r.returncode == 0, r.stderr


def test_bus_error_is_one_line(tmp_path):
    r = bevhil("run", "--interface", "socketcan", "--channel", "nosuchcan9", "--duration",
               "0.2", "--no-record")
    assert r.returncode == 2
    assert r.stderr.startswith("error: bus socketcan:nosuchcan9: expected to open the "
                               "interface, but got "), r.stderr


def test_sigterm_sd_notify_and_complete_files(tmp_path, notify_listener):
    run_dir = tmp_path / "run"
    env = dict(os.environ, NOTIFY_SOCKET=notify_listener.address, WATCHDOG_USEC="200000")
    env.pop("WATCHDOG_PID", None)
    notify_listener.start()
    proc = subprocess.Popen([*BEVHIL, "run", "--interface", "virtual", "--channel",
                             uuid.uuid4().hex, "--record", str(run_dir), "--can-log",
                             "can.blf"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        i = notify_listener.wait_for("READY", "1", timeout=60)
        w1 = notify_listener.wait_for("WATCHDOG", "1", timeout=10, after=i)
        notify_listener.wait_for("WATCHDOG", "1", timeout=10, after=w1 + 1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    j = notify_listener.wait_for("STOPPING", "1", timeout=5, after=i)
    assert j > w1
    pids = {m.pid for m in notify_listener.snapshot()}
    assert pids == {proc.pid}
    assert f"run directory: {run_dir}" in out
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["loop"]["stop_reason"] == "SIGTERM"
    msgs = list(can.LogReader(str(run_dir / "can.blf")))
    assert len(msgs) == meta["loop"]["tx_frames"] > 0
    _, timing = read_timing(run_dir / "timing.bin")
    assert timing.shape[0] == meta["loop"]["cycles"]
    assert meta["recording"]["dropped_frames"] == 0


@pytest.mark.parametrize("log", ["can.log", "can.blf"])
def test_sigkill_leaves_readable_files(tmp_path, notify_listener, log):
    run_dir = tmp_path / "run"
    env = dict(os.environ, NOTIFY_SOCKET=notify_listener.address)
    notify_listener.start()
    proc = subprocess.Popen([*BEVHIL, "run", "--interface", "virtual", "--channel",
                             uuid.uuid4().hex, "--record", str(run_dir), "--can-log",
                             log], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        notify_listener.wait_for("READY", "1", timeout=60)
        import time

        time.sleep(1.5)  # > flush_interval_s (0.5 s): at least two flushes
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    msgs = list(can.LogReader(str(run_dir / log)))
    assert len(msgs) > 0
    _, timing = read_timing(run_dir / "timing.bin")
    assert timing.shape[0] > 0
    lines = (run_dir / "trace.csv").read_text().splitlines()
    assert len(lines) > 1
    json.loads((run_dir / "meta.json").read_text())
