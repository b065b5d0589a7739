"""Runs inside the systemd guest (as root, the guest's /usr/bin/python3, stdlib only):
installs bevhil the README's way, drives ``bevhil@bench`` through systemd, and writes
what systemd, the kernel and bevhil reported to ``JOB/results.json``. It asserts nothing:
tests/systemd/test_bench_unit.py asserts on the results on the host.

    python3 guest_checks.py JOB     (JOB: params.json and ecu.log in, results out)
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

UNIT = "bevhil@bench.service"
VENV = "/opt/bevhil/venv"
SHOW = ("ActiveState", "SubState", "Result", "StatusText", "MainPID", "NRestarts",
        "ExecMainStatus", "ExecMainCode", "WatchdogUSec", "TimeoutStopUSec",
        "ExecMainStartTimestampMonotonic", "ExecMainExitTimestampMonotonic",
        "ActiveEnterTimestampMonotonic", "ActiveExitTimestampMonotonic",
        "InactiveEnterTimestampMonotonic", "InactiveExitTimestampMonotonic",
        "KillMode", "CPUSchedulingPolicy", "CPUSchedulingPriority", "CPUAffinity",
        "LimitMEMLOCK", "LimitRTPRIO", "User", "NoNewPrivileges", "ProtectSystem",
        "ProtectHome", "PrivateTmp", "PrivateDevices", "CapabilityBoundingSet",
        "RestrictAddressFamilies", "SystemCallFilter", "ProtectKernelModules",
        "ExecStartPre")


def sh(*argv: str, timeout: float = 120.0) -> dict:
    """Run argv; its exit status, output and the monotonic times around it."""
    t0 = time.monotonic()
    try:
        p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
        rc, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        rc, out, err = "timeout", str(exc.stdout or ""), str(exc.stderr or "")
    except OSError as exc:
        rc, out, err = "oserror", "", str(exc)
    return {"argv": list(argv), "rc": rc, "out": out, "err": err, "t0": t0,
            "t1": time.monotonic()}


def show(unit: str = UNIT, props=SHOW) -> dict:
    out = sh("systemctl", "show", unit, "-p", ",".join(props))["out"]
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


def wait_for(pred, timeout: float, step: float = 0.2):
    end = time.monotonic() + timeout
    while True:
        value = pred()
        if value or time.monotonic() > end:
            return value
        time.sleep(step)


def read(path: str) -> str | None:
    try:
        return Path(path).read_text(errors="replace")
    except OSError as exc:
        return f"<{exc}>"


def process_facts(pid: str) -> dict:
    """What the kernel says about the loop process (the unit's main process)."""
    facts = {"pid": pid}
    for name in ("sched", "status", "limits", "cmdline"):
        facts[name] = read(f"/proc/{pid}/{name}")
    facts["chrt"] = sh("chrt", "-p", pid)
    facts["taskset"] = sh("taskset", "-cp", pid)
    facts["threads"] = sh("ps", "-L", "-o", "tid,cls,rtprio,psr,comm", "-p", pid)
    facts["children"] = sh("ps", "--ppid", pid, "-o", "pid,cls,rtprio,psr,comm")
    return facts


def main(job: Path) -> int:
    (job / "started").write_text(f"{time.time():.6f}")
    params = json.loads((job / "params.json").read_text())
    r: dict = {"params": params, "t_begin": time.monotonic()}
    out = job / "results.json"

    def save():
        out.write_text(json.dumps(r, indent=1))

    r["guest"] = {"pid1": read("/proc/1/comm").strip(), "uname": os.uname().release,
                  "nproc": os.cpu_count(), "system": sh("systemctl", "is-system-running"),
                  "seccomp_actions": read("/proc/sys/kernel/seccomp/actions_avail"),
                  "config_sched_debug": os.path.exists("/proc/sched_debug")
                  or os.path.exists("/sys/kernel/debug/sched")}

    # 1. The README's bench section: install-systemd into the booted system.
    checkout = Path(__file__).resolve().parents[2]
    if any(checkout.is_relative_to(p) for p in ("/tmp", "/var/tmp", "/home", "/root")):
        # The test's own set-up, not the bench's: bevhil is installed editable from this
        # checkout, which PrivateTmp=/ProtectHome= would hide from the unit (a bench
        # installs it from a wheel into /opt). systemd mounts deeper binds after those.
        d = Path(f"/etc/systemd/system/{UNIT}.d")
        d.mkdir(parents=True, exist_ok=True)
        (d / "checkout.conf").write_text(f"[Service]\nBindReadOnlyPaths={checkout}\n")
        r["checkout_dropin"] = f"BindReadOnlyPaths={checkout}"
    if (os.cpu_count() or 1) < 2:
        # docs/deployment.md: "override the setting per bench in a drop-in". A
        # uniprocessor guest has no CPU 1. (install-systemd's daemon-reload reads it.)
        d = Path(f"/etc/systemd/system/{UNIT}.d")
        d.mkdir(parents=True, exist_ok=True)
        (d / "cpu.conf").write_text("[Service]\nCPUAffinity=0\n")
        r["cpu_dropin"] = "CPUAffinity=0"
    r["install"] = sh(f"{VENV}/bin/bevhil", "install-systemd", "--venv", VENV,
                      "--config-name", "bench", "--interface", "vcan0")
    r["user"] = sh("getent", "passwd", "bevhil")
    # docs/deployment.md step 3, "edit /etc/bevhil/bench.toml for the bench": lock memory.
    cfg = Path("/etc/bevhil/bench.toml")
    text = cfg.read_text()
    cfg.write_text(re.sub(r"(?m)^lock_memory = false", "lock_memory = true", text))
    r["config_edit"] = text != cfg.read_text()
    # (`bevhil check-config` is the unit's ExecStartPre: its exit status is checked there)
    seed = job / "numba-seed"
    if seed.is_dir():  # kernels the host compiled from the same sources at the same paths
        cache = Path("/var/cache/bevhil/bench/numba")
        cache.mkdir(parents=True)
        r["numba_seed"] = sh("cp", "-a", str(seed), str(cache / params["numba_dir"]))
        sh("chown", "-R", "bevhil:bevhil", "/var/cache/bevhil/bench")
    # modules-load.d/bevhil.conf is read at boot; it was installed after that boot step.
    r["modules_load"] = sh("systemctl", "restart", "systemd-modules-load.service")
    r["modules"] = {m: os.path.isdir(f"/sys/module/{m}") for m in ("can", "can_raw", "vcan")}
    r["vcan0_before_networkd"] = os.path.exists("/sys/class/net/vcan0")
    r["networkd"] = sh("systemctl", "enable", "--now", "systemd-networkd")
    save()

    candump = subprocess.Popen(["candump", "-L", "any"], stdout=open(job / "candump.log", "w"),
                               stderr=subprocess.DEVNULL)
    # 2. Start (the README: enable --now): returns only once READY=1 came.
    r["show_before"] = show()
    r["status_texts"] = []
    sampling = threading.Event()

    def sample_status():  # STATUS= as systemd shows it, every 0.3 s until the stop
        while not sampling.wait(0.3):
            text = show(props=("StatusText",)).get("StatusText", "")
            r["status_texts"].append([time.monotonic(), text])

    sampler = threading.Thread(target=sample_status, daemon=True)
    sampler.start()
    r["start"] = sh("systemctl", "enable", "--now", UNIT, timeout=400)
    r["show_started"] = show()
    r["networkd_units"] = {u: show(u, ("ActiveState", "Result", "ActiveEnterTimestampMonotonic",
                                       "InactiveExitTimestampMonotonic"))
                           for u in ("systemd-networkd.service",
                                     "systemd-networkd-wait-online@vcan0.service",
                                     "sys-subsystem-net-devices-vcan0.device")}
    r["networkctl"] = sh("networkctl", "status", "--no-pager", "vcan0")
    r["ip_link"] = sh("ip", "-details", "link", "show", "vcan0")
    time.sleep(1.5)  # a STATUS= line or two before the ECU speaks
    pid = r["show_started"].get("MainPID", "0")
    r["process"] = process_facts(pid)
    save()

    # 3. An external ECU: can-utils' canplayer replays a log of MotorCommands 10 ms apart,
    # from one process, as a bench replays a recorded ECU. (cansend, a process per frame,
    # took 40-100 ms a frame in this guest on a slow host: the plant went in and out of
    # SafeState on the 100-ms command timeout, and the 1-s STATUS= lines missed Running.)
    r["canplayer"] = sh("canplayer", "-I", str(job / "ecu.log"), timeout=120)
    time.sleep(1.5)
    r["show_after_ecu"] = show()

    # 4. A stalled loop: SIGSTOP of the main process; the watchdog kills and restarts it.
    r["runs_before_stall"] = sorted(os.listdir("/var/lib/bevhil/bench"))
    r["stall"] = sh("systemctl", "kill", "--kill-who=main", "--signal=SIGSTOP", UNIT)

    def restarted():
        s = show()
        return s if (s.get("NRestarts") == "1" and s.get("ActiveState") == "active"
                     and s.get("MainPID") not in ("0", pid)) else None

    r["show_restarted"] = wait_for(restarted, 120.0, 0.5) or show()
    r["t_restarted"] = time.monotonic()
    r["runs_after_restart"] = sorted(os.listdir("/var/lib/bevhil/bench"))
    time.sleep(1.0)
    save()

    # 5. Stop: exit 0 with a complete recording, within TimeoutStopSec.
    r["stop"] = sh("systemctl", "stop", UNIT, timeout=120)
    r["show_stopped"] = show()  # enabled, so still loaded: its last exit status
    sampling.set()
    sampler.join(5)
    candump.send_signal(signal.SIGINT)
    candump.wait(10)
    r["journal"] = sh("journalctl", "-b", "-u", UNIT, "-o", "json", "--no-pager")["out"]
    r["journal_warnings"] = sh("journalctl", "-b", "-p", "warning", "-o", "short-monotonic",
                               "--no-pager")["out"]
    sh("sh", "-c", f"journalctl -b -o short-monotonic --no-pager > {job}/journal.txt")
    r["copy_runs"] = sh("cp", "-a", "/var/lib/bevhil", str(job / "var-lib-bevhil"))
    r["t_end"] = time.monotonic()
    save()
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
