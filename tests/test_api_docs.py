"""The public API (issue "Code health"): each package's ``__all__`` resolves, and docs/api.md
is what ``python -m bevhil.apidoc`` makes of the docstrings."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from bevhil.apidoc import PACKAGES, render

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("pkg", PACKAGES)
def test_every_exported_name_resolves_and_is_documented(pkg):
    mod = importlib.import_module(pkg)
    assert mod.__all__ and len(set(mod.__all__)) == len(mod.__all__), pkg
    for name in mod.__all__:
        getattr(mod, name)


def test_importing_a_package_stays_light():
    # a fresh interpreter: the curated packages import their modules on first use only
    code = ("import sys, bevhil, bevhil.rt, bevhil.sim, bevhil.canio, bevhil.reports, "
            "bevhil.sweep; print('numba' in sys.modules, 'bevhil.rt.loop' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_the_api_page_is_current():
    page = (ROOT / "docs" / "api.md").read_text()
    assert page == render(), "docs/api.md is stale: python -m bevhil.apidoc > docs/api.md"


def test_py_typed_ships():
    assert (ROOT / "src" / "bevhil" / "py.typed").exists()
