"""The configurations shipped with the package, selectable by name.

``bevhil/data/configs/`` holds copies of the checkout's ``configs/*.toml`` (a test keeps
them equal), so a pip install has them too: ``--config bev-realistic``,
``bevhil.simulate("paper-2010")``, ``bevhil sweep sweep-example``, and
``bevhil config show NAME`` prints one to start from.

A name is used only where no file of that name exists: an existing path always wins.
"""

from __future__ import annotations

import os
from pathlib import Path

from bevhil.errors import ConfigError

__all__ = ["SHIPPED_DIR", "CONFIG_NAMES", "SPEC_NAMES", "shipped_path", "resolve_config_path",
           "describe"]

#: ``bevhil/data/configs`` inside the package.
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "data" / "configs"
#: Plant configurations (bevhil run/simulate/demo/ecu --config NAME).
CONFIG_NAMES = ("paper-2010", "bev-realistic")
#: Sweep specs (bevhil sweep NAME).
SPEC_NAMES = ("sweep-example",)


def shipped_path(name: str) -> Path | None:
    """The shipped file called ``name`` (``bev-realistic`` or ``bev-realistic.toml``), or
    None when there is none."""
    stem = name[:-5] if name.endswith(".toml") else name
    if stem not in CONFIG_NAMES + SPEC_NAMES or os.sep in name:
        return None
    p = SHIPPED_DIR / f"{stem}.toml"
    return p if p.is_file() else None


def _looks_like_a_name(value: str) -> bool:
    return os.sep not in value and "." not in value


def resolve_config_path(value: str | os.PathLike, names: tuple[str, ...] = CONFIG_NAMES,
                        what: str = "config") -> str | os.PathLike:
    """``value`` when it is an existing path (or looks like one: the loader names what is
    wrong with it), else the shipped file of that name. A bare word that is neither is a
    ConfigError: ``nope: expected a TOML file or a shipped config (paper-2010,
    bev-realistic), but got neither``."""
    text = os.fspath(value)
    if os.path.exists(text):
        return value
    stem = text[:-5] if text.endswith(".toml") else text
    if stem in names:
        p = shipped_path(stem)
        if p is not None:
            return p
    if _looks_like_a_name(text):
        raise ConfigError(f"{text}: expected a TOML file or a shipped {what} "
                          f"({', '.join(names)}), but got neither")
    return value


def describe(name: str) -> str:
    """The first comment line of a shipped file, without its ``# bevhil ...:`` lead."""
    p = shipped_path(name)
    first = p.read_text(encoding="utf-8").splitlines()[0] if p else ""
    text = first.lstrip("#").strip()
    return text.split(": ", 1)[1] if ": " in text else text
