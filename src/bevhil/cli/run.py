"""``bevhil run``: the HIL plant on a CAN bus in soft real time.

Bus settings: --interface/--channel/--bitrate over $CAN_INTERFACE/$CAN_CHANNEL/$CAN_BITRATE
over the config's [bus] over python-can's config files. A live one-line status (state,
SOC, pack V and I, speed, lateness) is shown ~5 times a second when stdout is a terminal,
nothing otherwise. SIGTERM, SIGHUP (a closed terminal or SSH session) or Ctrl-C stops
cleanly: files flushed, exit 0. The run directory is printed at the end.

Recording: ``--record-in DIR`` makes a new folder ``DIR/<UTC yyyymmdd-hhmmss>`` per start
(never reused) and points ``DIR/latest`` at it; ``--record DIR`` records into DIR itself,
which must be new or empty (a run is never overwritten); neither: ``--record-in runs``.

Under systemd (``$NOTIFY_SOCKET`` set) each start-up step is one line on stdout, which is
the journal: config checked, DBC checked, bus open, warm-up begun, ready; each with the
``CLOCK_MONOTONIC`` time it was reached, the clock of systemd's own ``*TimestampMonotonic``
properties, so the journal shows that READY=1 came after every step (docs/deployment.md).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from bevhil.cli.options import (
    add_bus_arguments,
    add_config_argument,
    add_duration_argument,
    check_bus_arguments,
    check_duration,
)
from bevhil.rt.sdnotify import Notifier

if TYPE_CHECKING:  # annotations only: the plant modules are imported on use
    from bevhil.config import Config
    from bevhil.rt.loop import HilLoop
    from bevhil.sim.plant import Plant


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run the HIL plant on a CAN bus in real time",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_argument(p, "built-in defaults, the paper's car")
    add_bus_arguments(p)
    add_duration_argument(p, "until SIGTERM, SIGHUP or Ctrl-C")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="record into DIR, which must be new or empty")
    p.add_argument("--record-in", default=None, metavar="DIR",
                   help="record into a new folder DIR/<UTC date-time> per start, DIR/latest "
                        "pointing at it (default: runs)")
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.add_argument("--rate-hz", type=float, default=None, help="loop rate, 100..10000 Hz")
    p.add_argument("--fifo", type=int, default=None, metavar="PRIO",
                   help="SCHED_FIFO priority 1..99 (0: normal scheduling)")
    p.add_argument("--cpu", type=int, action="append", default=None, metavar="N",
                   help="pin the loop thread to CPU N (repeatable)")
    p.add_argument("--scenario", default=None, choices=("hard", "gentle", "hill-up",
                                                          "hill-down"),
                   help="take the road (terrain table) of this scenario (default: flat); "
                        "a time-indexed terrain starts when the ECU first engages")
    p.add_argument("--grade-index", choices=("time", "distance"), default=None,
                   help="terrain indexed by time or by distance (default: the config's)")
    p.add_argument("--mapping", default=None, metavar="TOML",
                   help="mapping of the plant's inputs and outputs onto the ECU's DBC "
                        "(docs/mapping.md; default: the config's [bus] mapping, else bevhil's own)")
    p.add_argument("--python-can", action="store_true",
                   help="with --interface socketcan: go through python-can instead of raw "
                        "AF_CAN sockets (the compiled loop behind the python-can bridge, or "
                        "the cycle in Python with loop.python_can_path = \"inline\"; "
                        "docs/hil-loop.md)")
    p.add_argument("--faults", default=None, metavar="TOML",
                   help="fault scenario: a timeline of faults to inject (docs/faults.md; "
                        "default: the config's faults.scenario)")
    p.add_argument("--fault-socket", default=None, metavar="PATH",
                   help="serve the fault control socket on PATH for bevhil fault (default: "
                        "the config's faults.control_socket, unset: off)")
    p.add_argument("--can-log", default=None, action="append", metavar="NAME",
                   help="CAN log file name in the run directory (suffix picks the format: "
                        ".asc .blf .csv .log .trc, .mf4 for ASAM MDF4 with the trace; "
                        "repeat for several; default: config)")
    return p


class _StartupLog(Notifier):
    """The service's notifier that also puts each start-up step in the journal (stdout)."""

    def extend_timeout(self, seconds: float) -> bool:
        if self.enabled:
            _startup("warm-up begun (numba kernels compiled or loaded from the cache)")
        return super().extend_timeout(seconds)

    def ready(self, status: str | None = None) -> bool:
        if self.enabled:
            _startup("ready: sending READY=1")
        return super().ready(status)


