"""The names in a run directory and the rules for the CAN log's name.

A run directory (docs/hil-loop.md, "Run directory and formats")::

    meta.json       config, settings, machine facts at start; the recording's counts at stop
    can.blf         the CAN log (name from recording.can_log / --can-log; its suffix picks
                    the format: .asc .blf .csv .log .trc, or .mf4 for ASAM MDF4)
    can.mf4.part    only while an MF4 run records (or after its writer was killed): the
                    frames and trace rows spooled for the MF4, which is written at close
    trace.csv       the plant trace
    timing.bin      one row per loop cycle
    events.jsonl    warnings, errors and the recorder's own events, one JSON object a line

``latest`` (a symbolic link next to the run folders made by ``--record-in``) names the
newest run.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from bevhil.errors import ConfigError

if TYPE_CHECKING:  # annotations only
    from bevhil.config import Config

__all__ = ["META_FILE", "TRACE_FILE", "TIMING_FILE", "EVENTS_FILE", "LATEST", "PART_SUFFIX",
           "CAN_FORMATS", "RESERVED", "RunDirError", "check_can_log", "can_log_names",
           "check_recording", "part_name"]

META_FILE = "meta.json"
TRACE_FILE = "trace.csv"
TIMING_FILE = "timing.bin"
EVENTS_FILE = "events.jsonl"
LATEST = "latest"
#: suffix of the spool an MF4 CAN log is written from at close
PART_SUFFIX = ".part"

#: CAN log suffix -> format name
CAN_FORMATS = {".asc": "Vector ASC", ".blf": "Vector BLF", ".csv": "python-can CSV",
               ".log": "candump -L", ".trc": "PEAK TRC", ".mf4": "ASAM MDF4"}

#: names bevhil itself writes into a run directory (a CAN log may not take them)
RESERVED = frozenset({META_FILE, TRACE_FILE, TIMING_FILE, EVENTS_FILE, LATEST,
                      "report.json", "report.png", "report.html", "fig.png", "demo.json",
                      "ecu"})


class RunDirError(ConfigError):
    """A run directory that cannot be used (it holds an earlier run, or is not a folder)."""


def _suffixes() -> str:
    s = sorted(CAN_FORMATS)
    return ", ".join(s[:-1]) + " or " + s[-1]


def check_can_log(name: object, what: str = "recording.can_log") -> str:
    """``name`` if it is a usable CAN log file name, else a one-line ConfigError."""
    if not isinstance(name, str):
        raise ConfigError(f"{what}: expected a file name, but got {name!r}")
    suffix = Path(name).suffix.lower()
    if (not name or "/" in name or "\\" in name or name.startswith(".")
            or Path(name).name != name):
        raise ConfigError(f"{what}: expected a plain file name inside the run directory "
                          f"(no folder, not hidden), but got {name!r}")
    if suffix not in CAN_FORMATS or Path(name).stem == "":
        raise ConfigError(f"{what}: expected a file name ending in {_suffixes()}, "
                          f"but got {name!r}")
    if suffix == ".mf4":

        if importlib.util.find_spec("asammdf") is None:
            raise ConfigError(f"{what}: expected asammdf to be installed for an .mf4 CAN log "
                              f"(pip install 'bevhil[mf4]'), but got {name!r} without it")
    if name in RESERVED:  # of bevhil's own names only trace.csv has a CAN log suffix
        own = ", ".join(sorted(n for n in RESERVED if Path(n).suffix in CAN_FORMATS))
        raise ConfigError(f"{what}: expected a name other than bevhil's own {own}, "
                          f"but got {name!r}")
    return name


def can_log_names(value: str | Iterable[object], what: str = "recording.can_log") -> tuple[str, ...]:
    """One or several CAN log names (a str or an iterable of str), checked, in order,
    without repeats."""
    names = [value] if isinstance(value, str) else list(value)
    if not names:
        raise ConfigError(f"{what}: expected at least one CAN log file name, but got none")
    out: list[str] = []
    for n in names:
        name = check_can_log(n, what)  # n itself, checked
        if name not in out:
            out.append(name)
    return tuple(out)


def with_format(name: str, fmt: str | None) -> str:
    """``name`` with its suffix replaced by ``fmt`` (``"mf4"``, ``".blf"``; None or
    ``"auto"``: unchanged)."""
    if not fmt or fmt == "auto":
        return name
    suffix = fmt if fmt.startswith(".") else "." + fmt
    if suffix.lower() not in CAN_FORMATS:
        raise ConfigError(f"recording.format: expected auto or one of "
                          f"{', '.join(s[1:] for s in sorted(CAN_FORMATS))}, but got {fmt!r}")
    return str(Path(name).with_suffix(suffix.lower()))


def check_recording(cfg: Config, can_logs: Iterable[str] | str | None = None) -> tuple[str, ...]:
    """The CAN log names of a run of ``cfg`` (``can_logs`` from the command line, else
    ``recording.can_log`` and, if the schema has it, ``recording.format``), checked; errors
    name the config file and key."""
    rec = cfg.recording
    if can_logs is not None:
        return can_log_names(can_logs, "--can-log")
    try:
        name = with_format(rec.can_log, getattr(rec, "format", None))
        return can_log_names(name, f"{cfg.source}: recording.can_log")
    except ConfigError as exc:
        text = str(exc)
        if not text.startswith(f"{cfg.source}: "):
            text = f"{cfg.source}: {text}"
        raise ConfigError(text) from None


def part_name(can_log: str) -> str:
    """The spool an MF4 CAN log is written from (``can.mf4`` -> ``can.mf4.part``)."""
    return can_log + PART_SUFFIX
