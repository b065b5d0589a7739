"""Where ``bus.dbc`` points: the DBC file a configuration names.

A relative ``bus.dbc`` is looked up, in this order, and the first existing file wins:

1. relative to the folder of the configuration file (``cfg.source``);
2. relative to the current working directory;
3. in the repository's ``dbc/`` folder, by file name (``dbc/bevhil.dbc`` next to ``src/``);
4. in the installed package's data (``bevhil/data/bevhil.dbc``, a copy kept equal to
   ``dbc/bevhil.dbc`` by a test), for wheel installs.

An absolute path is used as is. Nothing found is a :class:`DbcError` listing the places
tried.
"""

from __future__ import annotations

import os
from pathlib import Path

from bevhil.errors import DbcError

__all__ = ["resolve_dbc_path", "REPO_DBC_DIR"]

#: ``<repo>/dbc`` (src layout: this file is <repo>/src/bevhil/canio/dbcpath.py).
REPO_DBC_DIR = Path(__file__).resolve().parents[3] / "dbc"
#: ``bevhil/data`` inside the package.
PACKAGE_DBC_DIR = Path(__file__).resolve().parents[1] / "data"


def resolve_dbc_path(dbc: str, config_source: str | None = None,
                     cwd: str | os.PathLike | None = None) -> Path:
    p = Path(dbc)
    if p.is_absolute():
        if p.is_file():
            return p
        raise DbcError(f"bus.dbc: expected an existing DBC file, but {p} does not exist")
    tried = []
    if config_source and not config_source.startswith("<"):
        tried.append(Path(config_source).resolve().parent / p)
    tried.append(Path(cwd or os.getcwd()) / p)
    tried.append(REPO_DBC_DIR / p.name)
    tried.append(PACKAGE_DBC_DIR / p.name)
    for cand in tried:
        if cand.is_file():
            return cand
    raise DbcError(f"bus.dbc: expected an existing DBC file, but {dbc!r} is not in "
                   + ", ".join(str(c.parent) for c in tried))
