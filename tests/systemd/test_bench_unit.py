"""``bevhil@bench`` under a real systemd (PID 1 in a user-mode Linux guest), one boot.

Each test asserts on what systemd, the guest kernel or bevhil reported during that boot
(tests/systemd/guest_checks.py collected it): ``systemctl show`` properties, the journal,
``/proc/PID``, ``chrt``/``taskset``/``ps``, the run folders under /var/lib/bevhil/bench
and a ``candump -L`` log of vcan0. Nothing here measures the plant's timing: inside UML
that describes UML (docs/vcan.md).
"""

from __future__ import annotations

import re

import cantools
import numpy as np
import pytest

from bevhil.rundir.reader import open_run
from tests.systemd.conftest import N_FRAMES, ROOT, TORQUE_NM

pytestmark = pytest.mark.systemd

RUNNING = 2
STARTUP = re.compile(r"start-up: (.+) \(monotonic (\d+\.\d+) s\)$")
STATUS = re.compile(r"(ready|running|safe_state): SOC \d+\.\d %, late max \d+\.\d{3} ms, "
                    r"overruns \d+$")


def mono(props: dict, name: str) -> float:
    """A ``*TimestampMonotonic`` property in seconds (CLOCK_MONOTONIC, like time.monotonic)."""
    return int(props[name]) / 1e6


def startup_steps(bench, pid: str) -> dict[str, float]:
    """The start-up lines of one main process: step -> monotonic time."""
    steps = {}
    for e in bench.journal():
        m = STARTUP.match(str(e.get("MESSAGE", "")))
        if m and e.get("_PID") == pid:
            steps[m.group(1).split(":")[0].split(" (")[0]] = float(m.group(2))
    return steps


def run_folders(bench) -> list:
    base = bench.guest_path("/var/lib/bevhil/bench")
    return sorted(p for p in base.iterdir() if p.is_dir() and not p.is_symlink())


def test_guest_runs_systemd_and_install_systemd_sets_up_the_bench(bench):
    r = bench.results
    assert r["guest"]["pid1"] == "systemd"
    inst = r["install"]
    assert inst["rc"] == 0, inst["err"]
    # with systemd running, install-systemd itself creates the user and reloads systemd
    assert "ran            systemd-sysusers" in inst["out"]
    assert "ran            systemctl daemon-reload" in inst["out"]
    assert "/etc/systemd/system/bevhil@bench.service.d/vcan0.conf" in inst["out"]
    assert r["user"]["rc"] == 0 and r["user"]["out"].startswith("bevhil:")
    assert bench.guest_path("/usr/local/bin/bevhil").is_symlink()


def test_vcan0_is_brought_up_by_networkd_before_the_unit_starts(bench):
    r = bench.results
    assert r["modules"] == {"can": True, "can_raw": True, "vcan": True}  # modules-load.d
    assert r["vcan0_before_networkd"] is False  # nothing but the .netdev creates it
    assert r["networkd"]["rc"] == 0, r["networkd"]["err"]
    assert "vcan" in r["ip_link"]["out"] and ",UP," in r["ip_link"]["out"]
    assert re.search(r"State: carrier \(configured\)", r["networkctl"]["out"]), r["networkctl"]["out"]
    units = r["networkd_units"]
    online = units["systemd-networkd-wait-online@vcan0.service"]
    device = units["sys-subsystem-net-devices-vcan0.device"]
    assert online["ActiveState"] == "active" and online["Result"] == "success"
    assert device["ActiveState"] == "active"
    started = mono(r["show_started"], "ExecMainStartTimestampMonotonic")
    assert 0 < mono(device, "ActiveEnterTimestampMonotonic") < started
    assert 0 < mono(online, "ActiveEnterTimestampMonotonic") < started


