"""Options several commands share, added and checked in one place so they mean one thing.

* ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``: python-can's bus flags (as its
  ``add_bus_arguments()``), on every command that opens a bus (``run``, ``ecu``, ``demo``).
* ``--config``: a TOML file or the name of a shipped config (``bevhil config list``).
* ``--duration``: seconds to run, a number > 0; without it, the command's natural end.
* ``--out``: the path of what the command writes (a file or a folder, as its help says).
"""

from __future__ import annotations

import argparse
import math

from bevhil.errors import ConfigError


def add_bus_arguments(p: argparse.ArgumentParser, interface_default: str | None = None,
                      interface_help: str | None = None, channel_help: str | None = None) -> None:
    """python-can's ``-i/-c/-b``; a value not given comes from $CAN_INTERFACE, $CAN_CHANNEL,
    $CAN_BITRATE, the config's [bus], python-can's config files (in that order)."""
    p.add_argument("-i", "--interface", default=interface_default, metavar="INTERFACE",
                   help=interface_help or "python-can interface: socketcan, virtual, pcan, ... "
                                          "(default: $CAN_INTERFACE, else the config's [bus])")
    p.add_argument("-c", "--channel", default=None, metavar="CHANNEL",
                   help=channel_help or "python-can channel: can0, vcan0, PCAN_USBBUS1, ... "
                                        "(default: $CAN_CHANNEL, else the config's [bus])")
    p.add_argument("-b", "--bitrate", type=int, default=None, metavar="BIT_S",
                   help="bit rate in bit/s (default: $CAN_BITRATE, else the config's [bus], "
                        "500000)")


def add_config_argument(p: argparse.ArgumentParser, default: str = "the paper's car",
                        extra: str = "") -> None:
    p.add_argument("--config", default=None, metavar="CONFIG",
                   help=f"configuration TOML, or a shipped one by name: paper-2010, "
                        f"bev-realistic{extra} (default: {default})")


def add_duration_argument(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help=f"seconds to run, > 0 (default: {default})")


def check_bus_arguments(args: argparse.Namespace, extra: tuple[str, ...] = ()) -> None:
    """-i names an interface python-can has (or one of the command's own *extra*); -b is > 0."""
    i = getattr(args, "interface", None)
    if i is not None and i not in extra:
        import can  # the bus-facing commands load it anyway

        if i not in can.VALID_INTERFACES:
            own = "".join(f"{e} or " for e in extra)
            raise ConfigError(f"--interface: expected {own}a python-can interface "
                              f"({', '.join(sorted(can.VALID_INTERFACES))}), but got {i!r}")
    b = getattr(args, "bitrate", None)
    if b is not None and b <= 0:
        raise ConfigError(f"--bitrate: expected a bit rate > 0 in bit/s, but got {b}")


def check_duration(value: float | None, flag: str = "--duration") -> None:
    """One line for a duration that is not a finite number > 0 (None: not given)."""
    if value is None:
        return
    if not math.isfinite(value):
        raise ConfigError(f"{flag}: expected a finite number > 0 (s), but got {value:g}")
    if value <= 0:
        raise ConfigError(f"{flag}: expected a number > 0 (s), but got {value:g}")
