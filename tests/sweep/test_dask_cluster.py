"""The sweep on a real Dask cluster: a ``dask scheduler`` and two ``dask worker`` processes on
127.0.0.1 (no nanny, so a killed worker stays dead). One worker is killed (SIGKILL) after the
first chunk came back; the sweep still returns every row, identical to the in-process run,
and progress moves as on the local run."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from bevhil.sweep.dask_runner import run_dask  # noqa: E402
from bevhil.sweep.runner import Progress, run_local  # noqa: E402
from bevhil.sweep.spec import spec_from_dict  # noqa: E402

pytestmark = pytest.mark.slow

SPEC = {"sweep": {"base": "paper-2010.toml", "chunk_size": 2},
        "metrics": {"accel_time_limit_s": 15.0},
        "parameters": {"vehicle.gear_ratio": [6.0, 7.0, 8.0, 9.0, 10.0, 11.0],
                       "vehicle.mass_kg": [1400.0, 1600.0, 1800.0, 2000.0]}}


def _dask(*args):
    return [str(Path(sys.executable).with_name("dask")), *args]


def _wait_file(path: Path, procs, timeout=60.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        for p in procs:
            assert p.poll() is None, f"{p.args[:2]} exited with {p.returncode}"
        if path.exists() and path.stat().st_size > 0:
            try:
                return json.loads(path.read_text())
            except json.JSONDecodeError:
                pass
        time.sleep(0.1)
    raise AssertionError(f"no scheduler file {path} within {timeout} s")


class KillAfterFirst(Progress):
    """Progress that SIGKILLs ``victim`` once the first chunk is back."""

    def __init__(self, total, stream, victim):
        super().__init__(total, stream=stream, tty=False, every_s=0.0)
        self.victim = victim
        self.done_at_kill = None

    def update(self, n):
        super().update(n)
        if self.done_at_kill is None:
            self.done_at_kill = self.done
            os.kill(self.victim.pid, signal.SIGKILL)


def test_cluster_with_a_killed_worker_matches_in_process_run(tmp_path):
    spec = spec_from_dict(SPEC, "s.toml", root="configs")
    # serial, as a Dask task runs: also puts those kernels into the disk cache the workers
    # load (prange and serial agree bit for bit: test_batch.py, test_lanes.py)
    ref = run_local(spec, parallel=False)
    sched_file = tmp_path / "scheduler.json"
    logs = [open(tmp_path / f"{name}.log", "w") for name in ("scheduler", "w1", "w2")]
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    procs = []
    try:
        procs.append(subprocess.Popen(
            _dask("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                  "--scheduler-file", str(sched_file)),
            stdout=logs[0], stderr=subprocess.STDOUT, env=env))
        addr = _wait_file(sched_file, procs)["address"]
        assert addr.startswith("tcp://127.0.0.1:")
        for log in logs[1:]:
            procs.append(subprocess.Popen(
                _dask("worker", addr, "--host", "127.0.0.1", "--no-nanny", "--nthreads", "1",
                      "--no-dashboard", "--death-timeout", "30"),
                stdout=log, stderr=subprocess.STDOUT, env=env))
        from dask.distributed import Client  # noqa: PLC0415  (optional dependency)

        with Client(addr, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
            victim = procs[1]
            buf = io.StringIO()
            prog = KillAfterFirst(spec.size, buf, victim)
            res = run_dask(spec, client=client, progress=prog)
            assert victim.wait(timeout=10) == -signal.SIGKILL
            assert prog.done_at_kill < spec.size  # killed mid-sweep
            assert len(client.scheduler_info()["workers"]) == 1
        assert res.names == ref.names and len(res) == spec.size == 24
        for name in ref.names:
            np.testing.assert_array_equal(res[name], ref[name], err_msg=name)
        lines = buf.getvalue().splitlines()
        assert len(lines) == spec.size // 2
        assert lines[-1].startswith("sweep: 24/24 configurations (100%)")
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
        for log in logs:
            log.close()