def test_start_returns_only_after_ready_which_follows_every_start_up_step(bench):
    r = bench.results
    start, show = r["start"], r["show_started"]
    assert start["rc"] == 0, start["err"]
    assert show["ActiveState"] == "active" and show["SubState"] == "running"
    assert "code=exited ; status=0 }" in show["ExecStartPre"]  # bevhil check-config
    steps = startup_steps(bench, show["MainPID"])
    order = ["config checked", "DBC checked against the mapping", "bus open",
             "warm-up begun", "ready"]
    assert list(steps) == order, steps
    times = [steps[s] for s in order]
    assert times == sorted(times)
    exec_start = mono(show, "ExecMainStartTimestampMonotonic")
    active = mono(show, "ActiveEnterTimestampMonotonic")  # when systemd got READY=1
    assert exec_start < times[0]
    assert times[-1] <= active <= start["t1"]  # READY after the steps, start after READY
    assert start["t0"] < exec_start


def test_status_line_shows_state_soc_and_lateness(bench):
    r = bench.results
    # "warming up" while starting, "running" with READY=1 (until the loop's first status
    # line, about a second later: a poll catches it now and then), then the loop's lines
    texts = [(t, text) for t, text in r["status_texts"]
             if text and text not in ("warming up", "running")]
    assert texts and all(STATUS.match(text) for _, text in texts), texts
    # the plant waits in SafeState for an ECU, and runs while canplayer feeds it
    ecu_t0 = r["canplayer"]["t0"]
    before = {text.split(":")[0] for t, text in texts if t < ecu_t0}
    during = {text.split(":")[0] for t, text in texts if ecu_t0 < t < r["stall"]["t0"]}
    assert "safe_state" in before and "running" in during, texts


def test_loop_runs_sched_fifo_pinned_with_locked_memory_and_hardening_on(bench):
    r = bench.results
    p, show = r["process"], r["show_started"]
    cpu = "0" if r.get("cpu_dropin") else "1"
    assert "SCHED_FIFO" in p["chrt"]["out"] and "priority: 40" in p["chrt"]["out"], p["chrt"]
    assert p["taskset"]["out"].strip().endswith(f": {cpu}"), p["taskset"]
    status = dict(line.split(":", 1) for line in p["status"].splitlines() if ":" in line)
    assert int(status["VmLck"].split()[0]) > 0  # mlockall (LimitMEMLOCK=infinity)
    assert status["Cpus_allowed_list"].strip() == cpu
    assert status["NoNewPrivs"].strip() == "1"
    assert int(status["CapEff"], 16) == 0 and int(status["CapBnd"], 16) == 0
    assert status["Seccomp"].strip() == "2"  # SystemCallFilter= is in force
    uid = int(status["Uid"].split()[0])
    assert uid != 0 and r["user"]["out"].split(":")[2] == str(uid)
    if not p["sched"].startswith("<"):  # CONFIG_SCHED_DEBUG
        assert re.search(r"^policy\s*:\s*1$", p["sched"], re.M), p["sched"]
    threads = p["threads"]["out"].splitlines()[1:]
    main = [t.split() for t in threads if t.split()[0] == show["MainPID"]]
    assert main and main[0][1:3] == ["FF", "40"], threads
    others = [t.split() for t in threads if t.split()[0] != show["MainPID"]]
    assert all(t[1] == "TS" for t in others), threads  # CPUSchedulingResetOnFork=yes
    children = [c.split() for c in p["children"]["out"].splitlines()[1:]]
    assert children and all(c[1] == "TS" for c in children), children  # the writer
    limits = p["limits"]
    assert re.search(r"Max locked memory\s+unlimited", limits)
    assert re.search(r"Max realtime priority\s+40\s+40", limits)
    for key, want in (("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"),
                      ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                      ("PrivateDevices", "yes"), ("ProtectKernelModules", "yes"),
                      ("CapabilityBoundingSet", ""), ("User", "bevhil")):
        assert show[key] == want, (key, show[key])
    assert set(show["RestrictAddressFamilies"].split()) == {"AF_CAN", "AF_UNIX", "AF_NETLINK"}
    realtime = open_run(run_folders(bench)[0]).meta["realtime"]
    assert realtime["memory_locked"] is True and realtime["scheduler"] in ("SCHED_OTHER",
                                                                          "SCHED_FIFO")