def _startup(step: str) -> None:
    _say(f"start-up: {step} (monotonic {time.monotonic():.6f} s)")


def _status_line(snap: dict) -> str:
    from bevhil.cli import state_name

    return (f"{state_name(snap['state']):<10} SOC {snap['soc'] * 100:6.2f} %  "
            f"{snap['pack_v']:7.2f} V {snap['pack_i']:8.2f} A  {snap['speed_kmh']:7.2f} km/h  "
            f"late max {snap['late_max_s'] * 1e6:7.1f} us  overruns {snap['overruns']}")


def _check_args(args: argparse.Namespace) -> None:
    """--duration, --rate-hz and the record flags, before anything starts."""
    import math

    from bevhil.errors import ConfigError

    check_duration(args.duration)
    check_bus_arguments(args)
    r = args.rate_hz
    if r is not None and not (math.isfinite(r) and 100.0 <= r <= 10000.0):
        raise ConfigError(f"--rate-hz: expected a loop rate from 100 to 10000 Hz, but got {r:g}")
    if args.fifo is not None and not 0 <= args.fifo <= 99:
        raise ConfigError(f"--fifo: expected a SCHED_FIFO priority from 1 to 99 (0: normal "
                          f"scheduling), but got {args.fifo}")
    import os

    avail = sorted(os.sched_getaffinity(0))
    for c in args.cpu or ():
        if c not in avail:
            raise ConfigError(f"--cpu {c}: expected a CPU this process may run on "
                              f"({', '.join(map(str, avail))}), but got {c}")
    given = [f for f, v in (("--record", args.record), ("--record-in", args.record_in),
                            ("--no-record", args.no_record or None)) if v is not None]
    if len(given) > 1:
        raise ConfigError(f"{' and '.join(given)}: expected at most one of --record, "
                          f"--record-in and --no-record, but got {len(given)}")


def _spin_set_by_user(cfg: Config) -> bool:
    """Whether the config file sets ``loop.spin_s`` itself (not the schema's default)."""
    from bevhil.config.load import read_toml

    src = getattr(cfg, "source", None)
    if not src or str(src).startswith("<"):
        return False
    return "spin_s" in (read_toml(src).get("loop") or {})


def _fit_spin_to_rate(cfg: Config, rate_hz: float | None) -> Config:
    """``--rate-hz`` and the busy-wait before each deadline (``loop.spin_s``, which must be
    shorter than the period). The default spin was chosen for 1 kHz: for another rate it
    becomes at most half the period, with an INFO line. A value the user set is kept;
    one that does not fit the period is an error naming both."""
    import logging

    from bevhil.errors import ConfigError

    if rate_hz is None:
        return cfg
    period = 1.0 / rate_hz
    spin = cfg.loop.spin_s
    if spin < 0.5 * period:
        return cfg
    if _spin_set_by_user(cfg):
        if spin < period:
            return cfg  # the user's choice, and it fits
        raise ConfigError(f"--rate-hz: expected a loop period (1/{rate_hz:g} Hz = "
                          f"{period * 1e6:g} us) longer than loop.spin_s ({spin * 1e6:g} us, "
                          f"set in {cfg.source}), but got {rate_hz:g} Hz; lower loop.spin_s "
                          f"or the rate")
    from bevhil.config.load import with_overrides

    logging.getLogger(__name__).info(
        "--rate-hz %g: loop.spin_s (not set, default %g us) becomes %g us, half the period",
        rate_hz, spin * 1e6, 0.5 * period * 1e6)
    return with_overrides(cfg, loop={"spin_s": 0.5 * period})


