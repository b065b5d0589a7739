"""``bevhil ecu``: the reference ECU, a separate CAN node that drives the plant.

It waits for the plant's state (PlantStatus on bevhil's DBC), tracks the scenario's drive
cycle with the speed PID (MotorCommand every 10 ms: Torque mode, Enable 1, AliveCounter,
CRC-8), derates for the BatteryLimits, and ends with a summary line and exit 0 at the
scenario's end (after a few Enable=0 commands). No plant within --start-timeout, or a plant
in SafeState or Fault, is a one-line error and a non-zero exit. With --mapping it speaks
another ECU's DBC: the mapping's command message and the tx messages that carry the
plant's outputs (docs/mapping.md), as `bevhil run --mapping` does.

Bus settings: --interface/--channel/--bitrate over $CAN_INTERFACE/$CAN_CHANNEL/$CAN_BITRATE
over the config's [bus] over python-can's config files (as ``bevhil run``).
"""

from __future__ import annotations

import argparse
import signal
import threading

from bevhil.cli.options import (
    add_bus_arguments,
    add_config_argument,
    add_duration_argument,
    check_bus_arguments,
    check_duration,
)
from bevhil.sim.scenarios import SCENARIO_NAMES

_SPEED_SCENARIOS = tuple(n for n in SCENARIO_NAMES if n != "pulse-discharge")


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("ecu", help="run the reference ECU (drive-cycle tracking) on a CAN bus",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_argument(p, "built-in, the paper's car; its [driver] gains, [vehicle] gear "
                           "and tyre radius and [bus] are used")
    p.add_argument("--scenario", default="hill-up", choices=_SPEED_SCENARIOS,
                   help="drive cycle to track (default hill-up)")
    p.add_argument("--mapping", default=None, metavar="TOML",
                   help="mapping of the plant's inputs and outputs onto the DBC (docs/mapping.md; "
                        "default: the config's [bus] mapping, else bevhil's own)")
    add_bus_arguments(p)
    p.add_argument("--record", default=None, metavar="DIR",
                   help="write ecu.csv and ecu-summary.json into DIR")
    p.add_argument("--start-timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the plant's PlantStatus (default 5)")
    add_duration_argument(p, "the scenario's full length")
    p.add_argument("--grade-index", choices=("time", "distance"), default=None,
                   help="terrain indexing of the scenario (default: config)")
    return p


def run(args: argparse.Namespace) -> int:
    from bevhil.canio.bus import open_bus, resolve_bus_settings
    from bevhil.config import Config, load_config
    from bevhil.ecu.node import EcuError, EcuNode
    from bevhil.sim.scenarios import get_scenario

    check_duration(args.duration)
    check_duration(args.start_timeout, "--start-timeout")
    check_bus_arguments(args)
    cfg = load_config(args.config) if args.config else Config()
    if args.mapping:
        from pathlib import Path

        from bevhil.config.load import with_overrides

        cfg = with_overrides(cfg, bus={"mapping": str(Path(args.mapping).resolve())})
    scenario = get_scenario(args.scenario, args.grade_index or cfg.terrain.grade_index)
    if args.duration is not None:
        import dataclasses

        scenario = dataclasses.replace(scenario, duration_s=min(args.duration,
                                                                scenario.duration_s))
    settings = resolve_bus_settings({"interface": args.interface, "channel": args.channel,
                                     "bitrate": args.bitrate}, cfg.bus)
    stop = threading.Event()
    got: list[int] = []

    def on_signal(signum, frame):
        got.append(signum)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    bus = None
    try:
        from bevhil.node.codec import TableCodec
        from bevhil.node.mapping import mapping_for

        # mapping, DBC, tables and the node before the bus: errors come early
        mapping = mapping_for(cfg)
        codec = TableCodec(mapping, 1.0 / cfg.loop.rate_hz)
        node = EcuNode(cfg, scenario, None, mapping=mapping, codec=codec,
                       record_dir=args.record, start_timeout_s=args.start_timeout)
        bus = node.bus = open_bus(settings, filters=EcuNode.rx_filters(mapping),
                                  fd=EcuNode.bus_fd(mapping))
        summary = node.run(stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if bus is not None:
            bus.shutdown()
    if summary.commands_sent:
        print(summary.line())
    if args.record:
        print(f"ECU record: {args.record}")
    if summary.error:
        raise EcuError(summary.error)
    if got and summary.end_reason == "stopped":
        return 128 + got[0]
    return 0
