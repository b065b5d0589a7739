"""``bevhil demo``: plant and reference ECU on a CAN bus in real time, then the reports.

Default: the paper's car on the hill-up scenario, both nodes in this process: the plant
on its compiled raw path over an AF_UNIX pair (interface ``pair``), the ECU on python-can
bridged to it. ``--interface virtual`` puts the plant on python-can's virtual bus instead
(the compiled loop behind bevhil.canio.bridge). ``--interface socketcan --channel vcan0``
runs the plant as a second process (``bevhil run``). The run directory gets the CAN log,
trace.csv, the ECU's view, fig.png (HIL against the offline simulation) and
report.json/.png/.html.
"""

from __future__ import annotations

import argparse
import sys

from bevhil.cli.options import (
    add_bus_arguments,
    add_config_argument,
    add_duration_argument,
    check_bus_arguments,
    check_duration,
)
from bevhil.sim.scenarios import SCENARIO_NAMES


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="plant + reference ECU live on a bus, then the reports",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_argument(p)
    p.add_argument("--scenario", default="hill-up",
                   choices=[n for n in SCENARIO_NAMES if n != "pulse-discharge"],
                   help="drive cycle and road the ECU follows (default hill-up)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory to write (default runs/demo-<UTC time>)")
    add_duration_argument(p, "the scenario's full length, 30 s")
    add_bus_arguments(p, "pair", "pair (default: both nodes in this process, the plant on its "
                                 "compiled raw path), virtual (the plant on python-can's virtual "
                                 "bus), or any python-can interface (the plant runs as bevhil run)",
                      "python-can channel: can0, vcan0, PCAN_USBBUS1, ...; needed for every "
                      "interface but pair and virtual (default: $CAN_CHANNEL)")
    return p


def check_socketcan(channel: str) -> None:
    """The kernel has SocketCAN and ``channel`` is a CAN interface; else what to do."""
    import errno
    import socket
    from pathlib import Path

    from bevhil.errors import ConfigError

    advice = ("run it under `bevhil vcan-run -- bevhil demo --interface socketcan --channel "
              "vcan0`, or use --interface virtual")
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError) as exc:
        why = "no AF_CAN in this Python" if isinstance(exc, AttributeError) else (
            "no CAN in this kernel" if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT)
            else exc.strerror or str(exc))
        raise ConfigError(f"--interface socketcan: expected a kernel with SocketCAN, but got "
                          f"{why}; {advice}") from None
    net = Path("/sys/class/net") / channel
    if Path("/sys/class/net").is_dir() and not net.exists():
        raise ConfigError(f"--channel {channel}: expected an existing CAN interface, but got no "
                          f"such interface; create it (ip link add dev {channel} type vcan; "
                          f"ip link set up {channel}) or {advice}")


def check_args(args: argparse.Namespace) -> str | None:
    """Argument checks before anything starts; returns the channel to use."""
    import os

    from bevhil.errors import ConfigError

    check_duration(args.duration)
    check_bus_arguments(args, extra=("pair",))
    channel = args.channel or os.environ.get("CAN_CHANNEL") or None
    if args.interface not in ("pair", "virtual") and not channel:
        example = {"socketcan": "e.g. vcan0 or can0; ", "pcan": "e.g. PCAN_USBBUS1; "}.get(
            args.interface, "")
        raise ConfigError(f"--channel: expected a channel for --interface {args.interface} "
                          f"({example}or $CAN_CHANNEL), but got none")
    if args.interface == "socketcan":
        assert channel is not None  # required above for every interface but pair and virtual
        check_socketcan(channel)
    if args.out is not None and os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ConfigError(f"--out {args.out}: expected a run directory, but got a file")
    # the config, its DBC and mapping, before a plant or an ECU starts (errors name the file)
    from bevhil.cli import naming_config
    from bevhil.config import as_config
    from bevhil.node.mapping import mapping_for

    cfg = as_config(args.config)
    with naming_config(cfg):
        mapping_for(cfg)
    return channel


def run(args: argparse.Namespace) -> int:
    from bevhil.cli import state_name
    from bevhil.demorun import run_demo

    channel = check_args(args)
    from bevhil.cli.term import StatusLine

    line = StatusLine(sys.stdout) if sys.stdout.isatty() else None

    def status(s):
        if line is not None:
            line.show(f"{state_name(s['state']):<10} SOC {s['soc'] * 100:6.2f} %  "
                      f"{s['pack_v']:7.2f} V {s['pack_i']:8.2f} A  "
                      f"{s['speed_kmh']:6.2f} km/h  late max {s['late_max_s'] * 1e6:7.1f} us")

    res = run_demo(args.config, args.scenario, out=args.out, duration_s=args.duration,
                   interface=args.interface, channel=channel, bitrate=args.bitrate,
                   status=status)
    if line is not None:
        line.end()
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
