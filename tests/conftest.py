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


#: Modules whose tests drive a live real-time loop and check its timing or the frames it
#: sent on time (paths from the repository root). Under pytest-xdist (``make test`` runs
#: ``-n 2 --dist loadgroup``) they form one group, so one worker runs them one after
#: another while the other takes the rest: two live loops at once on a two-core machine
#: would each find the other's load as deadline misses. Every other module is a group of
#: its own, so a module's compiled kernels are compiled (or loaded) by one worker only.
REALTIME_MODULES = frozenset({
    "examples/test_cruise_control.py",
    "tests/cli/test_demo.py",
    "tests/cli/test_run.py",
    "tests/cli/test_run_recording.py",
    "tests/deploy/test_service_process.py",
    "tests/ecu/test_closed_loop.py",
    "tests/ecu/test_mappings.py",
    "tests/ecu/test_node.py",
    "tests/faults/test_faults_report.py",
    "tests/faults/test_faults_wire.py",
    "tests/fmi/test_loop_fmu_plant.py",
    "tests/replay/test_replay_host.py",
    "tests/reports/test_report_losses.py",
    "tests/reports/test_runreport.py",
    "tests/robustness/test_fuzz.py",
    "tests/robustness/test_fuzz_realtime.py",
    "tests/robustness/test_lost_commands.py",
    "tests/robustness/test_signals.py",
    "tests/rt/test_bridge.py",
    "tests/rt/test_e2e_virtual.py",
    "tests/rt/test_loop_commands.py",
    "tests/rt/test_loop_phase.py",
    "tests/rt/test_raw_shell.py",
    "tests/rt/test_rawio.py",
    "tests/rt/test_realtime.py",
    "tests/rt/test_recorder.py",
    "tests/rt/test_recorder_mf4.py",
    "tests/rt/test_recorder_reliability.py",
    "tests/testing/test_harness_pair.py",
    "tests/testing/test_plugin.py",
})

ROOT = Path(__file__).resolve().parents[1]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist: the ``xdist_group`` of every test (see REALTIME_MODULES)."""
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        try:
            rel = item.path.resolve().relative_to(ROOT).as_posix()
        except ValueError:  # a test outside the repository (pytester's)
            continue
        group = "realtime" if rel in REALTIME_MODULES else rel
        item.add_marker(pytest.mark.xdist_group(group))
