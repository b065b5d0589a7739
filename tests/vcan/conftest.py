"""Helpers of the plant-on-vcan tests (``test_plant_vcan*.py``): the plant as a
``bevhil run`` subprocess, the scripted ECU process (``ecu_script.py``), and an observer
that receives the plant's frames on the test's own python-can socketcan bus.

Everything here asserts behaviour, never time: inside user-mode Linux a system call costs
about 31 us and a fork about 37 ms, so waits are generous and bounded, and the time base of
an assertion is the plant's own SimTime (PlantStatus) or its timing.bin rows.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import can
import cantools
import pytest

ROOT = Path(__file__).resolve().parents[2]
DBC = ROOT / "dbc" / "bevhil.dbc"
CONFIG = ROOT / "configs" / "paper-2010.toml"
ECU_SCRIPT = Path(__file__).with_name("ecu_script.py")
#: A cold numba cache (any change to bevhil's sources) compiles every kernel: about 50 s
#: inside UML, 3 to 4 s with a warm cache.
PLANT_START_TIMEOUT_S = 300.0
PLANT_IDS = (0x200, 0x210, 0x220, 0x300, 0x310)
RUNNING, SAFE_STATE = 2, 3


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT / "src"),
                                                       env.get("PYTHONPATH")]))
    env.pop("NOTIFY_SOCKET", None)
    return env


class Observer:
    """The test's own socketcan bus: a thread collects every plant frame (kernel filters
    for the plant's status ids). Survives its interface going down or being deleted: it
    opens the bus again every 0.1 s."""

    def __init__(self, channel: str, codec):
        self.channel, self.codec = channel, codec
        self.frames: list[can.Message] = []
        self.errors = 0
        self._stop = threading.Event()
        self._bus = self._open()
        self._thread = threading.Thread(target=self._run, name=f"observer-{channel}",
                                        daemon=True)
        self._thread.start()

    def _open(self):
        return can.Bus(interface="socketcan", channel=self.channel,
                       can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                    for i in PLANT_IDS])

    def _run(self):
        while not self._stop.is_set():
            if self._bus is None:
                try:
                    socket.if_nametoindex(self.channel)  # python-can logs an ERROR else
                    self._bus = self._open()
                except (OSError, can.CanError):
                    self._stop.wait(0.1)
                    continue
            try:
                msg = self._bus.recv(0.1)
            except (OSError, can.CanError):
                self.errors += 1
                # down: the socket works again once up; deleted: it is unbound for good
                if not Path("/sys/class/net", self.channel).exists():
                    self._close()
                continue
            if msg is not None:
                self.frames.append(msg)

    def _close(self):
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def close(self):
        self._stop.set()
        self._thread.join(5.0)
        self._close()

    # ---- decoded views ----
    def decoded(self, frame_id: int, since: int = 0) -> list[dict]:
        return [self.codec.decode(frame_id, m.data) for m in self.frames[since:]
                if m.arbitration_id == frame_id]

    def plant_status(self, since: int = 0) -> list[dict]:
        return self.decoded(0x310, since)

    def wait_for(self, what: str, pred, timeout: float, since: int = 0) -> list[dict]:
        """Wait until ``pred(plant_status_frames_since)`` is true; fail naming ``what``."""
        t_end = time.monotonic() + timeout
        while True:
            ps = self.plant_status(since)
            if pred(ps):
                return ps
            if time.monotonic() > t_end:
                states = [int(f["PlantState"]) for f in ps[-10:]]
                pytest.fail(f"expected {what} within {timeout:g} s, but got "
                            f"{len(ps)} PlantStatus frames, last states {states}")
            time.sleep(0.05)

    def wait_running(self, timeout: float, since: int = 0, sim_s: float = 0.0):
        """Wait for PlantState Running held for ``sim_s`` of plant time."""
        def ok(ps):
            run = [f["SimTime"] for f in ps if f["PlantState"] == RUNNING]
            return bool(run) and run[-1] - run[0] >= sim_s
        return self.wait_for(f"PlantState Running for {sim_s:g} s of SimTime", ok, timeout,
                             since)


class PlantProc:
    """``bevhil run`` on socketcan as a subprocess, recording to ``run_dir``."""

    def __init__(self, tmp_path: Path, channel: str, extra: tuple = ()):
        self.channel = channel
        self.run_dir = tmp_path / "run"
        self.stdout_path = tmp_path / "plant.stdout"
        self.stderr_path = tmp_path / "plant.stderr"
        cmd = [sys.executable, "-m", "bevhil", "run", "--config", str(CONFIG),
               "--interface", "socketcan", "--channel", channel,
               "--record", str(self.run_dir), "--can-log", "can.blf", *extra]
        with open(self.stdout_path, "wb") as out, open(self.stderr_path, "wb") as err:
            self.proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL,
                                         stdout=out, stderr=err)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_up(self, obs: Observer) -> None:
        """Wait for the plant's first PlantStatus on ``obs`` (the loop is cycling)."""
        t_end = time.monotonic() + PLANT_START_TIMEOUT_S
        while not obs.plant_status():
            if not self.alive():
                pytest.fail(f"expected bevhil run to keep running, but it exited with "
                            f"{self.proc.returncode}: {self.stderr()[-3000:]}")
            if time.monotonic() > t_end:
                pytest.fail(f"expected a PlantStatus within {PLANT_START_TIMEOUT_S:g} s of "
                            f"starting bevhil run, but got none; stderr: "
                            f"{self.stderr()[-2000:]}")
            time.sleep(0.1)

    def stop(self, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            pytest.fail(f"expected bevhil run to stop within {timeout:g} s of SIGTERM, "
                        f"but it did not (killed); stderr: {self.stderr()[-2000:]}")

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def meta(self) -> dict:
        return json.loads((self.run_dir / "meta.json").read_text())

    def loop(self) -> dict:
        return self.meta()["loop"]


class EcuProc:
    """``ecu_script.py`` as a subprocess; :meth:`stop` returns its JSON summary."""

    def __init__(self, channel: str, torque: float, *extra: str):
        self.proc = subprocess.Popen(
            [sys.executable, str(ECU_SCRIPT), "--channel", channel, "--torque", str(torque),
             *extra], cwd=ROOT, env=_env(), stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            self.proc.kill()
            out, err = self.proc.communicate(10)
            pytest.fail(f"expected the ECU script to print 'ready', but got {line!r}; "
                        f"stderr: {err[-2000:]}")

    def stop(self) -> dict:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=30)
        assert self.proc.returncode == 0, f"ECU script exit {self.proc.returncode}: {err}"
        return json.loads(out.strip().splitlines()[-1])

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.communicate(10)


@pytest.fixture(scope="session")
def plant_codec():
    """bevhil's DBC through cantools: ``decode(frame_id, data)`` (raw enumeration values)."""
    db = cantools.database.load_file(str(DBC), strict=True)
    return types.SimpleNamespace(
        decode=lambda frame_id, data: db.decode_message(frame_id, data, decode_choices=False))


@pytest.fixture
def start_plant(tmp_path):
    """``start_plant(channel, *extra)`` -> a running :class:`PlantProc`; killed at the end
    if the test left it running."""
    procs: list[PlantProc] = []

    def start(channel: str = "vcan0", *extra: str) -> PlantProc:
        p = PlantProc(tmp_path, channel, extra)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.kill()


@pytest.fixture
def start_ecu():
    procs: list[EcuProc] = []

    def start(channel: str, torque: float, *extra: str) -> EcuProc:
        e = EcuProc(channel, torque, *extra)
        procs.append(e)
        return e

    yield start
    for e in procs:
        e.kill()


@pytest.fixture
def observe(plant_codec):
    obs: list[Observer] = []

    def start(channel: str = "vcan0") -> Observer:
        o = Observer(channel, plant_codec)
        obs.append(o)
        return o

    yield start
    for o in obs:
        o.close()

