"""A starter mapping for a DBC: every message and signal written out, with guesses.

:func:`starter_mapping` writes TOML that :func:`bevhil.node.mapping.load_mapping` accepts
as it is: the command message (named, or the first with a torque-request-like signal),
counter and checksum signals recognised by name, every other cyclic message as a tx
message whose signals are bound to the plant output their name and unit suggest, or sent
as a constant (``value = ...``) with the signal's unit and range in a comment. Guesses are
marked ``# guess``: review them, and the checksum scheme, before a bench run.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from bevhil.errors import ConfigError
from bevhil.node import quantities as q

if TYPE_CHECKING:  # annotations only
    from cantools.database.can import Database, Message, Signal

__all__ = ["starter_mapping"]

_COUNTER = re.compile(r"(counter|alive|cnt|ctr|rolling)", re.I)
_CHECKSUM = re.compile(r"(checksum|crc|chksum|chks|cksum)", re.I)
# (regex on the signal name, unit family, output)
_OUTPUT_GUESSES = (
    (r"(soc|state.?of.?charge)", "1", "soc"),
    (r"(cell).*(volt|u\b)", "V", "cell_voltage"),
    (r"(pack|batt|bms|hv).*(volt|\bu)", "V", "pack_voltage"),
    (r"(pack|batt|bms|hv).*(curr|\bi)", "A", "pack_current"),
    (r"(dis).*(lim|max)", "A", "max_discharge_current"),
    (r"(chg|charge|regen).*(lim|max)", "A", "max_charge_current"),
    (r"(motor|mot|axle|rotor|shaft|inv|di_).*(speed|spd|rpm)", "rad/s", "motor_speed"),
    (r"(torque|trq)", "N*m", "motor_torque"),
    (r"(motor|mot|phase).*(curr|\bi)", "A", "motor_current"),
    (r"(motor|mot|dc).*(volt)", "V", "motor_voltage"),
    (r"(veh|vehicle|wheel)?.*(speed|spd|velocity)", "m/s", "vehicle_speed"),
    (r"(grade|slope|incl)", "rad", "grade"),
    (r"(odo|distance)", "m", "odometer"),
    (r"(volt)", "V", "pack_voltage"),
    (r"(curr)", "A", "pack_current"),
)
_INPUT_GUESSES = (
    (r"(torque|trq).*(req|cmd|command|set|target)|(req|cmd|command|set|target).*(torque|trq)", "N*m", "torque_request"),
    (r"(speed|spd|rpm).*(req|cmd|command|set|target)|(req|cmd|command|set|target).*(speed|spd)", "rad/s",
     "speed_request"),
    (r"(mode)", "enum:mode", "mode"),
    (r"(enable|enbl|\ben\b)", "flag", "enable"),
)


def _toml_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _key(s: str) -> str:
    return s if re.fullmatch(r"[A-Za-z0-9_-]+", s) else _toml_str(s)


def _unit_fits(family: str, unit: str | None) -> bool:
    return family.startswith("enum:") or family in ("flag", "count") or q.conversion(family, unit or "") is not None


def _range(sig: Signal) -> str:
    lo = sig.minimum if sig.minimum is not None else "-"
    hi = sig.maximum if sig.maximum is not None else "-"
    return f"[{lo}|{hi}] {sig.unit or ''}".rstrip()


def _const(sig: Signal) -> str:
    lo = sig.minimum if sig.minimum is not None else None
    hi = sig.maximum if sig.maximum is not None else None
    v = 0.0
    if lo is not None and hi is not None and not (lo == hi == 0):
        v = min(max(0.0, float(lo)), float(hi))
    return f"{v:g}"


def _e2e_lines(prefix: str, msg: Message, used: set[str]) -> list[str]:
    out = []
    ctr = next((s for s in msg.signals if _COUNTER.search(s.name) and not s.is_signed and s.length <= 16), None)
    chk = next((s for s in msg.signals if _CHECKSUM.search(s.name) and s.length in (4, 8, 16, 32)), None)
    if ctr is not None:
        out.append(f"{prefix}counter = {{ signal = {_toml_str(ctr.name)} }}   # guess")
        used.add(ctr.name)
    if chk is not None:
        scheme = {8: "crc8_sae_j1850", 16: "crc16_ccitt_false", 32: "crc32"}.get(chk.length)
        if scheme is None:
            scheme = "crc"
            extra = f', width = {chk.length}, poly = 3, init = 0, xorout = 0, refin = false, refout = false'
        else:
            extra = ""
        out.append(f"{prefix}checksum = {{ signal = {_toml_str(chk.name)}, scheme = {_toml_str(scheme)}{extra}, "
                   f'cover = "zero" }}   # guess: set the ECU\'s scheme (docs/mapping.md)')
        used.add(chk.name)
    return out


def starter_mapping(db: Database, dbc_path: str, command: str | None = None, control: str | None = None,
                    tx: list[str] | None = None) -> str:
    """TOML text of a mapping for *db* (loaded from *dbc_path*, written as given)."""
    messages = {m.name: m for m in db.messages}
    for name in [command, control, *(tx or [])]:
        if name is not None and name not in messages:
            raise ConfigError(f"{dbc_path}: message: expected one of {', '.join(messages)}, but got {name!r}")
    if command is None:
        for m in db.messages:
            if any(re.search(_INPUT_GUESSES[0][0], s.name, re.I) for s in m.signals):
                command = m.name
                break
    if command is None:
        raise ConfigError(f"{dbc_path}: --command: expected the message that commands the plant "
                          f"(no signal looks like a torque request), but got none")
    lines = [f"# bevhil mapping for {dbc_path} (generated by `bevhil mapping`; review every `# guess`)",
             f"dbc = {_toml_str(dbc_path)}", ""]
    m = messages[command]
    used: set[str] = set()
    lines += ["[command]", f"message = {_toml_str(m.name)}"]
    lines += _e2e_lines("", m, used)
    lines.append("[command.signals]")
    seen_inputs = set()
    for s in m.signals:
        if s.name in used or s.is_multiplexer:
            continue
        for pattern, family, inp in _INPUT_GUESSES:
            if inp not in seen_inputs and re.search(pattern, s.name, re.I) and _unit_fits(family, s.unit):
                if family == "enum:mode":
                    lines.append(f"{inp} = {{ signal = {_toml_str(s.name)}, "
                                 "values = { off = 0, torque = 1, speed = 2 } }   # guess")
                else:
                    lines.append(f"{inp} = {_toml_str(s.name)}   # guess, {_range(s)}")
                seen_inputs.add(inp)
                break
    if "torque_request" not in seen_inputs and "speed_request" not in seen_inputs:
        sig = next((s for s in m.signals if s.name not in used and not s.is_multiplexer), None)
        if sig is None:
            raise ConfigError(f"{dbc_path}: {command}: expected a signal for the torque request, but got none")
        lines.append(f"torque_request = {{ signal = {_toml_str(sig.name)}, factor = 1.0 }}   # guess: no "
                     "torque-like signal")
    if "mode" not in seen_inputs:
        lines.append('mode = { value = "torque" }')
    if "enable" not in seen_inputs:
        lines.append("enable = { value = 1 }")
    lines.append("")
    if control is not None:
        cm = messages[control]
        lines += ["[control]", f"message = {_toml_str(cm.name)}", "[control.signals]",
                  f"control_command = {_toml_str(cm.signals[0].name)}   # guess: values noop=0 .. resume=6", ""]
    skip = {command, control}
    names = tx if tx else [mm.name for mm in db.messages if mm.cycle_time and mm.name not in skip]
    for name in names:
        mm = messages[name]
        if not mm.cycle_time:
            lines.append(f"# {name}: the DBC gives no GenMsgCycleTime: cycle_ms below is a guess")
        used = set()
        lines += ["[[tx]]", f"message = {_toml_str(mm.name)}"]
        if not mm.cycle_time:
            lines.append("cycle_ms = 100")
        lines += _e2e_lines("", mm, used)
        lines.append("[tx.signals]")
        taken: set[str] = set()
        for s in mm.signals:
            if s.name in used or s.is_multiplexer:
                continue
            if s.is_float:
                lines.append(f"# {s.name}: IEEE float signal, not supported: sent as 0")
                continue
            out = None
            for pattern, family, name_out in _OUTPUT_GUESSES:
                if name_out not in taken and re.search(pattern, s.name, re.I) and _unit_fits(family, s.unit):
                    out = name_out
                    break
            if out is not None:
                taken.add(out)
                lines.append(f"{_key(s.name)} = {_toml_str(out)}   # guess, {_range(s)}")
            else:
                lines.append(f"{_key(s.name)} = {{ value = {_const(s)} }}   # {_range(s)}")
        lines.append("")
    return "\n".join(lines)
