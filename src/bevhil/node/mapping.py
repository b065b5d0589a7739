"""The mapping: which message and signal of an ECU's DBC carries each plant input and output.

A mapping is a TOML file (format in docs/mapping.md; bevhil's own, the default, is
``bevhil/data/bevhil-mapping.toml``). :func:`load_mapping` reads it, checks it against its
DBC and returns a :class:`Mapping` whose every binding is resolved to bit positions,
scales and conversion factors; :mod:`bevhil.node.tables` flattens that for the compiled
cycle. Every error is one line: ``<file>: <where>: expected <what>, but got <what came>``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping as MappingABC
from pathlib import Path
from typing import Any

from cantools.database.can import Database, Message, Signal

from bevhil.canio.dbc import load_and_check, load_dbc
from bevhil.canio.dbcpath import resolve_dbc_path
from bevhil.config.fields import show
from bevhil.config.load import read_toml
from bevhil.config.schema import Config
from bevhil.errors import ConfigError
from bevhil.node import e2e as e2e_mod
from bevhil.node import quantities as q

__all__ = ["Binding", "MessageMap", "Mapping", "load_mapping", "mapping_from_dict", "default_mapping_path"]

DEFAULT_BUS = "main"
_BINDING_KEYS = {"signal", "output", "unit", "factor", "add", "invert", "positive", "values",
                 "sna", "value", "raw"}
_FIELD_KEYS = {"signal"}


def default_mapping_path() -> Path:
    """bevhil's own mapping (for ``dbc/bevhil.dbc``)."""
    return Path(__file__).resolve().parents[1] / "data" / "bevhil-mapping.toml"


@dataclasses.dataclass(frozen=True)
class Field:
    """Where a signal's raw bits are, and how raw maps to physical (DBC)."""

    name: str
    start: int
    length: int
    big_endian: bool
    signed: bool
    scale: float
    offset: float
    minimum: float  # physical, the DBC's [min|max] within what the raw bits carry
    maximum: float
    mux: int  # multiplexer value this signal belongs to, -1: always present
    raw_min: int
    raw_max: int


@dataclasses.dataclass(frozen=True)
class Binding:
    """One signal of one message and what it carries.

    kind: ``"quantity"`` (an input or output: ``quantity``), ``"const"`` (``const`` physical
    value sent), ``"counter"`` / ``"checksum"`` (E2E fields) or ``"multiplexer"``.
    Conversion: signal = factor * SI + add (``conv`` = CONV_TAN_PCT: 100 tan(SI));
    enumerations: ``enum`` is ((canonical, raw), ...).
    """

    field: Field
    kind: str
    quantity: str = ""
    const: float = 0.0
    conv: int = q.CONV_LINEAR
    factor: float = 1.0
    add: float = 0.0
    enum: tuple[tuple[int, int], ...] = ()
    sna: int | None = None


@dataclasses.dataclass(frozen=True)
class MessageMap:
    name: str
    role: str  # "command", "control" or "tx"
    bus: str
    frame_id: int
    extended: bool
    fd: bool
    brs: bool
    length: int
    cycle_ms: float  # tx: send period; rx: 0
    bindings: tuple[Binding, ...]
    mux_values: tuple[int, ...]  # tx: cycled through; () if not multiplexed
    e2e: dict | None  # checksum spec for bevhil.node.e2e.build, or None
    e2e_row: Any  # its parameter row (numpy int64), or None
    checksum: Field | None
    counter: Field | None
    max_counter_delta: int
    timeout_s: float | None  # command: None = loop.command_timeout_s
    reserved_mask: bytes  # bits no signal covers (must be 0 on receive)


@dataclasses.dataclass(frozen=True)
class Mapping:
    source: str
    dbc_path: str
    buses: dict[str, dict[str, Any]]
    command: MessageMap
    control: MessageMap | None
    tx: tuple[MessageMap, ...]

    @property
    def messages(self) -> tuple[MessageMap, ...]:
        rx = (self.command,) + ((self.control,) if self.control is not None else ())
        return rx + self.tx

    def bus_names(self) -> tuple[str, ...]:
        return tuple(self.buses)


# ---------------------------------------------------------------- helpers


class _Ctx:
    def __init__(self, source: str) -> None:
        self.source = source

    def err(self, where: str, expected: str, got: Any) -> ConfigError:
        shown = got if isinstance(got, str) and got.startswith("<") else show(got)
        where = where[1:] if where.startswith(".") else where
        return ConfigError(f"{self.source}: {where}: expected {expected}, but got {shown}")


