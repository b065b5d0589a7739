"""A fault scenario: a TOML timeline of faults, each at a time since the loop's start.

::

    # at t = 12.5 s BatteryStatus stops for 2 s; from 20 s the SOC reads 50 % until the end
    [[fault]]
    at = 12.5
    duration = 2.0
    kind = "stop"
    message = "BatteryStatus"

    [[fault]]
    at = 20.0
    kind = "stuck"
    message = "BatteryStatus"
    signal = "SOC"
    value = 50.0

Every fault needs ``at`` (s); ``duration`` (s) is optional (omitted: until the run ends).
The other keys are the fault's (:mod:`bevhil.faults.spec`, docs/faults.md).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from bevhil.errors import ConfigError
from bevhil.faults.spec import FaultSpecError

__all__ = ["read_scenario", "resolve_scenario_path"]


def resolve_scenario_path(name: str, config_source: str | None) -> Path:
    """*name* as given (absolute, or relative to the cwd), else next to the config file."""
    p = Path(name).expanduser()
    if p.is_absolute() or p.exists() or not config_source or config_source.startswith("<"):
        return p
    beside = Path(config_source).parent / p
    return beside if beside.exists() else p


def read_scenario(path: str | Path) -> list[dict]:
    """The fault tables of scenario *path* (each checked for ``at``; the rest is checked
    against the node's mapping by :meth:`bevhil.faults.engine.FaultEngine.define`)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"faults.scenario: expected a readable TOML file, but {path}: "
                          f"{exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: expected TOML, but: {exc}") from None
    extra = sorted(set(doc) - {"fault"})
    if extra:
        raise ConfigError(f"{path}: unknown key {extra[0]!r}: expected [[fault]] tables only")
    faults = doc.get("fault", [])
    if not isinstance(faults, list) or not all(isinstance(f, dict) for f in faults):
        raise ConfigError(f"{path}: fault: expected [[fault]] tables, but got {faults!r}")
    for i, f in enumerate(faults):
        if "at" not in f:
            raise FaultSpecError(f"{path}: fault[{i}] ({f.get('kind', '?')}): at: expected the "
                                 f"start, s since the loop began, but it is missing")
    return faults
