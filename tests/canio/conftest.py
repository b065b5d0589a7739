"""Fixtures of the canio tests: the project DBC and its database."""

from __future__ import annotations

from pathlib import Path

import pytest

from bevhil.canio.dbc import load_and_check

DBC_PATH = Path(__file__).resolve().parents[2] / "dbc" / "bevhil.dbc"


@pytest.fixture(scope="session")
def dbc_path() -> Path:
    return DBC_PATH


@pytest.fixture(scope="session")
def dbc_text() -> str:
    return DBC_PATH.read_text()


@pytest.fixture(scope="session")
def db():
    return load_and_check(DBC_PATH)[0]
