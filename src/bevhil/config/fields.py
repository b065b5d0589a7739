"""Declarative field checks for configuration sections.

A section is a frozen dataclass whose fields carry a :class:`Check` in their metadata.
:func:`build_section` turns one TOML table into that dataclass, or raises
:class:`~bevhil.errors.ConfigError` with one line of the form
``<file>: <section>.<key>: expected <what>, but got <value>``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from bevhil.errors import ConfigError


def show(value: Any) -> str:
    """A TOML-like rendering of a value for error messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "[" + ", ".join(show(v) for v in value) + "]"
    return str(value)


@dataclass(frozen=True)
class Check:
    """What a value must be: ``kind`` is number/integer/bool/string/choice/int_list."""

    kind: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    allow_inf: bool = False

    def describe(self) -> str:
        if self.kind == "bool":
            return "true or false"
        if self.kind == "string":
            return "a string"
        if self.kind == "choice":
            return "one of " + ", ".join(json.dumps(c) for c in self.choices)
        if self.kind == "int_list":
            return "a list of integers >= 0"
        noun = "a number" if self.kind == "number" else "an integer"
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {_num(self.lo)}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {_num(self.hi)}")
        if not parts:
            return "a finite number" if self.kind == "number" and not self.allow_inf else noun
        return f"{noun} " + " and ".join(parts)

    def ok(self, v: Any) -> bool:
        if self.kind == "bool":
            return isinstance(v, bool)
        if self.kind == "string":
            return isinstance(v, str)
        if self.kind == "choice":
            return isinstance(v, str) and v in self.choices
        if self.kind == "int_list":
            return isinstance(v, list) and all(
                isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in v)
        if isinstance(v, bool):
            return False
        if self.kind == "integer":
            if not isinstance(v, int):
                return False
        elif not isinstance(v, (int, float)):
            return False
        if isinstance(v, float):
            if math.isnan(v):
                return False
            if math.isinf(v) and not self.allow_inf:
                return False
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        if self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi):
            return False
        return True

    def convert(self, v: Any) -> Any:
        if self.kind == "number":
            return float(v)
        if self.kind == "int_list":
            return tuple(v)
        return v


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else repr(float(x))


def num(default: float, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
        hi_open: bool = False, allow_inf: bool = False, doc: str = "") -> Any:
    """A float field."""
    return field(default=default, metadata={"check": Check("number", lo, hi, lo_open, hi_open,
                                                            allow_inf=allow_inf), "doc": doc})


def pos(default: float, doc: str = "", allow_inf: bool = False) -> Any:
    """A float field > 0."""
    return num(default, lo=0.0, lo_open=True, allow_inf=allow_inf, doc=doc)


def nonneg(default: float, doc: str = "", allow_inf: bool = False) -> Any:
    """A float field >= 0."""
    return num(default, lo=0.0, allow_inf=allow_inf, doc=doc)


def integer(default: int, lo: int | None = None, hi: int | None = None, doc: str = "") -> Any:
    return field(default=default, metadata={"check": Check("integer", lo, hi), "doc": doc})


def boolean(default: bool, doc: str = "") -> Any:
    return field(default=default, metadata={"check": Check("bool"), "doc": doc})


def string(default: str | None, doc: str = "") -> Any:
    return field(default=default, metadata={"check": Check("string"), "doc": doc})


def choice(default: str, choices: tuple[str, ...], doc: str = "") -> Any:
    return field(default=default, metadata={"check": Check("choice", choices=choices), "doc": doc})


def int_list(default: tuple[int, ...] = (), doc: str = "") -> Any:
    return field(default=default, metadata={"check": Check("int_list"), "doc": doc})


def build_section(cls: type, table: Any, section: str, source: str) -> Any:
    """Validate a TOML table against the dataclass ``cls``; unknown keys are errors."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: {section}: expected a table, but got {show(table)}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(
                f"{source}: {section}.{key}: expected one of the known keys ({known}), "
                f"but got an unknown key")
    values = {}
    for name, f in fields.items():
        if name not in table:
            continue
        check: Check = f.metadata["check"]
        v = table[name]
        if not check.ok(v):
            raise ConfigError(f"{source}: {section}.{name}: expected {check.describe()}, "
                              f"but got {show(v)}")
        values[name] = check.convert(v)
    return cls(**values)


def require(cond: bool, source: str, key: str, expected: str, got: Any) -> None:
    """Raise the standard ConfigError unless ``cond`` (for cross-field rules)."""
    if not cond:
        raise ConfigError(f"{source}: {key}: expected {expected}, but got {show(got)}")


Validator = Callable[[Any, str], None]
