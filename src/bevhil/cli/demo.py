"""``bevhil demo``: plant and reference ECU on a CAN bus in real time, then the reports.

Default: the paper's car on the hill-up scenario, both nodes on python-can's ``virtual``
bus in this process. ``--interface socketcan --channel vcan0`` runs the plant as a second
process (``bevhil run``). The run directory gets the CAN log, trace.csv, the ECU's view,
fig.png (HIL against the offline simulation) and report.json/.png/.html.
"""

from __future__ import annotations

import argparse
import sys

from bevhil.sim.scenarios import SCENARIO_NAMES


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="plant + reference ECU live on a bus, then the reports",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=None, help="configuration TOML (default: the paper's car)")
    p.add_argument("--scenario", default="hill-up",
                   choices=[n for n in SCENARIO_NAMES if n != "pulse-discharge"])
    p.add_argument("--out", default=None, help="run directory (default runs/demo-<time>)")
    p.add_argument("--duration", type=float, default=None,
                   help="cut the scenario short after this many seconds")
    p.add_argument("--interface", default="virtual", help="python-can interface")
    p.add_argument("--channel", default=None, help="channel (needed for socketcan)")
    return p


def run(args) -> int:
    from bevhil.demo import run_demo

    tty = sys.stdout.isatty()

    def status(s):
        if tty:
            sys.stdout.write(f"\r{s['state']:<10} SOC {s['soc'] * 100:6.2f} %  "
                             f"{s['pack_v']:7.2f} V {s['pack_i']:8.2f} A  "
                             f"{s['speed_kmh']:6.2f} km/h  late max "
                             f"{s['late_max_s'] * 1e6:7.1f} us\x1b[K")
            sys.stdout.flush()

    res = run_demo(args.config, args.scenario, out=args.out, duration_s=args.duration,
                   interface=args.interface, channel=args.channel, status=status)
    if tty:
        sys.stdout.write("\n")
    if res.ecu_summary is not None:
        print(f"ECU: {res.ecu_summary.line()}")
    print(f"final SOC: HIL {100 * res.final_soc_hil:.4f} %, offline "
          f"{100 * res.final_soc_offline:.4f} %; speed RMS difference "
          f"{res.speed_rms_diff_m_s:.4f} m/s")
    print(f"run directory: {res.run_dir}")
    print(f"figure: {res.figure}")
    print(f"report: {res.html}")
    ok = res.ecu_summary is not None and res.ecu_summary.ok
    return 0 if ok else 1
