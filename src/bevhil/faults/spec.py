"""Fault definitions: a kind, its target and its parameters, checked and resolved to a row
of the node's fault table (:mod:`bevhil.node.fault_kernels`).

A definition is a mapping (a TOML table of a scenario, the keyword arguments of
``PlantHarness.fault``, a JSON request on the control socket), e.g.::
    {"kind": "stuck", "message": "BatteryStatus", "signal": "SOC", "value": 50.0}
    {"kind": "drop_every", "message": "MotorStatus", "every": 3}
    {"kind": "contactor_open"}

Signal values are in the signal's physical unit, as the DBC scales it (%, V, rpm, ...).
docs/faults.md lists every kind with its parameters and its effect on the wire. Errors name
the definition, the key, what was expected and what came.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from collections.abc import Mapping as AbcMapping
from typing import Any

from bevhil.errors import ConfigError
from bevhil.node import fault_kernels as fk
from bevhil.node.mapping import Binding, Mapping, MessageMap
from bevhil.node.tables import ROLE_TX, NodeTables

__all__ = ["KINDS", "Kind", "FaultDef", "FaultSpecError", "resolve", "TIMING_KEYS"]


class FaultSpecError(ConfigError):
    """A fault definition that cannot be applied (unknown kind, target or parameter)."""


@dataclasses.dataclass(frozen=True)
class Param:
    name: str
    doc: str
    default: float | None = None  # None: required
    lo: float = -math.inf
    hi: float = math.inf
    integer: bool = False


@dataclasses.dataclass(frozen=True)
class Kind:
    name: str
    code: int
    target: str  # "signal", "message", "rx", "plant"
    doc: str
    params: tuple[Param, ...] = ()


#: ``(message, signal) -> {value-table name: raw value}`` (the DBC's choices of a signal)
ChoicesOf = Callable[[str, str], AbcMapping[str, int]]


def _p(name: str, doc: str, default: float | None = None, lo: float = -math.inf, hi: float = math.inf,
       integer: bool = False) -> Param:
    return Param(name, doc, default, lo, hi, integer)


_KINDS = (
    # signal faults: what the ECU reads in a well-formed frame
    Kind("stuck", fk.SIG_STUCK, "signal", "the signal reads `value`",
         (_p("value", "physical value (the DBC's unit)"),)),
    Kind("hold", fk.SIG_HOLD, "signal", "the signal keeps the value of the fault's first frame"),
    Kind("offset", fk.SIG_OFFSET, "signal", "the signal reads the true value + `offset`",
         (_p("offset", "physical offset (the DBC's unit)"),)),
    Kind("gain", fk.SIG_GAIN, "signal", "the signal reads the true value * `gain`",
         (_p("gain", "factor"),)),
    Kind("noise", fk.SIG_NOISE, "signal",
         "the true value + Gaussian noise of standard deviation `sigma`, seeded",
         (_p("sigma", "standard deviation (the DBC's unit)", lo=0.0),
          _p("seed", "seed of the noise (the same seed, the same draws)", 1.0, 0.0, 2.0**32,
             True))),
    Kind("ramp", fk.SIG_RAMP, "signal",
         "a drift: the true value + `rate` * (seconds since the fault began)",
         (_p("rate", "drift, the DBC's unit per second"),)),
    Kind("sna", fk.SIG_RAW, "signal", "the signal's SNA (signal not available) raw value"),
    Kind("raw", fk.SIG_RAW, "signal", "the raw value `raw` (any bit pattern the field holds)",
         (_p("raw", "raw value", integer=True),)),
    Kind("value", fk.SIG_RAW, "signal", "a value-table entry by name (`name`), e.g. a fault "
         "status the true value never takes", ()),
    # message faults on a tx message
    Kind("drop", fk.MSG_DROP, "message", "every frame lost on the wire (its counter goes on)"),
    Kind("drop_every", fk.MSG_DROP_NTH, "message", "every `every`-th frame lost",
         (_p("every", "n: frames n, 2n, ... are lost", lo=2.0, hi=1e9, integer=True),)),
    Kind("burst", fk.MSG_BURST, "message", "the next `frames` frames lost, then the fault ends",
         (_p("frames", "frames lost", lo=1.0, hi=1e9, integer=True),)),
    Kind("stop", fk.MSG_STOP, "message",
         "the sender stops: no frames, the counter halts; it resumes where it stopped"),
    Kind("delay", fk.MSG_DELAY, "message",
         "each frame sent `delay_ms` later (whole loop periods)",
         (_p("delay_ms", "delay, ms", lo=0.0, hi=10000.0),)),
    Kind("duplicate", fk.MSG_DUPLICATE, "message", "each frame sent twice"),
    Kind("counter_frozen", fk.MSG_COUNTER_FROZEN, "message", "the alive counter repeats"),
    Kind("counter_skip", fk.MSG_COUNTER_SKIP, "message",
         "the alive counter jumps `steps` extra values a frame",
         (_p("steps", "extra counter steps a frame", 1.0, 1.0, 1e6, True),)),
    Kind("bad_checksum", fk.MSG_BAD_CHECKSUM, "message", "the checksum is wrong (bit 0 flipped)"),
    Kind("length", fk.MSG_LENGTH, "message", "sent with `length` data bytes (cut or zero-padded)",
         (_p("length", "data bytes", lo=0.0, hi=64.0, integer=True),)),
    Kind("wrong_id", fk.MSG_ID, "message", "sent with id `id` (`extended`: 29-bit)",
         (_p("id", "frame id", lo=0.0, hi=0x1FFFFFFF, integer=True),
          _p("extended", "1: a 29-bit id", 0.0, 0.0, 1.0, True))),
    # rx
    Kind("ignore", fk.RX_IGNORE, "rx", "a received message (the command, PlantControl) is not "
         "seen, as if lost: the command timeout runs"),
    # plant
    Kind("contactor_open", fk.PL_CONTACTOR, "plant",
         "the main contactor opens: pack current 0, no traction power"),
    Kind("weak_string", fk.PL_WEAK_STRING, "plant",
         "a fraction of the pack's parallel strings is weak (lower capacity, higher resistance)",
         (_p("fraction", "fraction of the parallel strings that are weak", lo=0.0, hi=1.0),
          _p("capacity", "a weak string's capacity, fraction of a healthy one's", 0.5, 0.01, 1.0),
          _p("resistance", "a weak string's resistance, multiple of a healthy one's", 2.0, 1.0,
             1000.0))),
    Kind("motor_derate", fk.PL_MOTOR_DERATE, "plant", "motor current capped at `current_a`",
         (_p("current_a", "current cap, A", lo=0.0),)),
    Kind("converter_derate", fk.PL_CONV_DERATE, "plant",
         "converter pack-side current capped at `current_a`",
         (_p("current_a", "current cap, A", lo=0.0),)),
    Kind("stuck_brake", fk.PL_BRAKE, "plant", "a brake drags with `force_n` at the wheels",
         (_p("force_n", "brake force, N", lo=0.0, hi=1e6),)),
    Kind("grade", fk.PL_GRADE, "plant", "the road grade steps to `percent` (100 tan angle)",
         (_p("percent", "grade, % (rise per 100 m)", lo=-100.0, hi=100.0),)),
)
KINDS: dict[str, Kind] = {k.name: k for k in _KINDS}
#: keys every definition may carry besides its kind's parameters
TIMING_KEYS = ("at", "duration")
_TARGET_KEYS = {"signal": ("message", "signal"), "message": ("message",), "rx": ("message",),
                "plant": ()}


@dataclasses.dataclass(frozen=True)
class FaultDef:
    """A checked definition resolved against a node's tables: what goes into a row."""

    kind: str
    code: int
    target: str  # "BatteryStatus.SOC", "MotorStatus", "plant"
    msg: int  # message index (-1: plant)
    bind: int  # binding index (-1: none)
    a: float
    b: float
    params: dict[str, Any]  # as given (after defaults): the events and the report show them
    at_s: float | None  # start, s since the loop's start (None: at once)
    duration_s: float  # inf: until cleared

    def describe(self) -> str:
        p = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}"
                      for k, v in self.params.items())
        return f"{self.kind} {self.target}" + (f" ({p})" if p else "")