def _run_folder(args: argparse.Namespace) -> tuple[Path, bool]:
    """(the run folder, whether ``latest`` points at it): made or checked now."""
    from bevhil.rundir import claim_run_dir, new_run_dir

    if args.record is not None:
        return claim_run_dir(args.record, what="--record"), False
    return new_run_dir(args.record_in or "runs", what="--record-in"), True


def run(args: argparse.Namespace) -> int:
    from bevhil.canio.bus import open_bus, resolve_bus_settings
    from bevhil.config import Config, load_config
    from bevhil.rt.loop import HilLoop
    from bevhil.rt.realtime import RealtimeRequest
    from bevhil.rt.recorder import Recorder
    _check_args(args)
    notifier = _StartupLog.from_environment(unset_environment=True)
    notifier.status("warming up")  # systemctl status while activating
    cfg = load_config(args.config) if args.config else Config()
    if notifier.enabled:
        _startup(f"config checked: {cfg.source}")
    if args.mapping:
        from bevhil.config.load import with_overrides

        cfg = with_overrides(cfg, bus={"mapping": str(Path(args.mapping).resolve())})
    if args.faults or args.fault_socket:
        from bevhil.config.load import with_overrides

        faults = {}
        if args.faults:
            if not Path(args.faults).is_file():
                from bevhil.errors import ConfigError

                raise ConfigError(f"--faults {args.faults}: expected a fault scenario TOML "
                                  f"file, but there is none")
            faults["scenario"] = str(Path(args.faults).resolve())
        if args.fault_socket:
            faults["control_socket"] = str(Path(args.fault_socket).absolute())
        cfg = with_overrides(cfg, faults=faults)
    settings = resolve_bus_settings({"interface": args.interface, "channel": args.channel,
                                     "bitrate": args.bitrate}, cfg.bus)
    cfg = _fit_spin_to_rate(cfg, args.rate_hz)
    lp = cfg.loop
    rate = args.rate_hz if args.rate_hz is not None else lp.rate_hz
    req = RealtimeRequest(
        fifo_priority=lp.sched_fifo_priority if args.fifo is None else args.fifo,
        cpus=tuple(args.cpu) if args.cpu else tuple(lp.cpu_affinity),
        lock_memory=lp.lock_memory, freeze_gc=lp.freeze_gc)
    recorder = None
    run_dir = None
    can_logs = None
    if not args.no_record:
        from bevhil.rundir import check_recording

        can_logs = check_recording(cfg, args.can_log)
    stop_evt = threading.Event()
    loop_box: list = []

    def on_signal(signum, frame):  # runs in the main (loop) thread between bytecodes
        stop_evt.set()
        if loop_box:
            loop_box[0].request_stop(signal.Signals(signum).name)

    # SIGHUP: the terminal or SSH session went away; stop as cleanly as on SIGTERM
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT,
                                                    signal.SIGHUP)}
    bus = None
    plant: Plant | None = None
    extra: dict = {}
    try:
        # Build everything (mapping, DBC, tables) before opening the bus: errors come early.
        from dataclasses import replace

        from bevhil.node.mapping import mapping_for
        from bevhil.node.tables import build_tables

        mapping = mapping_for(cfg)
        tables = build_tables(mapping, 1.0 / rate)
        dbc_path = mapping.dbc_path
        if notifier.enabled:
            _startup(f"DBC checked against the mapping: {dbc_path}")
        plant = None
        fmu_path = None
        fmu = cfg.plant.fmu is not None  # an FMU plant steps from Python: python-can path
        if fmu:
            from bevhil.fmi.plant import open_fmu_plant
            from bevhil.sim.scenarios import get_scenario

            road = (get_scenario(args.scenario, args.grade_index or cfg.terrain.grade_index)
                    if args.scenario else None)
            fmu_plant = open_fmu_plant(cfg, 1.0 / rate, road)
            plant, fmu_path = fmu_plant, str(fmu_plant.path)
        elif args.scenario:
            from bevhil.sim.plant import Plant
            from bevhil.sim.scenarios import get_scenario

            road = get_scenario(args.scenario, args.grade_index or cfg.terrain.grade_index)
            plant = Plant(cfg, 1.0 / rate, terrain=road)
        names = tables.bus_names
        if can_logs is not None:  # the folder is taken before the bus is opened
            run_dir, latest = _run_folder(args)
            recorder = Recorder(run_dir, can_log=can_logs, period_s=1.0 / rate,
                                flush_interval_s=cfg.recording.flush_interval_s,
                                link_latest=latest)

        def open_one(s, name):
            fd = bool(mapping.buses[name].get("fd", tables.bus_has_fd(name)))
            if s.interface == "socketcan" and not args.python_can and not fmu:
                from bevhil.rt.rawio import RawSocket

                return RawSocket.open_can(s.channel, tables.rx_filters(name), fd)
            return open_bus(s, filters=tables.rx_filters(name), fd=fd)

        bus = open_one(settings, names[0])
        for name in names[1:]:
            spec = mapping.buses[name]
            extra_settings = replace(settings, interface=spec.get("interface", settings.interface),
                                     channel=spec["channel"])
            extra[name] = open_one(extra_settings, name)
        if notifier.enabled:
            _startup(f"bus open: {settings.interface} {settings.channel}"
                     + "".join(f", {mapping.buses[n]['channel']}" for n in names[1:]))
        loop = HilLoop(cfg, bus, mapping=mapping, plant=plant, buses=extra, recorder=recorder,
                       notifier=notifier, realtime=req, rate_hz=rate, duration_s=args.duration,
                       meta={"bus_settings": settings.to_dict(), "dbc": str(dbc_path),
                             "argv": sys.argv,
                             "plant": {"fmu": fmu_path,
                                       "stepped_from_python": loop_external(plant)}})
        loop_box.append(loop)
        if stop_evt.is_set():
            loop.request_stop("signal before start")
        display = None
        if sys.stdout.isatty():
            display = threading.Thread(target=_display, args=(loop, stop_evt),
                                       name="bevhil-status", daemon=True)
            display.start()  # before the loop raises its priority
        try:
            res = loop.run()
        finally:
            stop_evt.set()
            if display is not None:
                display.join(1.0)
                try:
                    sys.stdout.write("\n")
                except OSError:  # the terminal hung up
                    pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if bus is not None:
            bus.shutdown()
        for b in extra.values():
            b.shutdown()
        if plant is not None and hasattr(plant, "close"):
            plant.close()  # an FMU plant's instance
        notifier.close()
        if run_dir is not None and (recorder is None or not recorder.started):
            from bevhil.rundir import release_if_unused

            release_if_unused(run_dir)  # a start that failed before recording
    from bevhil.cli import state_name

    _say(f"{res.cycles} cycles, {res.overruns} overruns, {res.skipped} skipped, "
         f"rx {res.rx_frames}, tx {res.tx_frames}; stopped: {res.stop_reason}; "
         f"final state {state_name(res.final_state)}")
    if res.final_state == "SAFE_STATE":
        if res.command_reasons.get("OK", 0) == 0:
            _say("ended in SafeState: no valid command was received")
        else:
            _say(f"ended in SafeState: no valid command within the command timeout "
                 f"({cfg.loop.command_timeout_s:g} s) before the end")
    if run_dir is not None:
        _say(f"run directory: {run_dir}")
    return 0


def loop_external(plant: object) -> bool:
    """True for a plant the loop steps from Python (an FMU plant, bevhil.node.phases)."""
    return bool(getattr(plant, "external", False))


def _say(line: str) -> None:
    """A line on stdout; a terminal that hung up (SIGHUP) is no error: the run is saved."""
    try:
        print(line, flush=True)
    except OSError:
        pass


def _display(loop: HilLoop, stop_evt: threading.Event) -> None:
    from bevhil.cli.term import StatusLine

    line = StatusLine(sys.stdout)
    while not stop_evt.wait(0.2):
        if loop.state.name == "INIT":
            continue
        try:
            line.show(_status_line(loop.snapshot()))
        except (OSError, ValueError):  # the terminal hung up: SIGHUP stops the run
            return
