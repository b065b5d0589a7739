"""Load a TOML file into a validated :class:`~bevhil.config.schema.Config`."""

from __future__ import annotations

import dataclasses
import os
import tomllib
from pathlib import Path
from typing import Any

from bevhil.config.fields import build_section, require
from bevhil.config.schema import SECTIONS, Config
from bevhil.config.shipped import resolve_config_path
from bevhil.errors import ConfigError
from bevhil.rundir.layout import check_recording


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Parse a TOML file; ConfigError with one line naming the file on any failure."""
    source = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{source}: expected a readable TOML file, but it does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{source}: expected a readable UTF-8 TOML file, but got {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: expected valid TOML, but got: {exc}") from None


_LOADED: dict[tuple[str, str], tuple[tuple[int, int, int], Config]] = {}


def load_config(path: str | os.PathLike) -> Config:
    """Read and validate ``path``. Raises ConfigError with one line naming file and key.

    A file already loaded and unchanged since (same inode, size and mtime) is not parsed
    again: Configs are frozen, so the same object is returned (repeated ``simulate`` calls
    and sweeps stop paying for the TOML parser). ``path`` may name a shipped config
    (``bev-realistic``, ``paper-2010``; :mod:`bevhil.config.shipped`) where no such file
    exists."""
    path = resolve_config_path(path)
    source = str(path)
    stamp: tuple[int, int, int] | None
    key: tuple[str, str] | None
    try:
        st = os.stat(path)
        stamp = (st.st_ino, st.st_size, st.st_mtime_ns)
        key = (source, os.path.realpath(path))
    except OSError:
        stamp = key = None  # read_toml names the problem
    if key is not None:
        hit = _LOADED.get(key)
        if hit is not None and hit[0] == stamp:
            return hit[1]
    data = read_toml(path)
    if not data:  # a file that sets nothing is a mistake, not "all defaults"
        blank = not Path(path).read_bytes().strip()
        raise ConfigError(f"{source}: expected a configuration with at least one section "
                          f"({', '.join(SECTIONS)}), but got "
                          f"{'an empty file' if blank else 'no section (only comments)'}")
    cfg = config_from_dict(data, source)
    if key is not None:
        assert stamp is not None  # set with key
        if len(_LOADED) > 64:
            _LOADED.clear()
        _LOADED[key] = (stamp, cfg)
    return cfg


def as_config(config: Config | str | os.PathLike | None) -> Config:
    """A Config as given, loaded from a path, or the defaults (the paper's car) for None."""
    if config is None:
        return Config()
    if isinstance(config, Config):
        return config
    return load_config(config)


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> Config:
    """Validate a parsed TOML document (also used by sweeps and tests)."""
    sections = {}
    for name, table in data.items():
        if name not in SECTIONS:
            known = ", ".join(SECTIONS)
            raise ConfigError(f"{source}: {name}: expected one of the known sections ({known}), "
                              f"but got an unknown section")
        sections[name] = build_section(SECTIONS[name], table, name, source)
    cfg = Config(**sections, source=source)
    validate(cfg)
    return cfg


def with_overrides(cfg: Config, **sections: dict[str, Any]) -> Config:
    """A copy of ``cfg`` with some fields replaced, validated like a file: e.g.
    ``with_overrides(cfg, vehicle={"mass_kg": 1500})``."""
    data = to_dict(cfg)
    for sec, vals in sections.items():
        data.setdefault(sec, {}).update(vals)
    return config_from_dict(data, cfg.source)


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    out = {}
    for name in SECTIONS:
        sec = getattr(cfg, name)
        d = dataclasses.asdict(sec)
        out[name] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()
                     if v is not None}
    return out


def validate(cfg: Config) -> None:
    """Cross-field rules."""
    s = cfg.source
    b, m = cfg.battery, cfg.motor
    require(b.soc_min < b.soc_max, s, "battery.soc_max",
            f"a number > battery.soc_min ({b.soc_min})", b.soc_max)
    require(b.soc_min <= b.initial_soc <= b.soc_max, s, "battery.initial_soc",
            f"a number in [battery.soc_min, battery.soc_max] = [{b.soc_min}, {b.soc_max}]",
            b.initial_soc)
    require(b.cell_voltage_min_v < b.cell_voltage_max_v, s, "battery.cell_voltage_max_v",
            f"a number > battery.cell_voltage_min_v ({b.cell_voltage_min_v})",
            b.cell_voltage_max_v)
    require(m.rated_voltage_v > m.resistance_ohm * m.rated_current_a, s, "motor.rated_voltage_v",
            f"a number > resistance_ohm * rated_current_a "
            f"({m.resistance_ohm * m.rated_current_a:g} V) so that the motor constant is > 0",
            m.rated_voltage_v)
    require(m.peak_current_a >= m.rated_current_a, s, "motor.peak_current_a",
            f"a number >= motor.rated_current_a ({m.rated_current_a})", m.peak_current_a)
    lp = cfg.loop
    # the scheduler needs spin_s < period; without this rule check-config accepted e.g.
    # rate_hz = 5000 with the default spin_s (0.0002 s = the period) and `bevhil run` then
    # failed at start with a DeadlineError that did not name the file
    require(lp.spin_s < 1.0 / lp.rate_hz, s, "loop.spin_s",
            f"a number < the loop period 1 / loop.rate_hz ({1.0 / lp.rate_hz:g} s)", lp.spin_s)
    v = cfg.vehicle
    require(not v.friction_brake or v.max_brake_force_n > 0, s, "vehicle.max_brake_force_n",
            "a number > 0 when vehicle.friction_brake = true", v.max_brake_force_n)

    check_recording(cfg)
