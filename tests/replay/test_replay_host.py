"""Replay (issue 21) on the host: a run recorded by the real loop, re-simulated from its
replay record, equals the recorded trace and sent frames bit for bit; a changed record
byte, another config or a missing record are reported.

The python-can path runs under a manual clock (deterministic: commands, a command
timeout, PlantControl SetGrade and Pause/Resume, an overrun whose skipped deadlines the
next cycle catches up with, and the "catch-up" policy); the raw path runs in real time
over an AF_UNIX pair with a peer process that stops the plant process (SIGSTOP) to make
it skip deadlines.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap

import cantools
import numpy as np
import pytest
from crccheck.crc import Crc8SaeJ1850

from bevhil.config import Config
from bevhil.config.load import with_overrides
from bevhil.node.quantities import ControlCommand
from bevhil.replay import record as rr
from bevhil.replay.engine import Replay, run_replay
from bevhil.replay.load import ReplayError, load_record
from bevhil.rt import rawio
from bevhil.rt.clock import ManualClock
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.rt.recorder import Recorder
from bevhil.rt.timing import read_timing
from tests.rt.conftest import DBC_PATH, FakeBus

DB = cantools.database.load_file(DBC_PATH)


def command(counter: int, torque: float) -> bytes:
    data = bytearray(DB.encode_message("MotorCommand", {
        "TorqueRequest": torque, "SpeedRequest": 0, "ControlMode": 1, "Enable": 1,
        "AliveCounter": counter % 16, "Checksum": 0}))
    data[7] = Crc8SaeJ1850.calc(bytes(data[:7]))
    return bytes(data)


def control(action: ControlCommand, grade_pct: float = 0.0) -> bytes:
    return DB.encode_message("PlantControl", {"Command": int(action), "GradeValue": grade_pct,
                                              "SOCValue": 0.0})


def record_manual(run_dir, policy="skip", seconds=3.0, can_log="can.blf", faults=None):
    """A python-can run under a manual clock; returns the LoopResult. *faults*: a fault
    scenario TOML (``faults.scenario``)."""
    extra = {"faults": {"scenario": str(faults)}} if faults else {}
    cfg = with_overrides(Config(), control={"plant_control_enabled": True},
                         loop={"overrun_policy": policy}, **extra)
    bus = FakeBus()
    clock = ManualClock(250.0)
    rec = Recorder(run_dir, can_log=can_log, period_s=1e-3)
    n = [0]

    def hook(loop):
        k = loop.sched.k
        if k % 10 == 3 and not 1200 <= k < 1500:  # 300 ms of silence: the timeout
            bus.inject(0x100, command(n[0], 40.0 + 0.01 * k))
            n[0] += 1
        if k == 400:
            bus.inject(0x180, control(ControlCommand.SET_GRADE, 5.0))
        if k == 900:
            bus.inject(0x180, control(ControlCommand.PAUSE))
        if k == 950:
            bus.inject(0x180, control(ControlCommand.RESUME))
        if k in (600, 2100):  # overruns: deadlines skipped (or caught up)
            clock.advance(4.3e-3)
        clock.advance(2e-6 * (k % 7))  # some compute time, so wake times vary

    loop = HilLoop(cfg, bus, clock=clock, recorder=rec, duration_s=seconds, on_cycle=hook,
                   realtime=RealtimeRequest(freeze_gc=False, switch_interval_s=None))
    bus.loop = loop
    try:
        return loop.run()
    finally:
        bus.shutdown()


@pytest.fixture(scope="module")
def manual_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay") / "run"
    res = record_manual(d)
    return d, res


def test_python_can_run_replays_bit_for_bit(manual_run, tmp_path):
    d, res = manual_run
    assert res.skipped >= 8 and res.overruns >= 2  # catch-up steps in the record
    assert res.control_applied["SET_GRADE"] == 1 and res.control_applied["PAUSE"] == 1
    rp, out, cmp = run_replay(d, out=tmp_path / "out")
    assert cmp.identical, cmp.divergence and cmp.divergence.text()
    assert cmp.trace_rows[0] == cmp.trace_rows[1] == 300
    assert cmp.frames[0] == cmp.frames[1] == res.tx_frames
    assert rp.initial_diffs == []
    names = [e for ev in out.events for e in ev["events"]]
    assert "timeout" in names and "recovered" in names and "control:SET_GRADE" in names
    # the timeout came where the recording logged it: 100 ms after the last command
    (to,) = [ev["cycle"] for ev in out.events if "timeout" in ev["events"]]
    assert 1290 <= to <= 1310
    summary = json.loads((tmp_path / "out" / "replay.json").read_text())
    assert summary["comparison"]["identical"] is True
    # the replay's trace.csv is the recorded trace.csv, text for text
    assert (tmp_path / "out" / "trace.csv").read_text() == (d / "trace.csv").read_text()


def test_catch_up_policy_replays_bit_for_bit(tmp_path):
    d = tmp_path / "run"
    res = record_manual(d, policy="catch-up", seconds=2.5)
    assert res.overruns >= 2 and res.skipped == 0
    _, _, cmp = run_replay(d)
    assert cmp.identical, cmp.divergence and cmp.divergence.text()


@pytest.mark.parametrize("can_log", ["can.csv", "can.mf4"])
def test_the_sent_frames_are_compared_in_any_can_log_format(can_log, tmp_path):
    # python-can's CSV keeps no direction (every frame reads as received); an MF4 is
    # written at close from its spool: both still give the plant's frames in order
    record_manual(tmp_path / "run", seconds=0.8, can_log=can_log)
    _, _, cmp = run_replay(tmp_path / "run")
    assert cmp.identical and cmp.frames[0] == cmp.frames[1] > 200


def test_stepping_from_python_gives_the_same_bits(manual_run):
    d, _ = manual_run
    whole = Replay(d)
    whole.run()
    stepped = Replay(d)
    states = []
    for st in stepped:
        if st.events:
            states.append((st.k, st.events, st.state))
    assert np.array_equal(stepped.plant.buf.view(np.uint64), whole.plant.buf.view(np.uint64))
    assert np.array_equal(stepped.node.s.view(np.uint64), whole.node.s.view(np.uint64))
    # a test can stop at the cycle where the timeout began
    ks = [k for k, ev, _ in states if "timeout" in ev]
    assert len(ks) == 1
    st = Replay(d).until(lambda s: "timeout" in s.events)
    assert st.k == ks[0] and st.state == "SAFE_STATE"
    st = Replay(d).seek(ks[0] - 1)
    assert st.state == "RUNNING" and st.k in (ks[0] - 1, ks[0])


def test_a_changed_recorded_config_is_reported(manual_run, tmp_path):
    d, _ = manual_run
    c = tmp_path / "c"
    shutil.copytree(d, c)
    p = c / "replay" / "config.toml"
    text = p.read_text()
    assert "mass_kg = " in text
    lines = [ln if not ln.startswith("mass_kg = ") else "mass_kg = 1400.0"
             for ln in text.splitlines()]
    p.write_text("\n".join(lines) + "\n")
    _, _, cmp = run_replay(c)
    assert not cmp.identical
    assert any("config.toml changed since the run" in n for n in cmp.notes)
    assert cmp.divergence.what == "initial"  # the plant's parameters differ from the start
    assert cmp.trace_divergence is not None and cmp.trace_divergence.signal != "t_s"


def _changed_copy(src, dst):
    shutil.copytree(src, dst)
    head, frames = rr.read_binary(dst / rr.FRAMES_FILE, rr.FORMATS[rr.FRAMES_FILE],
                                  rr.FRAME_DTYPE)
    frames = frames.copy()
    cmds = np.nonzero(frames["id"] == 0x100)[0]
    cmd = cmds[len(cmds) // 5]  # well into Running (a frame that only counts towards
    # leaving SafeState would change nothing the plant does)
    data = bytearray(frames["data"][cmd, :8].tobytes())
    data[0] ^= 0x40  # TorqueRequest's low byte: another torque, checksum made valid again
    data[7] = Crc8SaeJ1850.calc(bytes(data[:7]))
    frames["data"][cmd, :8] = np.frombuffer(bytes(data), np.uint8)
    raw = (dst / rr.FRAMES_FILE).read_bytes()[:rr.HEADER_SIZE]
    (dst / rr.FRAMES_FILE).write_bytes(raw + frames.tobytes())
    return int(frames["cycle"][cmd])


def test_one_changed_rx_byte_is_a_divergence_at_its_cycle(manual_run, tmp_path):
    d, _ = manual_run
    k = _changed_copy(d, tmp_path / "changed")
    _, _, cmp = run_replay(tmp_path / "changed")
    assert not cmp.identical
    div = cmp.divergence
    assert k <= div.k <= k + 10, div.text()  # the trace row or status frame after it
    assert div.what in ("trace", "can") and div.recorded != div.replayed
    # before the changed frame every bit is the same
    assert cmp.trace_divergence.k >= k and (cmp.can_divergence is None or cmp.can_divergence.k >= k)
    assert "first divergence" in div.text() and f"cycle {div.k}" in div.text()


def test_cli_exit_codes_and_lines(manual_run, tmp_path, capsys):
    from bevhil.cli import main

    d, _ = manual_run
    assert main(["replay", str(d), "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert "identical:" in out and "x real time" in out
    _changed_copy(d, tmp_path / "changed")
    assert main(["replay", str(tmp_path / "changed"), "--out", str(tmp_path / "b")]) == 1
    assert "DIVERGED: first divergence" in capsys.readouterr().out


def test_what_if_another_plant(manual_run, tmp_path):
    d, _ = manual_run
    from bevhil.config.load import to_dict
    from bevhil.replay.capture import config_toml

    weak = with_overrides(Config(), battery={"cells_parallel": 4}, vehicle={"gear_ratio": 7.0})
    p = tmp_path / "weak.toml"
    p.write_text(config_toml(weak))
    rp, res, cmp = run_replay(d, out=tmp_path / "w", config=str(p))
    assert rp.what_if and not cmp.identical
    assert cmp.divergence.what in ("trace", "can")
    assert (tmp_path / "w" / "fig.png").stat().st_size > 10_000
    # the same commands reached the plant: PlantControl was still enabled (the node's
    # sections are the recorded ones) and the timeout came at the same cycle
    names = [e for ev in res.events for e in ev["events"]]
    assert "control:SET_GRADE" in names
    assert to_dict(rp.cfg)["battery"]["cells_parallel"] == 4


def test_a_run_without_the_record_is_one_line(manual_run, tmp_path):
    d, _ = manual_run
    old = tmp_path / "old"
    shutil.copytree(d, old)
    shutil.rmtree(old / "replay")
    with pytest.raises(ReplayError) as exc:
        load_record(old)
    msg = str(exc.value)
    assert "replay/record.json" in msg and "older" in msg and "\n" not in msg


PEER = textwrap.dedent(r"""
    import os, signal, socket, sys, time
    import cantools
    from crccheck.crc import Crc8SaeJ1850
    from bevhil.rt.rawio import pack_frame
    fd, dbc, plant_pid, seconds = int(sys.argv[1]), sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    db = cantools.database.load_file(dbc)
    sock = socket.socket(fileno=fd)
    def command(counter, torque):
        data = bytearray(db.encode_message("MotorCommand", {"TorqueRequest": torque,
            "SpeedRequest": 0, "ControlMode": 1, "Enable": 1, "AliveCounter": counter % 16,
            "Checksum": 0}))
        data[7] = Crc8SaeJ1850.calc(bytes(data[:7]))
        return bytes(data)
    def send(rec):
        try:
            sock.send(rec, socket.MSG_DONTWAIT)
        except BlockingIOError:
            pass
    print("ready", flush=True)
    t0 = time.monotonic()
    due, n, stopped, ctl = t0, 0, 0, False
    while (t := time.monotonic() - t0) < seconds:
        if not 0.8 <= t < 1.1:  # 300 ms of silence: the command timeout
            send(pack_frame(0x100, command(n, 50.0 + 10.0 * t)))
            n += 1
        if t > 0.5 and not ctl:
            send(pack_frame(0x180, db.encode_message("PlantControl", {"Command": 1,
                 "GradeValue": 4.0, "SOCValue": 0.0})))
            ctl = True
        if t > 1.5 + 0.4 * stopped and stopped < 2:  # the plant stopped for 25 ms: skips
            os.kill(plant_pid, signal.SIGSTOP)
            time.sleep(0.025)
            os.kill(plant_pid, signal.SIGCONT)
            stopped += 1
        due += 0.01
        while time.monotonic() < due:
            try:
                sock.recv(72, socket.MSG_DONTWAIT)
            except BlockingIOError:
                time.sleep(0.0005)
    print(n, flush=True)
