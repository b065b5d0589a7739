"""Lazy package exports (PEP 562): a package's ``__init__`` names what users import, and
each name is imported from its module on first use, so ``import bevhil.rt`` stays cheap
(the writer process, the CLI's start-up) and the packages never import each other at
import time."""

from __future__ import annotations

import importlib
from collections.abc import Callable


def lazy_exports(package: str, exports: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for *package*: *exports* maps each public name to the
    module (relative to the package) that defines it."""

    def __getattr__(name: str) -> object:
        mod = exports.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{mod}"), name)
        globals_of(package)[name] = value  # cached: __getattr__ runs once per name
        return value

    def __dir__() -> list[str]:
        return sorted(set(globals_of(package)) | set(exports))

    return __getattr__, __dir__


def globals_of(package: str) -> dict:
    import sys  # noqa: PLC0415  (sys is always loaded; kept next to its only use)

    return vars(sys.modules[package])
