"""Bus faults (issue 7 section 3) on a vcan interface of their own, ``vcan1``, created
here so the other tests keep vcan0: while ``bevhil run`` runs, the interface goes down and
up, is deleted and created again, and its transmit path returns ENOBUFS.

The plant must keep integrating in its safe state, log the fault once per change, show it
in PlantStatus (SafeState with CommandTimeout: the command stream is lost), open the bus
again, count send errors by errno without ever stopping, keep its CAN log readable, and
exit 0 on SIGTERM.

ENOBUFS on vcan: vcan has no transmit queue of its own (``txqueuelen 1`` changes
nothing, the frame is looped back at once), so a token-bucket qdisc (``tc qdisc ... tbf``,
8 kbit/s, a 32-byte queue) stands in for a controller's full transmit queue: the kernel
then drops frames at the qdisc and ``send`` returns ENOBUFS, as on real CAN hardware.
"""

from __future__ import annotations

import errno
import os
import platform
import re
import subprocess
import time
from pathlib import Path

import can
import numpy as np
import pytest

from bevhil.rt.timing import TIMING_COLUMNS, read_timing

pytestmark = pytest.mark.vcan

IFACE = "vcan1"
TORQUE = 50.0


TBF = "tbf rate 8kbit burst 16 limit 32"  # about 60 frames/s, a queue of two frames


