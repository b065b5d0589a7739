"""``bevhil demo``: the whole product working, the README's first command.

The plant (the HIL loop) and the reference ECU run in real time in one process on the
embedded default, ``pair`` (the plant on its compiled raw path over an AF_UNIX pair, the
ECU on python-can bridged to it: :class:`bevhil.testing.harness.PlantHarness`), or on
python-can's ``virtual`` bus (the compiled loop behind bevhil.canio.bridge, or the cycle
in Python with ``loop.python_can_path = "inline"``), or, given a SocketCAN channel, as
two processes (``bevhil run`` and the ECU here). The ECU drives the
scenario's cycle over CAN; the run directory ends up with the CAN log, the plant trace,
the ECU's own view, the paper-style figure (HIL against ``bevhil simulate`` of the same
scenario) and the timing-jitter report.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import resource
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bevhil.canio.bus import open_bus, resolve_bus_settings
from bevhil.config import as_config, with_overrides
from bevhil.ecu.node import EcuNode, EcuSummary
from bevhil.errors import ConfigError
from bevhil.node.mapping import mapping_for
from bevhil.reports.paper_figures import plot_traces
from bevhil.reports.runreport import write_report
from bevhil.sim.offline import simulate
from bevhil.sim.scenarios import get_scenario
from bevhil.testing.harness import PlantHarness

log = logging.getLogger(__name__)


@dataclasses.dataclass
class DemoResult:
    run_dir: Path
    html: Path
    figure: Path
    ecu_summary: EcuSummary | None
    final_soc_hil: float
    final_soc_offline: float
    speed_rms_diff_m_s: float


class _TraceView:
    """Adapts a recorded trace (column dict) to what reports.plots expects."""

    def __init__(self, cols: dict, name: str):
        self._cols = cols
        self.scenario = type("S", (), {"name": name})()

    def __getitem__(self, name):
        return self._cols[name]


def _read_trace(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    arr = np.array([[float(v) for v in r] for r in rows[1:] if len(r) == len(head)])
    return {n: arr[:, i] for i, n in enumerate(head)}


def _has_sys_nice() -> bool:
    """CAP_SYS_NICE in this process's effective set (root in a container may lack it)."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> 23 & 1)
    except (OSError, ValueError):
        pass
    return False


#: the demo's loop priority where it may have one and the config asks for none
DEMO_FIFO_PRIORITY = 80


def _demo_scheduling(cfg):
    """The config, with SCHED_FIFO :data:`DEMO_FIFO_PRIORITY` for the loop where this
    process may have it (CAP_SYS_NICE, or an RLIMIT_RTPRIO that allows it) and
    the config leaves the loop on normal scheduling: the demo shows the loop as a bench
    runs it. Elsewhere the config as it is, without a warning."""


    if cfg.loop.sched_fifo_priority:
        return cfg
    soft = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    allowed = soft == resource.RLIM_INFINITY or soft >= DEMO_FIFO_PRIORITY or _has_sys_nice()
    if not allowed:
        return cfg
    return with_overrides(cfg, loop={"sched_fifo_priority": DEMO_FIFO_PRIORITY})


