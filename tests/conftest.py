"""Suite-wide test policy. Fixtures of one area belong in that area's own conftest.py.

The ``vcan`` marker (declared in pyproject.toml): a test marked
``@pytest.mark.vcan`` needs a SocketCAN interface ``vcan0``.

- Where vcan0 exists and an AF_CAN raw socket can be bound to it, the test runs.
- Elsewhere it is skipped, with the reason. ``make test`` runs the vcan group
  through ``scripts/vcan-run`` (user-mode Linux where the kernel has no vcan).
- With ``CI=true`` in the environment a skip would hide that the group never ran,
  so the test fails instead, with the same reason.
"""

from __future__ import annotations

import functools
import os
import socket
from pathlib import Path

import pytest

VCAN = "vcan0"


@functools.cache  # once per session: the interface does not come and go mid-run
def vcan_unavailable_reason() -> str | None:
    """None when vcan0 is usable, else why not (for the skip or failure message)."""
    if not Path("/sys/class/net", VCAN).exists():
        detail = f"/sys/class/net/{VCAN} does not exist"
    elif not hasattr(socket, "AF_CAN"):
        detail = "this Python has no socket.AF_CAN"
    else:
        try:
            with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
                sock.bind((VCAN,))
        except OSError as exc:
            detail = f"cannot bind an AF_CAN raw socket to {VCAN}: {exc}"
        else:
            return None
    return f"{VCAN} not available: run through scripts/vcan-run ({detail})"


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("vcan") is None:
        return
    reason = vcan_unavailable_reason()
    if reason is None:
        return
    if in_ci():
        pytest.fail(f"{reason}; CI=true, so this is a failure, not a skip", pytrace=False)
    pytest.skip(reason)
