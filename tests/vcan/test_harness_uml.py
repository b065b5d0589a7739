"""Real runs of scripts/vcan-run on the host: each test boots a guest (about 2 s).

``--mode uml`` forces the guest even where the host kernel has vcan: these tests
are about the guest's life cycle. Native mode is tested inside the guest, by the
vcan-marked tests in test_harness_can.py.

The kernel is the one the harness picks (``$BEVHIL_LINUX_UML``, a provisioned one,
``linux.uml`` on PATH). It is probed once with a short boot: where it cannot boot,
every test here ends at once with the probe's one-line reason (a failure under
CI=true, else a skip) instead of each booting a guest that dies.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bevhil.vcan import provision, runner

ROOT = Path(__file__).resolve().parents[2]
VCAN_RUN = [str(ROOT / "scripts" / "vcan-run"), "--mode", "uml"]


def _skip_or_fail(reason: str) -> None:
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"{reason}; CI=true, so this is a failure, not a skip", pytrace=False)
    pytest.skip(reason)


@functools.cache
def _kernel_probe() -> tuple[str | None, str]:
    """(kernel, "") when the harness's kernel boots here, else (kernel or None, why not)."""
    try:
        kernel = runner.find_linux_uml()
    except runner.VcanHarnessError as exc:
        return None, str(exc)
    result = provision.probe(kernel, timeout=60)
    return kernel, result.reason


@pytest.fixture(autouse=True)
def _needs_a_booting_linux_uml():
    kernel, reason = _kernel_probe()
    if reason:
        _skip_or_fail(f"no user-mode Linux that boots here ({kernel or 'none'}): {reason}")


def processes_mentioning(text: str) -> list[str]:
    """Command lines of live processes (not zombies) that contain *text*."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if text.encode() in cmdline:
            words = cmdline.replace(b"\0", b" ").decode(errors="replace")
            found.append(f"{entry.name}: {words}")
    return found


def assert_nothing_left(job_base: Path, deadline_s: float = 5.0) -> None:
    end = time.monotonic() + deadline_s
    while (left := processes_mentioning(str(job_base))) and time.monotonic() < end:
        time.sleep(0.1)
    assert left == [], "processes left behind"


@pytest.fixture
def job_base(tmp_path):
    """A TMPDIR for the harness: its job dirs (and the guest's uml_dir) land here."""
    base = tmp_path / "jobs"
    base.mkdir()
    return base


def harness_env(job_base: Path, **extra: str) -> dict[str, str]:
    return dict(os.environ, TMPDIR=str(job_base), **extra)


def test_exit_status_and_output():
    proc = subprocess.run(
        [*VCAN_RUN, "--", "sh", "-c", "ip link show vcan0 && exit 7"],
        capture_output=True,
        timeout=60,
    )
    assert proc.returncode == 7, proc.stderr
    assert b": vcan0: <NOARP,UP,LOWER_UP>" in proc.stdout
    assert b"link/can" in proc.stdout


def test_cwd_env_interfaces_and_exact_bytes(tmp_path, job_base):
    weird = "it's \"odd\"\n$HOME `x` \\ ≤"
    script = (
        "import json, os, sys\n"
        "sys.stdout.buffer.write(bytes(range(256)) + b'\\r\\n')\n"
        "sys.stdout.flush()\n"
        "sys.stderr.write('to stderr\\n')\n"
        "keys = ('BEVHIL_WEIRD', 'PATH', 'VIRTUAL_ENV', 'PYTHONPATH', 'HOME', 'CI')\n"
        "print(json.dumps({'cwd': os.getcwd(), 'uid': os.getuid(),\n"
        "    'env': {k: os.environ.get(k) for k in keys},\n"
        "    'ifaces': sorted(os.listdir('/sys/class/net')),\n"
        "    'tty': [sys.stdout.isatty(), sys.stderr.isatty()]}))\n"
    )
    env = harness_env(job_base, BEVHIL_WEIRD=weird, PYTHONPATH="/nowhere", VIRTUAL_ENV=str(ROOT / ".venv"))
    proc = subprocess.run(
        [*VCAN_RUN, "--interfaces", "vcan0,vcan1", "--", sys.executable, "-c", script],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    raw = bytes(range(256)) + b"\r\n"
    assert proc.stdout.startswith(raw)
    assert proc.stderr == b"to stderr\n"
    info = json.loads(proc.stdout[len(raw) :])
    assert info["cwd"] == str(tmp_path)
    assert info["uid"] == os.getuid()
    assert info["env"] == {k: env.get(k) for k in info["env"]}
    assert info["env"]["BEVHIL_WEIRD"] == weird
    assert {"lo", "vcan0", "vcan1"} <= set(info["ifaces"])
    assert info["tty"] == [False, False]  # the caller's streams are pipes: so are the command's
    assert list(job_base.iterdir()) == []  # job dir removed
    assert_nothing_left(job_base)  # also after a normal power-off


def test_timeout_kills_the_guest(job_base):
    t0 = time.monotonic()
    proc = subprocess.run(
        [*VCAN_RUN, "--timeout", "4", "--", "sleep", "60"],
        env=harness_env(job_base),
        capture_output=True,
        text=True,
        timeout=60,
    )
    elapsed = time.monotonic() - t0
    assert proc.returncode == 124
    assert "timed out after 4 s: killing the guest" in proc.stderr
    assert 4 <= elapsed < 12
    assert_nothing_left(job_base)
    assert list(job_base.iterdir()) == []


def _start_and_wait_ready(job_base: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [*VCAN_RUN, "--", "sh", "-c", "echo ready; exec sleep 60"],
        env=harness_env(job_base),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline() == "ready\n"
    assert processes_mentioning(str(job_base)), "no guest found before the signal"
    return proc


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_to_harness_kills_the_guest(job_base, signum):
    proc = _start_and_wait_ready(job_base)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=15)
    assert proc.returncode == 128 + signum
    assert f"stopped by {signal.Signals(signum).name}: " in err
    assert_nothing_left(job_base)
    assert list(job_base.iterdir()) == []


def test_sigkill_of_harness_takes_the_guest_down(job_base):
    # The harness cannot clean up after SIGKILL; the guest still must not outlive it.
    proc = _start_and_wait_ready(job_base)
    proc.kill()
    proc.wait(timeout=5)
    assert_nothing_left(job_base, deadline_s=10.0)