def _number(where: str, key: str, v: Any, prm: Param) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise FaultSpecError(f"{where}: {key}: expected a number, but got {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise FaultSpecError(f"{where}: {key}: expected a finite number, but got {v!r}")
    if prm.integer and x != int(x):
        raise FaultSpecError(f"{where}: {key}: expected a whole number, but got {v!r}")
    if not prm.lo <= x <= prm.hi:
        raise FaultSpecError(f"{where}: {key}: expected {prm.lo:g} <= {key} <= {prm.hi:g}, but "
                             f"got {v!r}")
    return x


def _time(where: str, key: str, v: Any, lo_open: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise FaultSpecError(f"{where}: {key}: expected seconds (a finite number), but got {v!r}")
    x = float(v)
    if (x <= 0.0) if lo_open else (x < 0.0):
        raise FaultSpecError(f"{where}: {key}: expected {'> 0' if lo_open else '>= 0'} s, but "
                             f"got {v!r}")
    return x


def resolve(spec: AbcMapping, tables: NodeTables, mapping: Mapping, period_s: float, *,
            where: str = "fault", external_plant: bool = False,
            choices: ChoicesOf | None = None) -> FaultDef:
    """Check *spec* and resolve its target against *tables* (the node's) and *mapping*.

    *choices*: a callable ``(message, signal) -> {name: raw}`` for value-table names (the
    DBC's), used by kind ``value``."""
    if not isinstance(spec, AbcMapping):
        raise FaultSpecError(f"{where}: expected a table of fault keys, but got {spec!r}")
    name = spec.get("kind")
    if name not in KINDS:
        raise FaultSpecError(f"{where}: kind: expected one of {', '.join(KINDS)}, but got "
                             f"{name!r}")
    kind = KINDS[name]
    where = f"{where} ({name})"
    allowed = {"kind", *TIMING_KEYS, *_TARGET_KEYS[kind.target], *(p.name for p in kind.params)}
    if name == "value":
        allowed.add("name")
    extra = sorted(set(spec) - allowed)
    if extra:
        raise FaultSpecError(f"{where}: unknown key {extra[0]!r}: expected "
                             f"{', '.join(sorted(allowed - {'kind'}))}")
    if kind.target in ("signal", "message", "rx"):  # the target first: the likelier slip
        _message(where, spec.get("message"), tables, kind.target)
    params: dict[str, Any] = {}
    vals: dict[str, float] = {}
    for prm in kind.params:
        if prm.name in spec:
            vals[prm.name] = _number(where, prm.name, spec[prm.name], prm)
        elif prm.default is None:
            raise FaultSpecError(f"{where}: {prm.name}: expected {prm.doc}, but it is missing")
        else:
            vals[prm.name] = float(prm.default)
        v = vals[prm.name]
        params[prm.name] = int(v) if prm.integer else v
    at_s = None if spec.get("at") is None else _time(where, "at", spec["at"], False)
    dur = math.inf if spec.get("duration") is None else _time(where, "duration",
                                                              spec["duration"], True)
    msg_i, bind_i, target = -1, -1, "plant"
    a = b = 0.0
    if kind.target in ("signal", "message", "rx"):
        mname = spec.get("message")
        msg_i = _message(where, mname, tables, kind.target)
        assert isinstance(mname, str)  # _message checked it
        mm = _message_map(mapping, mname)
        target = mname
        if kind.target == "signal":
            sname = spec.get("signal")
            if not isinstance(sname, str):
                raise FaultSpecError(f"{where}: signal: expected a signal name of {mname}, but "
                                     f"got {sname!r}")
            bi, binding = _binding(where, mm, sname)
            bind_i = int(tables.msg[msg_i, 7]) + bi  # M_B0
            target = f"{mname}.{sname}"
            a, b = _signal_args(where, kind, vals, spec, binding, mname, sname, choices)
            if name == "value":
                params["name"] = spec["name"]
        else:
            a, b = _message_args(where, kind, vals, mm, period_s, tables, msg_i)
    else:
        if external_plant:
            raise FaultSpecError(f"{where}: plant faults need the built-in plant, but this "
                                 f"plant is an FMU (plant.fmu); signal, message and rx "
                                 f"faults work with any plant")
        a, b = _plant_args(kind, vals)
    return FaultDef(name, kind.code, target, msg_i, bind_i, a, b, params, at_s, dur)


def _message(where: str, mname: Any, tables: NodeTables, target: str) -> int:
    roles = {"signal": "a transmitted", "message": "a transmitted", "rx": "a received"}
    if not isinstance(mname, str) or mname not in tables.names or not mname:
        names = [n for i, n in enumerate(tables.names) if n and (
            (tables.msg[i, 0] == ROLE_TX) == (target != "rx"))]
        raise FaultSpecError(f"{where}: message: expected {roles[target]} message of the "
                             f"mapping ({', '.join(names)}), but got {mname!r}")
    m = tables.names.index(mname)
    if (tables.msg[m, 0] == ROLE_TX) != (target != "rx"):
        raise FaultSpecError(f"{where}: message: expected {roles[target]} message, but "
                             f"{mname} is {'sent' if target == 'rx' else 'received'} by the plant")
    return m


def _message_map(mapping: Mapping, mname: str) -> MessageMap:
    for mm in (mapping.command, mapping.control, *mapping.tx):
        if mm is not None and mm.name == mname:
            return mm
    raise AssertionError(mname)  # pragma: no cover - _message checked it


def _binding(where: str, mm: MessageMap, sname: str) -> tuple[int, Binding]:
    for i, bd in enumerate(mm.bindings):
        if bd.field.name == sname:
            if bd.kind in ("counter", "checksum", "multiplexer"):
                raise FaultSpecError(
                    f"{where}: signal: {mm.name}.{sname} is the message's {bd.kind}: expected "
                    f"a value signal (use counter_frozen, counter_skip or bad_checksum)")
            return i, bd
    names = [bd.field.name for bd in mm.bindings if bd.kind in ("quantity", "const")]
    raise FaultSpecError(f"{where}: signal: expected a signal of {mm.name} "
                         f"({', '.join(names)}), but got {sname!r}")


def _signal_args(where: str, kind: Kind, vals: dict[str, float], spec: AbcMapping, bd: Binding, mname: str,
                 sname: str, choices: ChoicesOf | None) -> tuple[float, float]:
    f = bd.field
    name = kind.name
    if name in ("sna", "raw", "value"):
        if name == "sna":
            if bd.sna is None:
                raise FaultSpecError(f"{where}: {mname}.{sname} has no SNA value in the DBC or "
                                     f"the mapping: expected a signal with one (or use raw)")
            raw = int(bd.sna)
        elif name == "raw":
            raw = int(vals["raw"])
        else:
            table = choices(mname, sname) if choices is not None else {}
            vname = spec.get("name")
            if not table:
                raise FaultSpecError(f"{where}: {mname}.{sname} has no value table in the DBC: "
                                     f"expected a signal with one (or use raw)")
            if not isinstance(vname, str) or vname not in table:
                raise FaultSpecError(f"{where}: name: expected one of {', '.join(table)} "
                                     f"({mname}.{sname}'s value table), but got {vname!r}")
            raw = int(table[vname])
        lo, hi = (-(1 << (f.length - 1)), (1 << (f.length - 1)) - 1) if f.signed else (
            0, (1 << f.length) - 1)
        if f.signed and hi < raw < (1 << f.length):  # a bit pattern given unsigned
            raw -= 1 << f.length
        if not lo <= raw <= hi:
            raise FaultSpecError(f"{where}: raw: expected {lo} <= raw <= {hi} (the {f.length}-bit "
                                 f"field {mname}.{sname}), but got {raw}")
        return float(raw), 0.0
    if bd.kind != "quantity":
        raise FaultSpecError(f"{where}: {mname}.{sname} sends a constant: expected a signal "
                             f"carrying a plant quantity for {name} (use raw, sna or value)")
    if name == "stuck":
        return vals["value"], 0.0
    if name == "offset":
        return vals["offset"], 0.0
    if name == "gain":
        return vals["gain"], 0.0
    if name == "noise":
        return vals["sigma"], vals["seed"]
    if name == "ramp":
        return vals["rate"], 0.0
    return 0.0, 0.0  # hold


def _message_args(where: str, kind: Kind, vals: dict[str, float], mm: MessageMap, period_s: float,
                  tables: NodeTables, m: int) -> tuple[float, float]:
    name = kind.name
    if name == "delay":
        cycles = round(vals["delay_ms"] * 1e-3 / period_s)
        if cycles < 1:
            raise FaultSpecError(f"{where}: delay_ms: expected at least one loop period "
                                 f"({period_s * 1e3:g} ms), but got {vals['delay_ms']:g}")
        return float(cycles), 0.0
    if name in ("counter_frozen", "counter_skip") and mm.counter is None:
        raise FaultSpecError(f"{where}: message: {mm.name} has no alive counter: expected a "
                             f"message with one")
    if name == "bad_checksum" and mm.checksum is None:
        raise FaultSpecError(f"{where}: message: {mm.name} has no checksum: expected a message "
                             f"with one")
    if name == "length":
        n = int(vals["length"])
        if mm.fd:
            ok = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
            if n not in ok:
                raise FaultSpecError(f"{where}: length: expected a CAN FD length "
                                     f"({', '.join(map(str, ok))}), but got {n}")
        elif n > 8:
            raise FaultSpecError(f"{where}: length: expected 0..8 for the classic frame "
                                 f"{mm.name}, but got {n}")
        return float(n), 0.0
    if name == "wrong_id":
        ident, ext = int(vals["id"]), int(vals["extended"])
        if not ext and ident > 0x7FF:
            raise FaultSpecError(f"{where}: id: expected an 11-bit id (<= 0x7FF) or "
                                 f"extended = 1, but got {ident:#x}")
        return float(ident), float(ext)
    for key in ("every", "frames", "steps"):
        if key in vals:
            return vals[key], 0.0
    return 0.0, 0.0


def _plant_args(kind: Kind, vals: dict[str, float]) -> tuple[float, float]:
    name = kind.name
    if name == "weak_string":
        # a fraction f of the parallel strings at capacity c and resistance r times a healthy
        # one's, lumped: capacity (1 - f) + f c of the pack's, conductance (1 - f) + f / r
        f, c, r = vals["fraction"], vals["capacity"], vals["resistance"]
        fade = f * (1.0 - c)
        rise = 1.0 / ((1.0 - f) + f / r) - 1.0
        return fade, rise
    if name == "grade":
        return math.atan(vals["percent"] / 100.0), 0.0
    if name in ("motor_derate", "converter_derate"):
        return max(vals["current_a"], 1e-9), 0.0  # 0 would read as "no cap": a tiny cap
    if name == "stuck_brake":
        return vals["force_n"], 0.0
    return 0.0, 0.0  # contactor_open
