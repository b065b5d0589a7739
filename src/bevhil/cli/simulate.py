"""``bevhil simulate``: run scenarios offline and write the trace (and the paper's figures)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bevhil.sim.scenarios import SCENARIO_NAMES


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("simulate", help="run a scenario offline, faster than real time",
                       description=__doc__)
    p.add_argument("--config", default=None,
                   help="configuration TOML (default: the paper's car, configs/paper-2010.toml)")
    p.add_argument("--scenario", action="append", choices=SCENARIO_NAMES,
                   help="scenario; repeat to overlay several (default hill-up)")
    p.add_argument("--out", default="trace.csv",
                   help="trace CSV; with several scenarios, NAME is inserted before the suffix")
    p.add_argument("--plot", default=None, help="write the paper-style figure (PNG)")
    p.add_argument("--step-ms", type=float, default=None, help="RK4 step, ms (default: config)")
    p.add_argument("--record-ms", type=float, default=None, help="trace row period, ms")
    p.add_argument("--driver-ms", type=float, default=None, help="driver sample period, ms")
    p.add_argument("--grade-index", choices=("time", "distance"), default=None,
                   help="terrain table indexed by time (paper) or by distance")
    return p


def _out_path(base: str, name: str, several: bool) -> Path:
    p = Path(base)
    return p.with_name(f"{p.stem}-{name}{p.suffix}") if several else p


def run(args) -> int:
    from bevhil.sim.offline import simulate

    names = args.scenario or ["hill-up"]
    traces = []
    for name in names:
        tr = simulate(args.config, name,
                      step_s=args.step_ms / 1e3 if args.step_ms else None,
                      record_every_s=args.record_ms / 1e3 if args.record_ms else None,
                      driver_period_s=args.driver_ms / 1e3 if args.driver_ms else None,
                      grade_index=args.grade_index)
        out = _out_path(args.out, name, len(names) > 1)
        tr.to_csv(out)
        traces.append(tr)
        eb = tr.energy_balance()
        print(f"{name}: {tr.scenario.description}; step {tr.step_s * 1e3:g} ms x "
              f"{tr.substeps} substep(s), {len(tr)} rows -> {out}")
        if not tr.completed:
            print(f"  WARNING: stopped at t = {tr.duration_s:.3f} s: non-finite state",
                  file=sys.stderr)
        print(f"  final SOC {100 * tr['soc'][-1]:.4f} % (from {100 * tr['soc'][0]:.4f} %)")
        print("  energy balance (J): pack terminal {pack_terminal_j:.1f} = kinetic "
              "{kinetic_j:.1f} + potential {potential_j:.1f} + copper {copper_j:.1f} + "
              "converter {converter_j:.1f} + brake {brake_j:.1f} + road {resistance_j:.1f} "
              "+ magnetic {magnetic_j:.3f}; residual {residual_j:.3g} "
              "({rel:.2e} relative)".format(rel=eb["residual_rel"], **eb))
        print(f"  wall {tr.wall_s * 1e3:.1f} ms for {tr.duration_s:g} s simulated: "
              f"{tr.real_time_factor:.0f}x real time")
    if args.plot:
        from bevhil.reports.plots import plot_traces

        path = plot_traces(traces, args.plot)
        print(f"figure -> {path}")
    return 0
