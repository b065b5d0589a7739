"""Fixtures of the CLI tests: the sd_notify listener of tests/deploy, reused."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "bevhil_tests_deploy_conftest", Path(__file__).resolve().parents[1] / "deploy" / "conftest.py")
_deploy = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = _deploy  # dataclasses look their module up
_spec.loader.exec_module(_deploy)
NotifyListener = _deploy.NotifyListener


@pytest.fixture
def notify_listener(tmp_path):
    path = _deploy._socket_path(tmp_path)
    lst = NotifyListener(str(path), str(path))
    yield lst
    lst.close()