""")


@pytest.mark.slow
def test_raw_path_run_replays_bit_for_bit(tmp_path):
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    cfg = with_overrides(Config(), control={"plant_control_enabled": True})
    d = tmp_path / "raw"
    rec = Recorder(d, can_log="can.blf", period_s=1e-3)
    loop = HilLoop(cfg, rawio.RawSocket.from_socket(a, "pair0"), recorder=rec, duration_s=2.6,
                   realtime=RealtimeRequest(freeze_gc=False))
    assert loop.raw
    loop.prepare()
    peer = subprocess.Popen([sys.executable, "-c", PEER, str(b.fileno()), str(DBC_PATH),
                             str(os.getpid()), "2.7"], pass_fds=(b.fileno(),),
                            stdout=subprocess.PIPE, text=True)
    b.close()
    try:
        assert peer.stdout.readline() == "ready\n"
        res = loop.run()
        peer.communicate(timeout=30)
    finally:
        a.close()
    assert res.control_applied["SET_GRADE"] == 1
    assert res.skipped > 0  # the stops made the loop skip deadlines (and catch up)
    assert res.command_reasons["OK"] > 100
    rp, out, cmp = run_replay(d, out=tmp_path / "out")
    assert cmp.identical, cmp.divergence and cmp.divergence.text()
    assert cmp.frames[0] == cmp.frames[1] > 600
    names = [e for ev in out.events for e in ev["events"]]
    assert "timeout" in names and "control:SET_GRADE" in names
    rec_ = load_record(d)
    # every dropped deadline is in timing.bin (the last row also holds those a stall dropped
    # at the very end, which no cycle follows: the replay has nothing to step for them)
    _, rows = read_timing(d / "timing.bin")
    assert rows[:, 7].sum() == res.skipped
    assert rec_.skipped.sum() == res.skipped - int(rows[-1, 7])


@pytest.mark.parametrize("interface", ["virtual", "pair"])
def test_a_harness_run_in_real_time_replays_bit_for_bit(interface, tmp_path):
    """The pytest plugin's harness: the real plant in real time (python-can path on a
    virtual bus, or the raw path over an AF_UNIX pair), a time-indexed road, commands, a
    PlantControl SetGrade and a command timeout."""
    import time

    from bevhil.testing.harness import PlantHarness

    with PlantHarness(interface=interface, scenario="hill-up", record_dir=tmp_path / "run") as h:
        h.wait_for(lambda hh: hh.status("BatteryStatus") is not None, 10.0, "BatteryStatus")
        h.hold_command(torque_nm=70.0, duration_s=0.6)
        h.set_grade(6.0)
        h.hold_command(torque_nm=90.0, duration_s=0.3)
        time.sleep(0.3)  # silence: SafeState
        h.hold_command(torque_nm=30.0, duration_s=0.3)
        res = h.stop()
    assert res.control_applied["SET_GRADE"] == 1
    rp, out, cmp = run_replay(tmp_path / "run")
    assert cmp.identical, cmp.divergence and cmp.divergence.text()
    assert rp.record.record["terrain"]["name"] == "hill-up"
    names = [e for ev in out.events for e in ev["events"]]
    assert "timeout" in names and "control:SET_GRADE" in names


def test_a_failed_send_is_replayed(tmp_path):
    """A PlantStatus that could not be sent hands its latched flags (here Overrun) to the
    next one: the record keeps the failure, the replay applies it at its cycle."""
    import can

    class FailingBus(FakeBus):
        def send(self, msg, timeout=None):
            if msg.arbitration_id == 0x310 and self.loop.sched.k == 604:
                raise can.CanError("transmit buffer full")
            super().send(msg, timeout)

    cfg = with_overrides(Config(), loop={"command_timeout_s": 10.0})
    bus = FailingBus()
    clock = ManualClock(10.0)
    d = tmp_path / "run"

    def hook(loop):
        if loop.sched.k == 600:
            clock.advance(1.5e-3)  # an overrun: PlantStatus 604 carries Overrun

    loop = HilLoop(cfg, bus, clock=clock, recorder=Recorder(d, period_s=1e-3), duration_s=1.0,
                   on_cycle=hook, realtime=RealtimeRequest(freeze_gc=False,
                                                           switch_interval_s=None))
    bus.loop = loop
    res = loop.run()
    bus.shutdown()
    assert res.tx_errors == 1
    rec = load_record(d)
    assert rec.failed.shape[0] == 1 and int(rec.failed["cycle"][0]) == 604
    _, _, cmp = run_replay(d)
    assert cmp.identical, cmp.divergence and cmp.divergence.text()
    # identical means PlantStatus 704 carried the Overrun of the one that failed. Without
    # the failure in the record the replay takes the frame of 604 for one the bench sent
    shutil.copytree(d, tmp_path / "nofail")
    p = tmp_path / "nofail" / rr.FRAMES_FILE
    _, frames = rr.read_binary(p, rr.FORMATS[rr.FRAMES_FILE], rr.FRAME_DTYPE)
    kept = frames[frames["kind"] == rr.KIND_RX]
    p.write_bytes(p.read_bytes()[:rr.HEADER_SIZE] + kept.tobytes())
    _, _, cmp2 = run_replay(tmp_path / "nofail")
    assert cmp2.divergence.k == 604 and cmp2.divergence.what == "can", cmp2.divergence.text()


def test_a_fault_scenario_replays_bit_for_bit(tmp_path):
    """Faults of a scenario wait in the table before the first cycle; one starts inside
    the overrun's skipped deadlines (it begins at the next executed cycle)."""
    sc = tmp_path / "faults.toml"
    sc.write_text('[[fault]]\nat = 0.5\nduration = 0.4\nkind = "stuck"\n'
                  'message = "BatteryStatus"\nsignal = "SOC"\nvalue = 50.0\n'
                  '[[fault]]\nat = 0.602\nduration = 0.5\nkind = "motor_derate"\n'
                  'current_a = 15.0\n')
    res = record_manual(tmp_path / "run", seconds=1.5, faults=sc)
    assert len(res.faults) == 2 and all(f["applied_s"] is not None for f in res.faults)
    rp, _, cmp = run_replay(tmp_path / "run")
    assert rp.faults_loaded == 2
    assert cmp.identical, cmp.divergence and cmp.divergence.text()


