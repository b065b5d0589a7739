"""``bevhil simulate``: run scenarios offline and write the trace (and the paper's figures)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bevhil.cli.options import add_config_argument
from bevhil.sim.scenarios import KIND_PACK_CURRENT, SCENARIO_NAMES

DEFAULT_OUT = "trace.csv"


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("simulate", help="run a scenario offline, faster than real time",
                       description=__doc__)
    add_config_argument(p, "the paper's car, as paper-2010")
    p.add_argument("--scenario", action="append", choices=SCENARIO_NAMES,
                   help="scenario; repeat to overlay several (default hill-up)")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="FILE",
                   help="trace CSV to write (default trace.csv); with several scenarios, "
                        "-NAME is inserted before the suffix")
    p.add_argument("--plot", default=None, metavar="FILE", help="write the paper-style figure (the "
                                                                "suffix picks the format: .png, .pdf, .svg, ...)")
    p.add_argument("--json", metavar="PATH", default=None,
                   help="also write the summary (final SOC, energy balance, wall time) as JSON "
                        "to PATH; '-': only the JSON, on stdout")
    p.add_argument("--step-ms", type=float, default=None,
                   help="RK4 step in ms, at most 100, dividing the driver and record periods "
                        "(default: the config's simulation.step_s)")
    p.add_argument("--record-ms", type=float, default=None, help="trace row period in ms, a whole number "
                                                                 "of steps (default: every step)")
    p.add_argument("--driver-ms", type=float, default=None,
                   help="driver (speed PID) sample period in ms, a whole number of steps "
                        "(default: the config's driver.period_s)")
    p.add_argument("--grade-index", choices=("time", "distance"), default=None,
                   help="terrain table indexed by time (paper) or by distance")
    return p


def _out_path(base: str, name: str, several: bool) -> Path:
    p = Path(base)
    return p.with_name(f"{p.stem}-{name}{p.suffix}") if several else p


def plot_suffixes() -> tuple[str, ...]:
    """The figure formats the installed matplotlib writes (.png first)."""
    from matplotlib.backend_bases import FigureCanvasBase

    kinds = sorted(FigureCanvasBase.get_supported_filetypes(), key=lambda k: (k != "png", k))
    return tuple(f".{k}" for k in kinds)


#: How step_plan names the flags in its errors.
FLAG_NAMES = {"step_s": ("--step-ms", 1e3, "ms"), "record_every_s": ("--record-ms", 1e3, "ms"),
              "driver_period_s": ("--driver-ms", 1e3, "ms")}


def _warm_up(args: argparse.Namespace, name: str) -> float | None:
    """Run a few steps first, so the real-time factor leaves out numba's compile (or cache
    load) of the kernel; returns the seconds that took, None if it was loaded already."""
    import dataclasses
    import time

    from bevhil.sim.kernel import run_offline
    from bevhil.sim.offline import prepare, simulate

    if run_offline.signatures:
        return None
    cfg, sc = prepare(args.config, name, args.grade_index)
    h = _ms(args.step_ms) or sc.default_step_s or cfg.simulation.step_s
    t0 = time.perf_counter()
    simulate(cfg, dataclasses.replace(sc, duration_s=10 * h), step_s=_ms(args.step_ms),
             record_every_s=_ms(args.record_ms) if sc.kind != KIND_PACK_CURRENT else 10 * h,
             driver_period_s=_ms(args.driver_ms))
    return time.perf_counter() - t0


def _ms(v: float | None) -> float | None:
    return None if v is None else v / 1e3


def run(args: argparse.Namespace) -> int:
    from bevhil.cli import check_output_path, check_positive
    from bevhil.errors import ConfigError
    from bevhil.sim.offline import prepare, simulate, step_plan

    names = args.scenario or ["hill-up"]
    # every argument is checked before the first simulation: no error after minutes of work
    for flag, v in (("--step-ms", args.step_ms), ("--record-ms", args.record_ms),
                    ("--driver-ms", args.driver_ms)):
        check_positive(flag, v, "ms")
    outs = [check_output_path("--out", _out_path(args.out, n, len(names) > 1)) for n in names]
    if args.plot:
        check_output_path("--plot", args.plot, plot_suffixes())
    if args.json and args.json != "-":
        check_output_path("--json", args.json)
    quiet = args.json == "-"  # stdout is the JSON's
    say = (lambda *a, **k: None) if quiet else print
    summary = []
    for name in names:
        cfg, sc = prepare(args.config, name, args.grade_index)
        step_plan(cfg, sc, _ms(args.step_ms), _ms(args.record_ms), _ms(args.driver_ms),
                  names=FLAG_NAMES)
    warm_s = _warm_up(args, names[0])
    traces = []
    for name, out in zip(names, outs, strict=True):
        tr = simulate(args.config, name, step_s=_ms(args.step_ms),
                      record_every_s=_ms(args.record_ms), driver_period_s=_ms(args.driver_ms),
                      grade_index=args.grade_index)
        try:
            tr.to_csv(out)
        except OSError as exc:
            raise ConfigError(f"--out {out}: expected a writable file path, but got "
                              f"{exc.strerror or exc}") from None
        traces.append(tr)
        eb = tr.energy_balance()
        where = out.resolve() if args.out == DEFAULT_OUT else out  # say where the default is
        say(f"{name}: {tr.scenario.description}; step {tr.step_s * 1e3:g} ms x "
              f"{tr.substeps} substep(s), {len(tr)} rows -> {where}")
        if not tr.completed:
            print(f"  WARNING: stopped at t = {tr.duration_s:.3f} s: non-finite state",
                  file=sys.stderr)
        say(f"  final SOC {100 * tr['soc'][-1]:.4f} % (from {100 * tr['soc'][0]:.4f} %)")
        if tr.scenario.kind == KIND_PACK_CURRENT:  # one cell, no vehicle: the pack's own
            bb = tr.battery_balance()
            say("  battery energy balance (J): chemical {chemical_j:.1f} = terminal "
                  "{pack_terminal_j:.1f} + internal loss {internal_loss_j:.1f} + capacitors "
                  "{capacitor_j:.3f} + capacitance change {capacitance_change_j:.3f}; residual "
                  "{residual_j:.3g} ({rel:.2e} relative)".format(rel=bb["residual_rel"], **bb))
        else:
            say("  energy balance (J): pack terminal {pack_terminal_j:.1f} = kinetic "
                  "{kinetic_j:.1f} + potential {potential_j:.1f} + copper {copper_j:.1f} + "
                  "converter {converter_j:.1f} + brake {brake_j:.1f} + road {resistance_j:.1f} "
                  "+ magnetic {magnetic_j:.3f}; residual {residual_j:.3g} "
                  "({rel:.2e} relative)".format(rel=eb["residual_rel"], **eb))
        compiled = (f" (compiling or loading the kernel took {warm_s * 1e3:.0f} ms before, "
                    f"not counted)" if warm_s is not None and warm_s > 0.05 else "")
        say(f"  wall {tr.wall_s * 1e3:.1f} ms for {tr.duration_s:g} s simulated: "
              f"{tr.real_time_factor:.0f}x real time{compiled}")
        summary.append({
            "scenario": name, "trace": str(out.resolve()), "step_s": tr.step_s,
            "substeps": tr.substeps, "rows": len(tr), "completed": bool(tr.completed),
            "duration_s": tr.duration_s, "final_soc": float(tr["soc"][-1]),
            "initial_soc": float(tr["soc"][0]),
            "energy_balance_j": (tr.battery_balance() if tr.scenario.kind == KIND_PACK_CURRENT
                                 else eb),
            "wall_s": tr.wall_s, "real_time_factor": tr.real_time_factor,
            "compile_s": warm_s})
        warm_s = None
    if args.plot:
        from bevhil.reports.paper_figures import plot_traces

        try:
            path = plot_traces(traces, args.plot)
        except OSError as exc:
            raise ConfigError(f"--plot {args.plot}: expected a writable file path, but got "
                              f"{exc.strerror or exc}") from None
        say(f"figure -> {path}")
    if args.json:
        import json

        text = json.dumps({"config": args.config, "plot": args.plot, "scenarios": summary},
                          indent=2, default=float) + "\n"
        if quiet:
            sys.stdout.write(text)
        else:
            from bevhil.cli.check_config import write_json

            write_json("--json", args.json, text)
    return 0
