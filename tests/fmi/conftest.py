"""Fixtures of the FMI tests: bevhil's plant exported once per session (``bevhil fmu``
takes a few seconds), and a config that runs it as the plant."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from bevhil.fmi.export import build_fmu

REPO = Path(__file__).resolve().parents[2]
PAPER = REPO / "configs" / "paper-2010.toml"


@pytest.fixture(scope="session")
def bevhil_fmu(tmp_path_factory) -> Path:
    """The FMU of configs/paper-2010.toml (terrain parameter: hard, i.e. flat)."""
    return build_fmu(PAPER, tmp_path_factory.mktemp("fmu") / "bevhil_bev.fmu")


def fmu_config(tmp_path: Path, fmu: Path, extra: str = "", loop: str = "") -> Path:
    """paper-2010.toml with ``[plant] fmu`` (and ``extra`` lines in that table, ``loop``
    lines in a ``[loop]`` table)."""
    cfg = tmp_path / "fmu-plant.toml"
    text = PAPER.read_text() + f'\n[plant]\nfmu = "{fmu}"\n{extra}'
    if loop:
        text += f"\n[loop]\n{loop}"
    cfg.write_text(text)
    return cfg


# the loop tests' in-memory bus and scripted ECU encoder (tests/rt/conftest.py), reused
_spec = importlib.util.spec_from_file_location(
    "bevhil_tests_rt_conftest", Path(__file__).resolve().parents[1] / "rt" / "conftest.py")
_rt = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = _rt
_spec.loader.exec_module(_rt)
FakeBus, Ecu, DBC_PATH = _rt.FakeBus, _rt.Ecu, _rt.DBC_PATH
codec = _rt.codec  # the session fixture
