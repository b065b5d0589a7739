"""The pytest plugin: fixtures ``bevhil_plant`` and ``bevhil_harness_factory``."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from bevhil.testing.harness import PlantHarness


def pytest_addoption(parser):
    g = parser.getgroup("bevhil", "bevhil HIL plant fixtures")
    g.addoption("--bevhil-config", default=None, help="config TOML for bevhil_plant")
    g.addoption("--bevhil-interface", default=None,
                help="python-can interface for bevhil_plant (default: virtual)")
    g.addoption("--bevhil-channel", default=None, help="channel for bevhil_plant")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "bevhil(config=None, interface=None, channel=None, scenario=None, "
                   "rate_hz=None): settings of the bevhil_plant fixture")


def _settings(request: pytest.FixtureRequest) -> dict:
    opt = request.config.getoption
    kw = {"config": opt("--bevhil-config"), "interface": opt("--bevhil-interface"),
          "channel": opt("--bevhil-channel")}
    marker = request.node.get_closest_marker("bevhil")
    if marker is not None:
        kw.update(marker.kwargs)
    return {k: v for k, v in kw.items() if v is not None}


@pytest.fixture
def bevhil_harness_factory(request: pytest.FixtureRequest,
                           tmp_path: Path) -> Iterator[Callable[..., PlantHarness]]:
    made: list[PlantHarness] = []

    def make(**kw: Any) -> PlantHarness:
        settings = _settings(request)
        settings.update(kw)
        settings.setdefault("record_dir", tmp_path / f"run{len(made)}")
        h = PlantHarness(**settings)
        made.append(h)
        return h

    yield make
    errors: list[Exception] = []
    for h in made:
        try:
            h.stop()
        except Exception as exc:  # report every harness's failure, not only the first
            errors.append(exc)
    if errors:
        raise errors[0]


@pytest.fixture
def bevhil_plant(bevhil_harness_factory: Callable[..., PlantHarness]) -> PlantHarness:
    """A started plant on a bus; stopped (and its run directory flushed) after the test."""
    h = bevhil_harness_factory()
    h.start()
    return h