def _table(ctx: _Ctx, value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise ctx.err(where, "a table", value)
    return value


def _keys(ctx: _Ctx, table: dict, allowed: set[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            raise ctx.err(f"{where}.{key}", f"one of the keys {', '.join(sorted(allowed))}", f"<unknown key {key!r}>")


def _number(ctx: _Ctx, value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ctx.err(where, "a finite number", value)
    return float(value)


def _field(ctx: _Ctx, msg: Message, sig: Signal, where: str) -> Field:
    if sig.is_float:
        raise ctx.err(where, "an integer signal (IEEE float signals are not supported)", f"<float signal {sig.name}>")
    lo_raw = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi_raw = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    ends = sorted((lo_raw * sig.scale + sig.offset, hi_raw * sig.scale + sig.offset))
    lo = ends[0] if sig.minimum is None else max(ends[0], float(sig.minimum))
    hi = ends[1] if sig.maximum is None else min(ends[1], float(sig.maximum))
    if sig.minimum is not None and sig.maximum is not None and sig.minimum == sig.maximum == 0:
        lo, hi = ends  # [0|0] in a DBC means "no range given"
    mux = -1
    if sig.multiplexer_ids:
        if len(sig.multiplexer_ids) != 1:
            raise ctx.err(where, "a signal of one multiplexer value", f"<values {list(sig.multiplexer_ids)}>")
        mux = int(sig.multiplexer_ids[0])
    return Field(sig.name, int(sig.start), int(sig.length), sig.byte_order == "big_endian",
                 bool(sig.is_signed), float(sig.scale), float(sig.offset), float(lo), float(hi),
                 mux, lo_raw, hi_raw)


def _bit_positions(f: Field) -> list[int]:
    """Linear bit numbers (byte*8 + bit) a field occupies."""
    if not f.big_endian:
        return [f.start + i for i in range(f.length)]
    out, pos = [], f.start
    for _ in range(f.length):
        out.append(pos)
        pos = pos - 1 if pos % 8 else pos + 15
    return out


def _choice_raw(ctx: _Ctx, sig: Signal, value: Any, where: str) -> int:
    """A raw value given as an integer or as a name of the signal's value table."""
    if isinstance(value, str):
        for raw, name in (sig.choices or {}).items():
            if str(name) == value:
                return int(raw)
        names = ", ".join(str(n) for n in (sig.choices or {}).values()) or "none"
        raise ctx.err(where, f"a name of {sig.name}'s value table ({names})", value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.err(where, "an integer raw value or a value-table name", value)
    return int(value)


def _check_raw(ctx: _Ctx, f: Field, raw: int, where: str) -> None:
    if not f.raw_min <= raw <= f.raw_max:
        raise ctx.err(where, f"a raw value {f.name} can carry ({f.raw_min}..{f.raw_max})", raw)


# ---------------------------------------------------------------- bindings


def _binding(ctx: _Ctx, msg: Message, sig: Signal, spec: Any, role: str, where: str, name_is_signal: bool) -> Binding:
    """One entry of a message's ``signals`` table."""
    if isinstance(spec, str):
        spec = {"output": spec} if role == "tx" else {"signal": spec}
    spec = _table(ctx, spec, where)
    _keys(ctx, spec, _BINDING_KEYS, where)
    f = _field(ctx, msg, sig, where)
    if "value" in spec or "raw" in spec:
        if "value" in spec and "raw" in spec:
            raise ctx.err(where, "one of value or raw", "<both>")
        if "raw" in spec:
            raw = _choice_raw(ctx, sig, spec["raw"], f"{where}.raw")
            _check_raw(ctx, f, raw, f"{where}.raw")
            const = raw * f.scale + f.offset
        elif isinstance(spec["value"], str) and name_is_signal:
            raw = _choice_raw(ctx, sig, spec["value"], f"{where}.value")
            _check_raw(ctx, f, raw, f"{where}.value")
            const = raw * f.scale + f.offset
        else:
            const = _number(ctx, spec["value"], f"{where}.value")
            if not f.minimum - 1e-9 * max(1.0, abs(f.minimum)) <= const <= f.maximum + 1e-9 * max(1.0, abs(f.maximum)):
                raise ctx.err(f"{where}.value", f"a value in {f.name}'s range [{f.minimum:g}, {f.maximum:g}]", const)
        return Binding(f, "const", const=const)
    qty = spec.get("output")
    if qty is None:
        raise ctx.err(where, "an output name (output = ...) or a constant (value = ...)", "<neither>")
    table = q.OUTPUTS if role == "tx" else q.INPUTS
    if qty not in table:
        raise ctx.err(f"{where}.output", f"one of {', '.join(table)}", qty)
    family = table[qty][0]
    enum: tuple[tuple[int, int], ...]
    conv, factor, add, enum, sna = q.CONV_LINEAR, 1.0, 0.0, (), None
    if family.startswith("enum:"):
        members = q.ENUMS[family[5:]]
        values = spec.get("values")
        if values is None:
            enum = tuple((i, i) for i in range(len(members)))
        else:
            values = _table(ctx, values, f"{where}.values")
            pairs = []
            for key, val in values.items():
                if key not in members:
                    raise ctx.err(f"{where}.values.{key}", f"one of {', '.join(members)}", key)
                raw = _choice_raw(ctx, sig, val, f"{where}.values.{key}")
                _check_raw(ctx, f, raw, f"{where}.values.{key}")
                pairs.append((members.index(key), raw))
            if role == "tx":
                missing = [m for i, m in enumerate(members) if i not in {c for c, _ in pairs}]
                if missing:
                    raise ctx.err(f"{where}.values", f"a raw value for every member ({', '.join(members)})",
                                  f"<none for {', '.join(missing)}>")
            enum = tuple(pairs)
        for key in ("unit", "factor", "add", "invert", "positive"):
            if key in spec:
                raise ctx.err(f"{where}.{key}", f"no {key} for the enumeration {qty}", spec[key])
    elif family in ("flag", "count"):
        for key in ("unit", "factor", "add", "positive", "values"):
            if key in spec:
                raise ctx.err(f"{where}.{key}", f"no {key} for {qty} ({family})", spec[key])
    else:
        if "factor" in spec:
            factor = _number(ctx, spec["factor"], f"{where}.factor")
            if factor == 0:
                raise ctx.err(f"{where}.factor", "a factor other than 0", 0)
        else:
            unit = spec.get("unit", sig.unit or "")
            if not isinstance(unit, str):
                raise ctx.err(f"{where}.unit", "a string", unit)
            got = q.conversion(family, unit)
            if got is None:
                known = ", ".join(repr(u) for u in q.UNITS[family])
                src = "its unit" if "unit" in spec else f"the DBC unit of {sig.name}"
                raise ctx.err(f"{where}.unit", f"{src} to be one for {qty} ({known}), or factor = ...",
                              unit if unit else "<no unit>")
            conv, factor = got
        add = _number(ctx, spec.get("add", 0.0), f"{where}.add")
        if "values" in spec:
            raise ctx.err(f"{where}.values", f"no value table for {qty} (not an enumeration)", spec["values"])
    sign = 1.0
    if "invert" in spec:
        if not isinstance(spec["invert"], bool):
            raise ctx.err(f"{where}.invert", "true or false", spec["invert"])
        sign = -1.0 if spec["invert"] else 1.0
    if "positive" in spec:
        natural = {"pack_current": "discharge", "pack_power": "discharge"}.get(qty)
        if natural is None:
            raise ctx.err(f"{where}.positive", "positive only for pack_current or pack_power", spec["positive"])
        if spec["positive"] not in ("charge", "discharge"):
            raise ctx.err(f"{where}.positive", '"charge" or "discharge"', spec["positive"])
        if spec["positive"] != natural:
            sign = -sign
    if "sna" in spec:
        sna = _choice_raw(ctx, sig, spec["sna"], f"{where}.sna")
        _check_raw(ctx, f, sna, f"{where}.sna")
    return Binding(f, "quantity", quantity=qty, conv=conv, factor=factor * sign, add=add, enum=enum, sna=sna)


def _message(ctx: _Ctx, db: Database, spec: Any, role: str, where: str, buses: dict) -> MessageMap:
    spec = _table(ctx, spec, where)
    allowed = {"message", "bus", "signals", "counter", "checksum", "brs"}
    allowed |= {"timeout_s"} if role == "command" else set()
    allowed |= {"cycle_ms", "mux_values"} if role == "tx" else set()
    _keys(ctx, spec, allowed, where)
    name = spec.get("message")
    if not isinstance(name, str):
        raise ctx.err(f"{where}.message", "a message name of the DBC", name if name is not None else "<none>")
    try:
        msg = db.get_message_by_name(name)
    except KeyError:
        close = sorted(m.name for m in db.messages if m.name.lower()[:4] == name.lower()[:4])[:5]
        hint = f" (similar: {', '.join(close)})" if close else ""
        raise ctx.err(f"{where}.message", f"a message of the DBC{hint}", name) from None
    where = f"{where} {name}"
    bus = spec.get("bus", DEFAULT_BUS)
    if bus not in buses:
        raise ctx.err(f"{where}.bus", f"one of the buses {', '.join(buses)}", bus)
    sigs = {s.name: s for s in msg.signals}
    bindings: list[Binding] = []
    used: dict[str, str] = {}

    def take(signame: Any, what: str) -> Any:
        if not isinstance(signame, str) or signame not in sigs:
            raise ctx.err(what, f"a signal of {name} ({', '.join(sigs)})", signame if signame is not None else "<none>")
        if signame in used:
            raise ctx.err(what, f"a signal not bound already ({signame} carries {used[signame]})", signame)
        return sigs[signame]

    e2e = checksum = counter = None
    max_delta = 1
    if "checksum" in spec:
        cs = dict(_table(ctx, spec["checksum"], f"{where}.checksum"))
        sig = take(cs.pop("signal", None), f"{where}.checksum.signal")
        checksum = _field(ctx, msg, sig, f"{where}.checksum")
        used[sig.name] = "the checksum"
        bindings.append(Binding(checksum, "checksum"))
        if "scheme" not in cs:
            raise ctx.err(f"{where}.checksum.scheme", "a checksum scheme name", "<none>")
        e2e = cs
    if "counter" in spec:
        ct = dict(_table(ctx, spec["counter"], f"{where}.counter"))
        _keys(ctx, ct, {"signal", "max_delta"}, f"{where}.counter")
        sig = take(ct.get("signal"), f"{where}.counter.signal")
        counter = _field(ctx, msg, sig, f"{where}.counter")
        if counter.signed or counter.scale != 1 or counter.offset != 0 or counter.length > 16:
            raise ctx.err(f"{where}.counter", "an unsigned signal of 1..16 bits, scale 1, offset 0", f"<{sig.name}>")
        used[sig.name] = "the counter"
        bindings.append(Binding(counter, "counter"))
        if "max_delta" in ct:
            md = ct["max_delta"]
            if isinstance(md, bool) or not isinstance(md, int) or not 1 <= md < (1 << counter.length):
                raise ctx.err(f"{where}.counter.max_delta", f"an integer 1..{(1 << counter.length) - 1}", md)
            max_delta = md
    table = _table(ctx, spec.get("signals", {}), f"{where}.signals")
    if role == "tx":
        for signame, bspec in table.items():
            sig = take(signame, f"{where}.signals.{signame}")
            bindings.append(_binding(ctx, msg, sig, bspec, role, f"{where}.signals.{signame}", True))
            used[signame] = "a binding"
    else:
        seen_inputs: set[str] = set()
        allowed_inputs = ("torque_request", "speed_request", "mode", "enable") if role == "command" else (
            "control_command", "grade_value", "soc_value")
        for qty, bspec in table.items():
            w = f"{where}.signals.{qty}"
            if qty not in allowed_inputs:
                raise ctx.err(w, f"one of the {role} inputs {', '.join(allowed_inputs)}", f"<{qty}>")
            if isinstance(bspec, str):
                bspec = {"signal": bspec}
            bspec = dict(_table(ctx, bspec, w))
            if "value" in bspec:  # a constant input: no signal
                if set(bspec) - {"value"}:
                    raise ctx.err(w, "only value = ... for a constant input", "<more keys>")
                v = bspec["value"]
                family = q.INPUTS[qty][0]
                if family.startswith("enum:"):
                    members = q.ENUMS[family[5:]]
                    if v not in members:
                        raise ctx.err(f"{w}.value", f"one of {', '.join(members)}", v)
                    v = members.index(v)
                else:
                    v = _number(ctx, v, f"{w}.value")
                dummy = Field("", 0, 0, False, False, 1.0, 0.0, -math.inf, math.inf, -1, 0, 0)
                bindings.append(Binding(dummy, "const", quantity=qty, const=float(v)))
                seen_inputs.add(qty)
                continue
            sig = take(bspec.pop("signal", None), f"{w}.signal")
            bspec["output"] = qty  # the binding parser's name for the quantity
            bindings.append(_binding(ctx, msg, sig, bspec, role, w, True))
            used[sig.name] = qty
            seen_inputs.add(qty)
        if role == "command" and "torque_request" not in seen_inputs and "speed_request" not in seen_inputs:
            raise ctx.err(f"{where}.signals", "a torque_request or speed_request binding", "<neither>")
        if role == "control" and "control_command" not in seen_inputs:
            raise ctx.err(f"{where}.signals", "a control_command binding", "<none>")
    mux_values: tuple[int, ...] = ()
    muxer = next((s for s in msg.signals if s.is_multiplexer), None)
    if muxer is not None:
        if muxer.name in used:
            raise ctx.err(f"{where}.signals.{muxer.name}", "the multiplexer left to bevhil", "<bound>")
        mf = _field(ctx, msg, muxer, f"{where}.{muxer.name}")
        bindings.append(Binding(mf, "multiplexer"))
        used[muxer.name] = "the multiplexer"
        present = sorted({b.field.mux for b in bindings if b.field.mux >= 0})
        if role == "tx":
            given = spec.get("mux_values")
            if given is not None:
                if not isinstance(given, list) or not given or not all(
                        isinstance(v, int) and not isinstance(v, bool) for v in given):
                    raise ctx.err(f"{where}.mux_values", "a list of multiplexer values", given)
                present = list(given)
            if not present:
                all_ids = sorted({int(i) for s in msg.signals for i in (s.multiplexer_ids or ())})
                present = all_ids[:1]
            for v in present:
                _check_raw(ctx, mf, v, f"{where}.mux_values")
            mux_values = tuple(present)
    if role == "tx":
        for s in msg.signals:  # unbound signals: physical 0 (clamped), as documented
            if s.name not in used:
                f = _field(ctx, msg, s, f"{where}.signals.{s.name}")
                bindings.append(Binding(f, "const", const=min(max(0.0, f.minimum), f.maximum)))
    cycle = 0.0
    if role == "tx":
        if "cycle_ms" in spec:
            cycle = _number(ctx, spec["cycle_ms"], f"{where}.cycle_ms")
            if cycle <= 0:
                raise ctx.err(f"{where}.cycle_ms", "a period > 0 ms", cycle)
        elif msg.cycle_time:
            cycle = float(msg.cycle_time)
        else:
            raise ctx.err(f"{where}.cycle_ms", "a cycle time (the DBC gives no GenMsgCycleTime)", "<none>")
    timeout = None
    if "timeout_s" in spec:
        timeout = _number(ctx, spec["timeout_s"], f"{where}.timeout_s")
        if not 0.005 <= timeout <= 10.0:
            raise ctx.err(f"{where}.timeout_s", "a number >= 0.005 and <= 10", timeout)
    brs = spec.get("brs", False)
    if not isinstance(brs, bool):
        raise ctx.err(f"{where}.brs", "true or false", brs)
    fd = bool(getattr(msg, "is_fd", False)) or msg.length > 8
    if brs and not fd:
        raise ctx.err(f"{where}.brs", "brs only on a CAN FD message", True)
    covered = set()
    for s in msg.signals:
        covered.update(_bit_positions(_field(ctx, msg, s, f"{where}.{s.name}")))
    reserved = bytearray(msg.length)
    for bit in range(msg.length * 8):
        if bit not in covered:
            reserved[bit // 8] |= 1 << (bit % 8)
    e2e_row = None
    if e2e is not None:
        assert checksum is not None  # set with e2e: a [checksum] table

        e2e_row = e2e_mod.build(
            dict(e2e), length=int(msg.length), frame_id=int(msg.frame_id),
            is_extended=bool(msg.is_extended_frame),
            checksum_field=(checksum.start, checksum.length, checksum.big_endian),
            counter_field=None if counter is None else (counter.start, counter.length, counter.big_endian),
            where=f"{ctx.source}: {where}.checksum",
        )
    return MessageMap(name, role, bus, int(msg.frame_id), bool(msg.is_extended_frame), fd, brs,
                      int(msg.length), cycle, tuple(bindings), mux_values, e2e, e2e_row, checksum,
                      counter, max_delta, timeout, bytes(reserved))


# ---------------------------------------------------------------- the file


def mapping_from_dict(data: MappingABC[str, Any], source: str, base_dir: str | os.PathLike[str],
                      dbc: str | os.PathLike[str] | None = None) -> Mapping:
    """Check a parsed mapping; *dbc* overrides its ``dbc`` key (relative to *base_dir*)."""
    ctx = _Ctx(source)
    data = dict(data)
    _keys(ctx, data, {"dbc", "buses", "command", "control", "tx"}, "")
    dbc_name = dbc if dbc is not None else data.get("dbc")
    if not isinstance(dbc_name, (str, os.PathLike)):
        raise ctx.err("dbc", "the path of the DBC file", dbc_name if dbc_name is not None else "<none>")
    dbc_path = Path(dbc_name)
    if not dbc_path.is_absolute():
        dbc_path = Path(base_dir) / dbc_path

    db = load_dbc(dbc_path)
    buses: dict[str, dict[str, Any]] = {DEFAULT_BUS: {}}
    if "buses" in data:
        for bname, bspec in _table(ctx, data["buses"], "buses").items():
            bspec = _table(ctx, bspec, f"buses.{bname}")
            _keys(ctx, bspec, {"channel", "interface", "fd"}, f"buses.{bname}")
            if bname != DEFAULT_BUS and "channel" not in bspec:
                raise ctx.err(f"buses.{bname}.channel", "a channel for a bus other than main", "<none>")
            buses[bname] = dict(bspec)
    if "command" not in data:
        raise ctx.err("command", "a [command] table (the message that commands the plant)", "<none>")
    command = _message(ctx, db, data["command"], "command", "command", buses)
    control = _message(ctx, db, data["control"], "control", "control", buses) if "control" in data else None
    tx_list = data.get("tx", [])
    if not isinstance(tx_list, list) or not all(isinstance(t, dict) for t in tx_list):
        raise ctx.err("tx", "an array of tables ([[tx]])", tx_list)
    tx = tuple(_message(ctx, db, t, "tx", f"tx[{i}]", buses) for i, t in enumerate(tx_list))
    rx_keys = {(command.bus, command.frame_id, command.extended)}
    if control is not None:
        key = (control.bus, control.frame_id, control.extended)
        if key in rx_keys:
            raise ctx.err(f"control {control.name}", "a message other than the command", control.name)
        rx_keys.add(key)
    seen: set[tuple[str, int, bool]] = set()
    for m in tx:
        key = (m.bus, m.frame_id, m.extended)
        if key in rx_keys:
            raise ctx.err(f"tx {m.name}", "a message the plant does not also receive", f"<{m.name} on bus {m.bus}>")
        if key in seen:
            raise ctx.err(f"tx {m.name}", "each message sent once", f"<{m.name} twice on bus {m.bus}>")
        seen.add(key)
    return Mapping(source, str(dbc_path), buses, command, control, tx)


def load_mapping(path: str | os.PathLike[str], dbc: str | os.PathLike[str] | None = None,
                 dbc_base: str | os.PathLike[str] | None = None) -> Mapping:
    """Read and check the mapping at *path*. *dbc* (relative to *dbc_base*, else the
    mapping's folder) overrides the file's own ``dbc``."""
    path = Path(path)
    data = read_toml(path)
    if dbc is not None:
        base = dbc_base if dbc_base is not None else path.parent
        return mapping_from_dict(data, str(path), base, dbc)
    return mapping_from_dict(data, str(path), path.parent)


def mapping_for(cfg: Config) -> Mapping:
    """The mapping a configuration uses: ``bus.mapping`` (relative to the config's folder,
    else the working directory), else bevhil's own mapping over ``bus.dbc``."""

    if cfg.bus.mapping:
        path = Path(cfg.bus.mapping)
        if not path.is_absolute():
            tried = []
            if cfg.source and not cfg.source.startswith("<"):
                tried.append(Path(cfg.source).resolve().parent / path)
            tried.append(Path.cwd() / path)
            found = next((t for t in tried if t.is_file()), None)
            if found is None:
                raise ConfigError(f"{cfg.source}: bus.mapping: expected an existing mapping file, "
                                  f"but {cfg.bus.mapping!r} is not in " + ", ".join(str(t.parent) for t in tried))
            path = found
        return load_mapping(path)

    dbc = resolve_dbc_path(cfg.bus.dbc, cfg.source)
    load_and_check(dbc)  # bevhil's own signals: a DBC error names the DBC and the signal
    return load_mapping(default_mapping_path(), dbc)