def run_demo(config: str | None = None, scenario: str = "hill-up", *,
             out: str | Path | None = None, duration_s: float | None = None,
             interface: str = "pair", channel: str | None = None,
             bitrate: int | None = None, status: Callable[[dict], object] | None = None) -> DemoResult:
    """Run the demo; ``status(snapshot)`` is called ~5 times a second while it runs.
    ``bitrate`` (bit/s) is for an interface other than ``pair`` and ``virtual``; None: the config's."""

    cfg = _demo_scheduling(as_config(config))
    sc = get_scenario(scenario, cfg.terrain.grade_index)
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):

        raise ConfigError(f"duration_s: expected a number > 0 (s), but got {duration_s!r}")
    if duration_s is not None:
        sc = dataclasses.replace(sc, duration_s=min(float(duration_s), sc.duration_s))
    two_process = interface not in ("pair", "virtual")
    if two_process and not channel:  # before the run folder: no empty folder left behind

        raise ConfigError(f"channel: expected a channel (e.g. vcan0) with interface "
                          f"{interface}, but got none")
    run_dir = Path(out) if out else Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S",
                                                                  time.gmtime())
    run_dir.mkdir(parents=True, exist_ok=True)
    plant_proc = None
    harness = None
    if two_process:
        assert channel is not None  # checked above
        cmd = [sys.executable, "-m", "bevhil", "run", "--interface", interface, "--channel",
               channel, "--scenario", scenario, "--record", str(run_dir),
               "--duration", f"{sc.duration_s + 15.0:g}"]
        if config:
            cmd += ["--config", str(config)]
        if bitrate is not None:
            cmd += ["--bitrate", str(int(bitrate))]

        settings = resolve_bus_settings({"interface": interface, "channel": channel,
                                         "bitrate": bitrate}, cfg.bus)
        mapping = mapping_for(cfg)
        # the ECU's bus first: if it cannot open, no plant process is left behind
        ecu_bus = open_bus(settings, filters=EcuNode.rx_filters(mapping),
                           fd=EcuNode.bus_fd(mapping))
        plant_proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        start_timeout = 120.0  # the plant process compiles or loads its kernels first
    else:
        harness = PlantHarness(cfg, interface=interface, channel=channel or "bevhil-demo",
                               record_dir=run_dir, scenario=scenario)
        harness.start()
        ecu_bus = harness.open_client_bus()
        start_timeout = 10.0
    # a plant in another process may be descheduled for a while (a loaded machine, a UML
    # guest): give it 5 s of silence before the ECU calls it lost, 1 s in one process
    node = EcuNode(cfg, sc, ecu_bus, record_dir=run_dir / "ecu", start_timeout_s=start_timeout,
                   lost_timeout_s=5.0 if two_process else 1.0)
    box: dict[str, EcuSummary] = {}
    th = threading.Thread(target=lambda: box.setdefault("summary", node.run()),
                          name="bevhil-ecu", daemon=True)
    th.start()
    try:
        while th.is_alive():
            th.join(0.2)
            if status is not None and harness is not None and harness.loop is not None:
                status(harness.loop.snapshot())
    finally:
        ecu_bus.shutdown()
        if harness is not None:
            harness.stop()
        else:
            assert plant_proc is not None  # two processes: started above
            plant_proc.terminate()
            plant_proc.wait(60)
    summary = box.get("summary")
    # the paper-style figure: HIL against the offline run of the same scenario
    hil = _read_trace(run_dir / "trace.csv")
    offline = simulate(cfg, scenario, driver_period_s=0.01)
    t_end = float(hil["t_s"][-1]) if len(hil["t_s"]) else 0.0
    # scenario time 0 is when the ECU engaged (the first motor current)
    eng = np.nonzero(hil["motor_current_a"] != 0.0)[0]
    t0 = float(hil["t_s"][max(eng[0] - 1, 0)]) if eng.size else 0.0
    fig = run_dir / "fig.png"
    shifted = dict(hil, t_s=hil["t_s"] - t0)
    keep = shifted["t_s"] >= 0.0
    plot_traces([_TraceView({k: v[keep] for k, v in shifted.items()}, f"{scenario} HIL"),
                 offline], fig)
    # SOC and speed against the offline run, on the offline time base from engagement
    soc_hil = float(hil["soc"][-1]) if len(hil["soc"]) else float("nan")
    tt = offline["t_s"][offline["t_s"] <= min(sc.duration_s, t_end - t0)]
    v_hil = np.interp(tt + t0, hil["t_s"], hil["vehicle_speed_m_s"])
    v_off = np.interp(tt, offline["t_s"], offline["vehicle_speed_m_s"])
    rms = float(np.sqrt(np.mean((v_hil - v_off) ** 2))) if tt.size else float("nan")
    soc_off = float(np.interp(min(sc.duration_s, t_end - t0), offline["t_s"], offline["soc"]))
    out_files = write_report(run_dir)
    (run_dir / "demo.json").write_text(json.dumps({
        "scenario": scenario, "duration_s": sc.duration_s,
        "final_soc_hil": soc_hil, "final_soc_offline": soc_off, "speed_rms_diff_m_s": rms,
        "ecu": summary.to_dict() if summary is not None else None}, indent=2))
    return DemoResult(run_dir, out_files["html"], fig, summary, soc_hil, soc_off, rms)