def test_canplayer_drives_the_plant_through_the_unit(bench):
    r = bench.results
    assert r["canplayer"]["rc"] == 0, r["canplayer"]["err"]
    db = cantools.database.load_file(str(ROOT / "dbc" / "bevhil.dbc"), strict=True)

    def decode(fid, data):
        return db.decode_message(fid, data, decode_choices=False)

    frames = []
    for line in bench.job.joinpath("candump.log").read_text().splitlines():
        stamp, _iface, frame = line.split()
        fid, data = frame.split("#")
        frames.append((float(stamp.strip("()")), int(fid, 16), bytes.fromhex(data)))
    commands = [f for f in frames if f[1] == 0x100]
    assert len(commands) == N_FRAMES
    t_first, t_last = commands[0][0], commands[-1][0]
    during = [decode(0x200, d) for t, i, d in frames if i == 0x200 and t_first < t <= t_last]
    status = [decode(0x310, d) for t, i, d in frames if i == 0x310 and t_first < t <= t_last]
    assert any(s["PlantState"] == RUNNING for s in status), status
    # the plant answered the ECU: positive torque (the motor's limit caps the 100 N·m asked),
    # and it echoes the alive counter of the last command
    assert max(m["MotorTorque"] for m in during) > 10.0, during[-5:]
    after = [decode(0x200, d) for t, i, d in frames if i == 0x200 and t > t_last]
    assert after[0]["CommandCounterEcho"] == (N_FRAMES - 1) % 16
    # the run (the one the watchdog ends later) recorded every command it received
    run = open_run(run_folders(bench)[0])
    assert sum(1 for m in run.frames() if m.arbitration_id == 0x100 and m.is_rx) == N_FRAMES
    trace = run.trace()
    assert np.max(trace["torque_request_nm"]) == pytest.approx(TORQUE_NM)


def test_stalled_loop_is_killed_by_the_watchdog_and_restarted(bench):
    r = bench.results
    assert r["stall"]["rc"] == 0
    restarted = r["show_restarted"]
    assert restarted["NRestarts"] == "1" and restarted["ActiveState"] == "active"
    assert restarted["MainPID"] != r["show_started"]["MainPID"]
    msgs = bench.messages()
    assert any(m.endswith("Watchdog timeout (limit 5s)!") for m in msgs), msgs[-30:]
    # SIGABRT (with SIGCONT) ends the stopped process; no SIGKILL after TimeoutStopSec
    assert any(m.endswith("Main process exited, code=killed, status=6/ABRT") for m in msgs)
    assert any("Scheduled restart job" in m for m in msgs)
    # the restart recorded into a new folder beside the stalled run's
    assert len(r["runs_after_restart"]) == len(r["runs_before_stall"]) + 1
    first, second = run_folders(bench)
    killed = open_run(first)
    assert killed.state == "writer-finished", killed.recording
    # the one loss a killed loop must leave: what it had not handed to the writer yet
    losses = killed.losses()
    assert [(x["file"], x["count"]) for x in losses] == [(None, None)], losses
    assert losses[0]["reason"].startswith("the loop's process ended without stopping")
    trace = killed.trace()
    assert len(trace["t_s"]) > 10 and np.all(np.diff(trace["t_s"]) > 0)
    assert len(killed.frames()) > 0
    latest = bench.guest_path("/var/lib/bevhil/bench/latest")
    assert latest.resolve().name == second.name


def test_stop_exits_0_with_a_complete_recording_within_timeout_stop_sec(bench):
    r = bench.results
    assert r["stop"]["rc"] == 0, r["stop"]["err"]
    s = r["show_stopped"]
    assert s["ActiveState"] == "inactive" and s["Result"] == "success"
    assert s["ExecMainStatus"] == "0" and s["ExecMainCode"] == "1"  # CLD_EXITED, 0
    assert s["TimeoutStopUSec"] == "30s"
    took = mono(s, "InactiveEnterTimestampMonotonic") - mono(s, "ActiveExitTimestampMonotonic")
    assert 0 < took < 30.0
    assert "Deactivated successfully." in [m.split(": ", 1)[-1] for m in bench.messages()]
    run = open_run(run_folders(bench)[-1])
    assert run.state == "stopped" and run.complete, run.recording
    assert run.losses() == []
