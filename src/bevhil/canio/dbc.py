"""Load the DBC once at start-up and check it against the plant's signal map.

The loop never touches cantools objects: :func:`load_and_check` validates the file, and
the plant node's mapping (:mod:`bevhil.node.mapping`) turns it into flat tables.

Every error is a :class:`~bevhil.errors.DbcError` with a one-line message of the form
``<file>: <thing>: expected X, but got Y`` (or ``..., but it is missing``).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from typing import Literal

import cantools
from cantools.database.can import Database, Message, Signal

from bevhil.errors import DbcError

__all__ = [
    "PLANT_NODE",
    "SignalSpec",
    "MessageSpec",
    "SIGNAL_MAP",
    "load_dbc",
    "check_signal_map",
    "cycle_times_ms",
    "load_and_check",
    "signal_range",
]

log = logging.getLogger(__name__)

#: Node name of the plant in the DBC (sender of statuses, receiver of commands).
PLANT_NODE = "PLANT"

Direction = Literal["rx", "tx"]


@dataclass(frozen=True)
class SignalSpec:
    """What the plant needs from one signal.

    ``bits``: exact length (counters, checksums, flags); ``min_bits``: lower bound.
    ``signed``: required signedness (None: either). ``covers``: a physical interval the signal
    must be able to carry (DBC [min|max] intersected with what the raw bits can represent).
    ``resolution``: the largest acceptable scale factor (LSB). ``units``: accepted spellings
    (empty: not checked). ``choices``: value-table entries that must exist (value -> name).
    ``whole_byte``: the signal must occupy exactly one byte (the CRC).
    """

    bits: int | None = None
    min_bits: int | None = None
    signed: bool | None = None
    covers: tuple[float, float] | None = None
    resolution: float | None = None
    units: tuple[str, ...] = ()
    choices: dict[int, str] = field(default_factory=dict)
    whole_byte: bool = False


@dataclass(frozen=True)
class MessageSpec:
    """What the plant needs from one message.

    ``direction`` is seen from the plant: ``"rx"`` received (ECU/tester sends it),
    ``"tx"`` sent by the plant. ``cyclic`` messages need a ``GenMsgCycleTime`` > 0;
    ``dlc`` (if given) is the exact frame length required. ``signals`` lists the signals
    checked, in the DBC's terms.
    """

    direction: Direction
    cyclic: bool
    signals: dict[str, SignalSpec]
    dlc: int | None = None


_NM = ("N*m", "Nm", "N.m")
_PCT = ("%",)
_FLAG = SignalSpec(bits=1, signed=False)

#: The plant's required messages and signals, by name.
SIGNAL_MAP: dict[str, MessageSpec] = {
    "MotorCommand": MessageSpec("rx", True, dlc=8, signals={
        "TorqueRequest": SignalSpec(min_bits=12, signed=True, covers=(-300.0, 300.0),
                                    resolution=0.1, units=_NM),
        "SpeedRequest": SignalSpec(min_bits=15, signed=True, covers=(-12000.0, 12000.0),
                                   resolution=1.0, units=("rpm", "1/min")),
        "ControlMode": SignalSpec(min_bits=2, signed=False,
                                  choices={0: "Off", 1: "Torque", 2: "Speed"}),
        "Enable": _FLAG,
        "AliveCounter": SignalSpec(bits=4, signed=False),
        "Checksum": SignalSpec(bits=8, signed=False, whole_byte=True),
    }),
    "PlantControl": MessageSpec("rx", False, signals={
        "Command": SignalSpec(min_bits=3, signed=False, choices={
            0: "NoOp", 1: "SetGrade", 2: "ReleaseGrade", 3: "SetSOC",
            4: "Reset", 5: "Pause", 6: "Resume"}),
        "GradeValue": SignalSpec(min_bits=8, signed=True, covers=(-30.0, 30.0),
                                 resolution=0.1, units=_PCT),
        "SOCValue": SignalSpec(min_bits=8, covers=(0.0, 100.0), resolution=0.1, units=_PCT),
    }),
    "MotorStatus": MessageSpec("tx", True, signals={
        "MotorSpeed": SignalSpec(min_bits=15, signed=True, covers=(-12000.0, 12000.0),
                                 resolution=1.0, units=("rpm", "1/min")),
        "MotorTorque": SignalSpec(min_bits=12, signed=True, covers=(-300.0, 300.0),
                                  resolution=0.1, units=_NM),
        "MotorCurrent": SignalSpec(min_bits=12, signed=True, covers=(-500.0, 500.0),
                                   resolution=1.0, units=("A",)),
        "MotorVoltage": SignalSpec(min_bits=10, signed=True, covers=(-800.0, 800.0),
                                   resolution=1.0, units=("V",)),
        "CommandCounterEcho": SignalSpec(bits=4, signed=False),
    }),
    "BatteryStatus": MessageSpec("tx", True, signals={
        "PackVoltage": SignalSpec(min_bits=14, covers=(0.0, 1000.0), resolution=0.1,
                                  units=("V",)),
        "PackCurrent": SignalSpec(min_bits=14, signed=True, covers=(-1000.0, 1000.0),
                                  resolution=0.1, units=("A",)),
        "SOC": SignalSpec(min_bits=10, covers=(0.0, 100.0), resolution=0.1, units=_PCT),
    }),
    "BatteryLimits": MessageSpec("tx", True, signals={
        "MaxDischargeCurrent": SignalSpec(min_bits=10, covers=(0.0, 1000.0), resolution=1.0,
                                          units=("A",)),
        "MaxChargeCurrent": SignalSpec(min_bits=10, covers=(0.0, 1000.0), resolution=1.0,
                                       units=("A",)),
    }),
    "VehicleStatus": MessageSpec("tx", True, signals={
        "VehicleSpeed": SignalSpec(min_bits=12, signed=True, covers=(-50.0, 250.0),
                                   resolution=0.1, units=("km/h", "kph")),
        "Grade": SignalSpec(min_bits=8, signed=True, covers=(-30.0, 30.0), resolution=0.1,
                            units=_PCT),
        "Odometer": SignalSpec(min_bits=24, covers=(0.0, 1.0e6), resolution=1.0,
                               units=("m",)),
    }),
    "PlantStatus": MessageSpec("tx", True, signals={
        "PlantState": SignalSpec(min_bits=3, signed=False, choices={
            0: "Init", 1: "Ready", 2: "Running", 3: "SafeState", 4: "Fault"}),
        "CommandTimeout": _FLAG,
        "ChecksumError": _FLAG,
        "CounterError": _FLAG,
        "OutOfRange": _FLAG,
        "Overrun": _FLAG,
        "BatteryLimit": _FLAG,
        "LatenessMax": SignalSpec(min_bits=8, signed=False, units=("us",)),
        "SimTime": SignalSpec(min_bits=24, covers=(0.0, 100000.0), resolution=0.01,
                              units=("s",)),
    }),
}


def _one_line(text: object) -> str:
    """``text`` on one line, control characters escaped: cantools quotes the offending DBC
    text, and raw bytes such as NUL or ESC from a corrupted file must not reach a terminal."""
    return "".join(ch if ch.isprintable() else ascii(ch)[1:-1]
                   for ch in " ".join(str(text).split()))


def load_dbc(path: str | os.PathLike[str]) -> Database:
    """Load ``path`` as a DBC with ``strict=True`` (overlaps and overflows are errors).

    Raises :class:`DbcError` ``<path>: expected a valid DBC file, but got <reason>`` for any
    read or parse error, on one line.
    """
    name = os.fspath(path)
    try:
        db = cantools.database.load_file(name, database_format="dbc", strict=True)
    except OSError as exc:
        raise DbcError(f"{name}: expected a readable DBC file, but got "
                       f"{type(exc).__name__}: {_one_line(exc.strerror or exc)}") from exc
    except Exception as exc:  # cantools raises ParseError, UnsupportedDatabaseFormatError, ...
        reason = getattr(exc, "e_dbc", None) or exc
        raise DbcError(f"{name}: expected a valid DBC file, but got "
                       f"{_one_line(reason)}") from exc
    if not isinstance(db, Database):
        raise DbcError(f"{name}: expected a CAN database, but got {type(db).__name__}")
    return db


def signal_range(sig: Signal) -> tuple[float, float]:
    """Physical interval a cantools signal can carry: DBC [min|max] within the raw range."""
    if sig.is_signed:
        raw_lo, raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
    else:
        raw_lo, raw_hi = 0, (1 << sig.length) - 1
    a = raw_lo * sig.scale + sig.offset
    b = raw_hi * sig.scale + sig.offset
    lo, hi = min(a, b), max(a, b)
    if sig.minimum is not None:
        lo = max(lo, float(sig.minimum))
    if sig.maximum is not None:
        hi = min(hi, float(sig.maximum))
    return lo, hi


def _fmt(x: float) -> str:
    return f"{x:g}"


def _check_signal(name: str, msg: Message, sig: Signal, spec: SignalSpec, msg_name: str) -> None:
    where = f'{name}: signal "{sig.name}" in message "{msg_name}"'
    if sig.byte_order != "little_endian":
        raise DbcError(f"{where}: expected little_endian byte order, but got {sig.byte_order}")
    if sig.is_float:
        raise DbcError(f"{where}: expected an integer signal, but got an IEEE float signal")
    if spec.bits is not None and sig.length != spec.bits:
        raise DbcError(f"{where}: expected {spec.bits} bits, but got {sig.length}")
    if spec.min_bits is not None and sig.length < spec.min_bits:
        raise DbcError(f"{where}: expected at least {spec.min_bits} bits, but got {sig.length}")
    if spec.signed is not None and sig.is_signed != spec.signed:
        want, got = ("signed", "unsigned") if spec.signed else ("unsigned", "signed")
        raise DbcError(f"{where}: expected a {want} signal, but got {got}")
    if spec.whole_byte and sig.start % 8 != 0:
        raise DbcError(f"{where}: expected a signal filling one whole byte, "
                       f"but it starts at bit {sig.start}")
    if spec.units and (sig.unit or "") not in spec.units:
        raise DbcError(f'{where}: expected unit "{spec.units[0]}", but got "{sig.unit or ""}"')
    if spec.resolution is not None and abs(sig.scale) > spec.resolution * (1 + 1e-9):
        raise DbcError(f"{where}: expected a resolution of {_fmt(spec.resolution)} or finer, "
                       f"but got {_fmt(abs(sig.scale))}")
    if spec.covers is not None:
        lo, hi = signal_range(sig)
        want_lo, want_hi = spec.covers
        tol = abs(sig.scale)
        if lo > want_lo + tol or hi < want_hi - tol:
            raise DbcError(f"{where}: expected a range covering {_fmt(want_lo)}..{_fmt(want_hi)}"
                           f" {sig.unit or ''}".rstrip()
                           + f", but got {_fmt(lo)}..{_fmt(hi)}")
    if spec.choices:
        table = {int(k): str(v) for k, v in (sig.choices or {}).items()}
        if not table:
            want = ", ".join(f"{v}={k}" for k, v in spec.choices.items())
            raise DbcError(f"{where}: expected a value table with {want}, but got none")
        for value, label in spec.choices.items():
            if value not in table:
                raise DbcError(f'{where}: expected value {value} named "{label}", '
                               f"but it is missing")
            if table[value] != label:
                raise DbcError(f'{where}: expected value {value} named "{label}", '
                               f'but got "{table[value]}"')


def check_signal_map(db: Database, path: str | os.PathLike[str],
                     signal_map: dict[str, MessageSpec] | None = None,
                     plant_node: str = PLANT_NODE) -> dict[str, int]:
    """Check ``db`` against ``signal_map`` (default :data:`SIGNAL_MAP`).

    ``path`` only names the file in error messages. Checks, in this order per message:
    presence, standard 11-bit classic-CAN frame, DLC (when required), direction (the plant is
    a sender of ``tx`` messages and not of ``rx`` ones), ``GenMsgCycleTime`` > 0 for cyclic
    messages, then each signal (presence, byte order, length, signedness, unit, resolution,
    range, value table).

    Returns :func:`cycle_times_ms` of ``db``. Raises :class:`DbcError` on the first mismatch.
    """
    name = os.fspath(path)
    smap = SIGNAL_MAP if signal_map is None else signal_map
    by_name = {m.name: m for m in db.messages}
    for msg_name, mspec in smap.items():
        msg = by_name.get(msg_name)
        if msg is None:
            raise DbcError(f'{name}: expected message "{msg_name}", but it is missing')
        where = f'{name}: message "{msg_name}"'
        if msg.is_extended_frame:
            raise DbcError(f"{where}: expected a standard 11-bit frame id, "
                           f"but got extended id 0x{msg.frame_id:X}")
        if getattr(msg, "is_fd", False):
            raise DbcError(f"{where}: expected a classic CAN frame, but got CAN FD")
        if mspec.dlc is not None and msg.length != mspec.dlc:
            raise DbcError(f"{where}: expected DLC {mspec.dlc}, but got {msg.length}")
        senders = list(msg.senders or [])
        if mspec.direction == "tx" and plant_node not in senders:
            raise DbcError(f'{where}: expected sender "{plant_node}", '
                           f'but got "{",".join(senders)}"')
        if mspec.direction == "rx" and plant_node in senders:
            raise DbcError(f'{where}: expected a sender other than "{plant_node}", '
                           f'but got "{",".join(senders)}"')
        if mspec.cyclic:
            attrs = msg.dbc.attributes if msg.dbc is not None else {}
            attr = attrs.get("GenMsgCycleTime")
            if attr is None:
                raise DbcError(f'{where}: expected attribute "GenMsgCycleTime", '
                               f"but it is missing")
            if not (msg.cycle_time or 0) > 0:
                raise DbcError(f'{where}: expected "GenMsgCycleTime" > 0 ms, '
                               f"but got {attr.value}")
        sigs = {s.name: s for s in msg.signals}
        for sig_name, sspec in mspec.signals.items():
            sig = sigs.get(sig_name)
            if sig is None:
                raise DbcError(f'{where}: expected signal "{sig_name}", but it is missing')
            _check_signal(name, msg, sig, sspec, msg_name)
    return cycle_times_ms(db)


def cycle_times_ms(db: Database) -> dict[str, int]:
    """``{message name: GenMsgCycleTime in ms}`` for every message with a cycle time > 0."""
    out: dict[str, int] = {}
    for msg in db.messages:
        ct = msg.cycle_time
        if ct is not None and ct > 0 and math.isfinite(ct):
            out[msg.name] = int(ct)
    return out


def load_and_check(path: str | os.PathLike[str],
                   signal_map: dict[str, MessageSpec] | None = None) -> tuple[Database, dict[str, int]]:
    """:func:`load_dbc` then :func:`check_signal_map`; returns ``(db, cycle_times_ms)``."""
    db = load_dbc(path)
    cycles = check_signal_map(db, path, signal_map)
    log.info("DBC %s: %d messages, cycle times %s ms", os.fspath(path), len(db.messages),
             cycles)
    return db, cycles
