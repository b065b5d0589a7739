"""FMI: the cost of an FMU plant beside the built-in plant (prints numbers; asserts nothing).

In one run:

1. **step cost** (us per 1 ms plant step, median and p99 of 40 chunks of 500 steps, after
   a warm-up), on the plant of configs/paper-2010.toml at 40 N*m: the built-in
   ``Plant.step()`` (one compiled call); bevhil's own FMU (``bevhil fmu``, pythonfmu)
   through ``FmuPlant.step()`` (inputs set, ``fmi2DoStep``, outputs read: three ctypes
   calls on arrays made once, plus the FMU's own work); the bare ``fmi2DoStep`` of the same
   FMU; and fmpy's list API per step (``setReal`` + ``doStep`` + ``getReal`` with lists);
2. **per-cycle CPU** of the HIL loop at 1 kHz on python-can's ``virtual`` bus (the loop
   thread's CPU time per cycle, ``HilLoop.cycle_cpu``), a thread of this process sending
   MotorCommand every 10 ms: the built-in plant (``node_cycle``) and the FMU plant (the
   node's two compiled phases around ``FmuPlant.step``); p50/p99/p99.9/max, overruns.

    .venv/bin/python bench/bench_fmi.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
from ecu_side import motor_commands

from bevhil.config import load_config
from bevhil.fmi.export import build_fmu
from bevhil.fmi.plant import FmuPlant, prepare_python_slave
from bevhil.plant import indices as ix
from bevhil.rt.loop import HilLoop
from bevhil.rt.realtime import RealtimeRequest
from bevhil.sim.plant import Plant

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "configs" / "paper-2010.toml"


def chunks_us(step, n_chunks=40, per=500) -> tuple[np.ndarray, np.ndarray]:
    """(wall, thread CPU) us per call, per chunk; the garbage collector off as in the loop
    (``loop.freeze_gc``)."""
    for _ in range(per):
        step()
    wall = np.empty(n_chunks)
    cpu = np.empty(n_chunks)
    gc.disable()
    try:
        for c in range(n_chunks):
            t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            for _ in range(per):
                step()
            wall[c] = (time.perf_counter_ns() - t0) / per / 1e3
            cpu[c] = (time.thread_time_ns() - c0) / per / 1e3
    finally:
        gc.enable()
    return wall, cpu


def step_costs(fmu: Path, tmp: Path) -> list[tuple[str, np.ndarray]]:
    cfg = load_config(PAPER)
    rows = []
    plant = Plant(cfg, 1e-3)
    plant.command(ix.MODE_TORQUE, 40.0)
    rows.append(("built-in Plant.step()", chunks_us(plant.step)))
    fp = FmuPlant(cfg, 1e-3, fmu)
    fp.u[ix.U_MODE], fp.u[ix.U_TORQUE] = ix.MODE_TORQUE, 40.0
    rows.append(("FmuPlant.step() (set, doStep, get)", chunks_us(fp.step)))
    do_step = fp._fn["fmi2DoStep"]
    comp = fp.fmu.component
    box = [fp.t]

    def bare():
        do_step(comp, box[0], 1e-3, 1)
        box[0] += 1e-3

    rows.append(("fmi2DoStep alone", chunks_us(bare)))
    fp.close()
    # fmpy's list API on a second instance of the same FMU
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    where = extract(str(fmu), str(tmp / "fmpy"))
    prepare_python_slave(where)
    f = FMU2Slave(guid=md.guid, unzipDirectory=where,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench")
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    v = {x.name: x.valueReference for x in md.modelVariables}
    vin = [v["torque_request_nm"]]
    vout = [v[n] for n in ("soc", "pack_voltage_v", "pack_current_a", "motor_speed_rad_s",
                           "vehicle_speed_m_s", "motor_torque_nm", "grade_rad")]
    f.setInteger([v["mode"]], [1])
    t = [0.0]

    def listy():
        f.setReal(vin, [40.0])
        f.doStep(t[0], 1e-3)
        f.getReal(vout)
        t[0] += 1e-3

    rows.append(("fmpy setReal+doStep+getReal (lists, 7 outputs)", chunks_us(listy)))
    f.fmi2Terminate(f.component)
    f.fmi2FreeInstance(f.component)  # the library stays loaded (see bevhil.fmi.plant)
    return rows


class Ecu(threading.Thread):
    def __init__(self, channel: str):
        super().__init__(name="ecu", daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.cmd_id, self.cmds = motor_commands(40.0, REPO / "dbc" / "bevhil.dbc")
        self.stop = threading.Event()
        self.sent = 0

    def run(self):
        due = time.monotonic()
        while not self.stop.is_set():
            self.bus.send(can.Message(arbitration_id=self.cmd_id, data=self.cmds[self.sent % 16],
                                      is_extended_id=False))
            self.sent += 1
            due += 0.01
            while (left := due - time.monotonic()) > 0:
                self.bus.recv(left)
        self.bus.shutdown()


def loop_cpu(plant, seconds: float) -> dict:
    cfg = load_config(PAPER)
    channel = f"bench-fmi-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    loop = HilLoop(cfg, bus, plant=plant, duration_s=seconds,
                   realtime=RealtimeRequest(freeze_gc=True))
    loop.cycle_cpu = []
    loop.prepare()
    ecu = Ecu(channel)
    ecu.start()
    try:
        res = loop.run()
    finally:
        ecu.stop.set()
        ecu.join(5)
        bus.shutdown()
    cpu = np.array(loop.cycle_cpu[100:]) * 1e6  # the first 0.1 s: caches warming
    return {"cycles": res.cycles, "overruns": res.overruns, "skipped": res.skipped,
            "ok": res.command_reasons.get("OK", 0), "state": res.final_state,
            "p50": np.percentile(cpu, 50), "p99": np.percentile(cpu, 99),
            "p999": np.percentile(cpu, 99.9), "max": cpu.max()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="per loop phase, s")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-fmi-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        fmu = build_fmu(PAPER, tmp / "bevhil_bev.fmu")
        print(f"bevhil fmu: {time.perf_counter() - t0:.1f} s to build {fmu.name} "
              f"({fmu.stat().st_size / 1024:.0f} KiB)")
        print("\nstep cost, us per 1 ms plant step (40 chunks of 500 steps, GC off)")
        print(f"{'':50s} {'wall p50':>9s} {'wall p99':>9s} {'CPU p50':>9s}")
        for name, (wall, cpu) in step_costs(fmu, tmp):
            print(f"{name:50s} {np.median(wall):9.2f} {np.percentile(wall, 99):9.2f} "
                  f"{np.median(cpu):9.2f}")
        cfg = load_config(PAPER)
        print(f"\nHIL loop at 1 kHz, python-can virtual, {args.seconds:g} s, ECU thread at "
              f"10 ms: per-cycle CPU, us")
        print(f"{'plant':10s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s} "
              f"{'cycles':>7s} {'overruns':>8s} {'skipped':>7s} {'cmds OK':>7s}  state")
        for name, plant in (("built-in", Plant(cfg, 1e-3)),
                            ("FMU", FmuPlant(cfg, 1e-3, fmu))):
            r = loop_cpu(plant, args.seconds)
            if hasattr(plant, "close"):
                plant.close()
            print(f"{name:10s} {r['p50']:8.1f} {r['p99']:8.1f} {r['p999']:8.1f} "
                  f"{r['max']:8.1f} {r['cycles']:7d} {r['overruns']:8d} {r['skipped']:7d} "
                  f"{r['ok']:7d}  {r['state']}")


if __name__ == "__main__":
    main()
