"""A real child process speaking sd_notify the way bevhil does under systemd.

The child (tests/deploy/fake_service.py; later ``bevhil run``) is started with
NOTIFY_SOCKET and WATCHDOG_USEC set, as systemd does for Type=notify with
WatchdogSec=. Assertions are on counts and ordering with wide tolerances, not
on tight wall-clock values, so a loaded CI machine does not make them flaky.
"""

from __future__ import annotations

import os
import signal
import statistics
import subprocess
import sys
import time

import pytest

WATCHDOG_USEC = 200_000  # WatchdogSec=0.2s -> a ping every 0.1 s
INTERVAL = WATCHDOG_USEC / 2e6
STALL = 1.0


def _start(script, listener, extra_env=None, *args):
    env = dict(os.environ)
    env.pop("WATCHDOG_PID", None)
    env.update({"NOTIFY_SOCKET": listener.address, "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    env.update(extra_env or {})
    return subprocess.Popen(
        [sys.executable, str(script), "--warmup", "0.3", "--stall", str(STALL), *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _stop(proc):
    if proc.poll() is None:
        proc.kill()
        proc.wait(5)


def _watchdogs(msgs):
    return [m for m in msgs if m.fields.get("WATCHDOG") == "1"]


@pytest.mark.parametrize("kind", ["path", "abstract"])
def test_service_lifecycle_ready_watchdog_stall_stopping(kind, request, fake_service_script):
    listener = request.getfixturevalue(f"notify_{kind}_listener").start()
    proc = _start(fake_service_script, listener)
    try:
        # 1. start-up: STATUS/EXTEND_TIMEOUT while warming up, then READY=1; no ping before READY.
        i_ready = listener.wait_for("READY", "1", timeout=20.0)
        before = listener.snapshot()[:i_ready]
        assert _watchdogs(before) == []
        assert any("EXTEND_TIMEOUT_USEC" in m.fields for m in before)
        assert any(m.fields.get("STATUS") == "warming up" for m in before)

        # 2. running: pings at half of WATCHDOG_USEC.
        time.sleep(1.0)
        running = listener.snapshot()[i_ready:]
        pings = _watchdogs(running)
        window = running[-1].t - running[0].t
        assert 0.5 * window / INTERVAL <= len(pings) <= 1.5 * window / INTERVAL + 1, (len(pings), window)
        gaps = [b.t - a.t for a, b in zip(pings, pings[1:])]
        assert 0.5 * INTERVAL < statistics.median(gaps) < 1.5 * INTERVAL, gaps
        assert any(m.fields.get("STATUS", "").startswith("running: SOC ") for m in running)
        # NotifyAccess=main: every datagram comes from the main process itself.
        assert {m.pid for m in listener.snapshot()} == {proc.pid}

        # 3. stall: the loop sleeps inside itself, so the pings stop for that long.
        n_before_stall = len(listener.snapshot())
        proc.send_signal(signal.SIGUSR1)
        i_stall = listener.wait_for("STATUS", "stalled", timeout=5.0, after=n_before_stall)
        i_next = listener.wait_for("WATCHDOG", "1", timeout=5.0, after=i_stall)
        msgs = listener.snapshot()
        silence = msgs[i_next].t - msgs[i_stall].t
        assert silence >= 0.8 * STALL, silence
        assert silence > WATCHDOG_USEC / 1e6  # systemd would have fired the watchdog
        # ... and they resume afterwards.
        time.sleep(0.5)
        assert len(_watchdogs(listener.snapshot()[i_next:])) >= 2

        # 4. SIGTERM: STOPPING=1, then exit status 0.
        n_before_term = len(listener.snapshot())
        proc.send_signal(signal.SIGTERM)
        listener.wait_for("STOPPING", "1", timeout=5.0, after=n_before_term)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err.decode()
        assert out == b""  # library code does not print
    finally:
        _stop(proc)


def test_watchdog_pid_of_another_process_means_no_pings(notify_path_listener, fake_service_script):
    # WATCHDOG_PID names the parent: the variables were not meant for the child.
    listener = notify_path_listener.start()
    proc = _start(fake_service_script, listener, {"WATCHDOG_PID": str(os.getpid())})
    try:
        i_ready = listener.wait_for("READY", "1", timeout=20.0)
        time.sleep(0.6)
        assert _watchdogs(listener.snapshot()[i_ready:]) == []
        proc.send_signal(signal.SIGTERM)
        listener.wait_for("STOPPING", "1", timeout=5.0)
        assert proc.wait(10) == 0
    finally:
        _stop(proc)


def test_child_without_notify_socket_runs_and_stops(fake_service_script):
    # Started by hand (no systemd): the notifier is a no-op and the loop still runs.
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    proc = subprocess.Popen(
        [sys.executable, str(fake_service_script), "--warmup", "0.1"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        time.sleep(1.0)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err.decode()
    finally:
        _stop(proc)