def sh(cmd: str) -> subprocess.CompletedProcess:
    r = subprocess.run(cmd, shell=True, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, f"{cmd}: {r.stderr.strip()}"
    return r


def _skip_or_fail(reason: str):
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        pytest.fail(f"{reason}; CI=true, so this is a failure, not a skip", pytrace=False)
    pytest.skip(reason)


@pytest.fixture
def vcan1():
    r = subprocess.run(f"ip link add dev {IFACE} type vcan && ip link set {IFACE} up",
                       shell=True, capture_output=True, text=True)
    if r.returncode != 0:
        _skip_or_fail(f"cannot create {IFACE} (needs CAP_NET_ADMIN): {r.stderr.strip()}")
    yield IFACE
    subprocess.run(f"ip link del {IFACE}", shell=True, capture_output=True)


@pytest.fixture
def tbf_available(vcan1):
    """The tbf qdisc works on vcan1: modprobe, else insmod from UML's module tree (the
    harness loads only the CAN modules into its guest)."""
    if subprocess.run(["modprobe", "-q", "sch_tbf"], capture_output=True).returncode:
        rel = platform.release()
        uml_modules = os.environ.get("BEVHIL_UML_MODULES", "/usr/lib/uml/modules")
        for base in (Path(uml_modules, rel), Path("/lib/modules", rel)):
            kos = sorted(base.rglob("sch_tbf.ko*")) if base.is_dir() else []
            if kos:
                subprocess.run(["insmod", str(kos[0])], capture_output=True)
                break
    r = subprocess.run(f"tc qdisc add dev {vcan1} root {TBF} && tc qdisc del dev {vcan1} "
                       f"root", shell=True, capture_output=True, text=True)
    if r.returncode != 0:
        _skip_or_fail(f"tc qdisc tbf on {vcan1}: {r.stderr.strip() or 'tc missing'}")
    return vcan1


def _running_again(obs, since: int, what: str):
    """After a fault: CommandTimeout shown, then Running with the timeout cleared."""
    def ok(ps):
        t = [i for i, f in enumerate(ps) if f["CommandTimeout"] == 1]
        return bool(t) and any(f["PlantState"] == 2 and f["CommandTimeout"] == 0
                               for f in ps[t[0]:])
    return obs.wait_for(f"CommandTimeout then Running again after {what}", ok, 60.0, since)


def test_interface_down_and_deleted_while_the_plant_runs(
        vcan1, start_plant, start_ecu, observe):
    obs = observe(vcan1)
    plant = start_plant(vcan1)
    plant.wait_up(obs)
    ecu = start_ecu(vcan1, TORQUE)
    obs.wait_running(120.0, since=len(obs.frames), sim_s=0.3)

    # 1. down for 0.6 s, then up: the plant's socket survives, it sends again at once
    mark = len(obs.frames)
    sh(f"ip link set {vcan1} down")
    time.sleep(0.6)
    sh(f"ip link set {vcan1} up")
    ps = _running_again(obs, mark, "ip link set down/up")
    assert ps[0]["PlantState"] in (2, 3)  # the first status after the fault
    assert plant.alive()

    # 2. deleted for 0.6 s, then created again: the old socket is unbound for good, the
    # plant has to open the bus again
    sh(f"ip link del {vcan1}")
    time.sleep(0.6)
    sh(f"ip link add dev {vcan1} type vcan && ip link set {vcan1} up")
    # the observer's own socket has to come back too, and frames in flight from before the
    # deletion can still reach it: wait for the plant's own word that its bus works again
    # (after a reopen), then long enough for a few PlantStatus frames on the new socket
    t_end = time.monotonic() + 60.0
    while plant.stderr().count("working again after") < 2:
        assert time.monotonic() < t_end, "the plant did not report its bus back within 60 s"
        time.sleep(0.05)
    time.sleep(0.5)
    assert plant.alive()

    summary = ecu.stop()
    assert plant.alive()
    assert plant.stop() == 0, plant.stderr()[-3000:]

    loop = plant.loop()
    err = plant.stderr()
    assert "Traceback" not in err, err[-3000:]
    # counted: (at least) two losses, down and deleted; each loss logged once, and each
    # end of one (a reopen racing an `up` by a cycle could add a third, logged as well)
    assert loop["bus_faults"] >= 2, loop
    assert len(re.findall(r"bus lost at", err)) == loop["bus_faults"], err[-3000:]
    assert len(re.findall(r"working again after", err)) == loop["bus_faults"], err[-3000:]
    # `down` sets ENETDOWN on the socket once: the next receive reports it, unless a send
    # came first in that cycle (the kernel's sock_error is taken by whichever call checks
    # it first); either way the loss is seen and the sends fail with ENETDOWN meanwhile
    tx_down = loop["tx_errors_by_errno"].get("ENETDOWN", 0)
    assert loop["bus_errors"].get("ENETDOWN", 0) >= 1 or tx_down >= 1
    # `del` first takes the device down (NETDEV_DOWN: ENETDOWN), then unregisters it
    # (NETDEV_UNREGISTER: ENODEV); whichever call of the loop runs next takes the pending
    # error: a receive (seen: {'ENETDOWN': 2} once in CI) or a send (seen: no receive error
    # at all once in CI, both losses found by sends). So each loss is checked in the log:
    # seen by a receive or a send, with one of the errors that mean the bus is gone
    lost = re.findall(r": (receive|send) failed: (.*?); bus lost at", err)
    assert len(lost) == loop["bus_faults"], err[-3000:]
    for call, text in lost:
        code = re.search(r"\[Err(?:no| Code) (\d+)\]", text)
        assert code, f"loss without an errno: {call}: {text}"
        assert int(code[1]) in (errno.ENETDOWN, errno.ENODEV, errno.ENXIO), (call, text)
    assert set(loop["bus_errors"]) <= {"ENETDOWN", "ENODEV"}, loop["bus_errors"]
    tx = loop["tx_errors_by_errno"]
    assert tx.get("ENETDOWN", 0) > 0  # sends while down
    assert tx.get("ENXIO", 0) > 0  # sends on the unbound socket after `del`
    assert loop["bus_reopens"] >= 1  # the deleted interface needed a new socket
    assert 1.0 <= loop["bus_lost_s"] <= 10.0
    assert loop["tx_errors"] == sum(tx.values())
    assert loop["nonfinite_steps"] == 0
    assert summary["sent"] > 50

    # kept integrating, in its safe state during the faults: every executed cycle is in
    # timing.bin, none was lost to the faults, and the Running stretches are separated by
    # SafeState stretches of at least the outage minus the 0.1 s timeout
    _, rows = read_timing(plant.run_dir / "timing.bin")
    col = {n: i for i, n in enumerate(TIMING_COLUMNS)}
    state = rows[:, col["state"]].astype(int)
    cycle = rows[:, col["cycle"]].astype(int)
    skipped = rows[:, col["skipped"]].astype(int)
    assert np.all(cycle[1:] - cycle[:-1] == 1 + skipped[:-1])  # no row missing
    first_run = int(np.flatnonzero(state == 2)[0])
    s, k = state[first_run:], cycle[first_run:]
    edges = np.flatnonzero(np.diff((s == 3).astype(int)) == 1) + 1  # Running -> SafeState
    spans = []  # SafeState stretches in deadline periods (UML skips cycles under load)
    for e in edges:
        end = e + int(np.argmax(s[e:] != 3)) if np.any(s[e:] != 3) else len(s) - 1
        spans.append(int(k[end] - k[e]))
    assert len([n for n in spans if n >= 400]) >= 2, spans  # >= 0.4 s at 1 kHz
    assert np.all(np.isin(s, (2, 3))), "only Running and SafeState after the start"
    assert loop["sim_time_s"] > 2.0

    # the CAN log stays readable, to the end, with frames after the interface came back
    msgs = list(can.LogReader(plant.run_dir / "can.blf"))
    assert len(msgs) == plant.meta()["recording"]["frames_logged"]
    assert plant.meta()["recording"]["dropped_frames"] == 0
    # PlantStatus as the plant logged it (in the order sent; wall-clock stamps of a log
    # are not compared with the test's clock): after the first Running, each outage shows
    # as a reported CommandTimeout followed by Running again, at least twice
    seq = [(int(f["PlantState"]), int(f["CommandTimeout"]))
           for f in (obs.codec.decode(0x310, m.data) for m in msgs if m.arbitration_id == 0x310)]
    first = seq.index((2, 0))
    recovered, in_timeout = 0, False
    for state, timeout in seq[first:]:
        if timeout:
            in_timeout = True
        elif in_timeout and state == 2:
            recovered += 1
            in_timeout = False
    runs = [(k, len(list(g))) for k, g in __import__("itertools").groupby(seq[first:])]
    assert recovered >= 2, runs


def test_enobufs_send_errors_are_counted_never_fatal(tbf_available, start_plant, start_ecu,
                                                    observe):
    iface = tbf_available
    obs = observe(iface)
    plant = start_plant(iface)
    plant.wait_up(obs)
    ecu = start_ecu(iface, TORQUE)
    obs.wait_running(120.0, since=len(obs.frames), sim_s=0.3)
    sh(f"tc qdisc add dev {iface} root {TBF}")
    time.sleep(0.5)
    stats = sh(f"tc -s qdisc show dev {iface}").stdout
    sh(f"tc qdisc del dev {iface} root")
    obs.wait_running(60.0, since=len(obs.frames), sim_s=0.3)
    summary = ecu.stop()
    assert plant.alive()
    assert plant.stop() == 0, plant.stderr()[-3000:]

    loop = plant.loop()
    err = plant.stderr()
    tx = loop["tx_errors_by_errno"]
    assert tx.get("ENOBUFS", 0) > 0, (tx, stats)
    assert loop["tx_errors"] == sum(tx.values())
    assert len(re.findall(r"ENOBUFS failures", err)) == 1, err[-3000:]  # logged once
    assert "Traceback" not in err
    assert loop["bus_faults"] == 0  # a full queue is not a lost bus
    assert loop["bus_reopens"] == 0
    assert summary["errors"].get("ENOBUFS", 0) > 0  # the ECU saw the same queue
    msgs = list(can.LogReader(plant.run_dir / "can.blf"))
    assert len(msgs) == plant.meta()["recording"]["frames_logged"]