@pytest.mark.parametrize("interface", ["virtual", "pair"])
def test_a_run_with_injected_faults_replays_bit_for_bit(interface, tmp_path):
    """The real fault engine through the harness: a BatteryStatus dropout with a duration,
    a stuck SOC cleared by the test, a plant fault (motor derating); the replay re-applies
    each at its recorded cycles and is identical; without them it is not."""
    from bevhil.testing.harness import PlantHarness

    with PlantHarness(interface=interface, record_dir=tmp_path / "run") as h:
        h.wait_for(lambda hh: hh.status("BatteryStatus") is not None, 10.0, "BatteryStatus")
        with h.fault("stop", message="BatteryStatus", duration_s=0.1):
            h.hold_command(torque_nm=40.0, duration_s=0.2)
        stuck = h.fault("stuck", message="BatteryStatus", signal="SOC", value=50.0)
        h.hold_command(torque_nm=60.0, duration_s=0.2)
        stuck.clear()
        with h.fault("motor_derate", current_a=20.0):
            h.hold_command(torque_nm=80.0, duration_s=0.3)
        h.hold_command(torque_nm=20.0, duration_s=0.1)
        h.stop()
    rp, res, cmp = run_replay(tmp_path / "run")
    assert rp.faults_loaded == 3
    assert cmp.identical, cmp.divergence and cmp.divergence.text()
    # the same run with its fault events removed diverges where the first fault began
    (k_on,) = [f["cycle"] for f in rp.faults if f["event"] == "applied" and f["kind"] == "stop"]
    # a test or a notebook stops at the cycle where the fault began
    st = Replay(tmp_path / "run").until(lambda s: "fault" in s.events)
    assert st.k == k_on
    bare = tmp_path / "bare"
    shutil.copytree(tmp_path / "run", bare)
    lines = (bare / "events.jsonl").read_text().splitlines()
    kept = [ln for ln in lines if "fault" not in json.loads(ln)]
    assert len(kept) < len(lines)
    (bare / "events.jsonl").write_text("".join(ln + "\n" for ln in kept))
    _, _, cmp2 = run_replay(bare)
    assert not cmp2.identical and cmp2.can_divergence.k >= k_on, cmp2.divergence.text()
