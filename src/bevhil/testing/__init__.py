"""bevhil's pytest plugin and test harness (entry point ``pytest11``: ``bevhil``).

Fixtures (available in any project that installs bevhil):

``bevhil_plant``
    a started :class:`PlantHarness`: the bevhil plant running in real time on python-can's
    ``virtual`` bus (or vcan, see below), PlantControl enabled. The test acts as the ECU::

        def test_accelerates(bevhil_plant):
            bevhil_plant.hold_command(torque_nm=50.0, duration_s=1.0)
            assert bevhil_plant.status("VehicleStatus")["VehicleSpeed"] > 0

    Configure with the marker ``@pytest.mark.bevhil(config="configs/x.toml",
    interface="socketcan", channel="vcan0", scenario="hill-up")`` or the command-line
    options ``--bevhil-config``, ``--bevhil-interface``, ``--bevhil-channel``.

``bevhil_harness_factory``
    a function that builds further (unstarted) harnesses; all are stopped after the test.

:class:`MemoryBus` is an in-memory python-can bus: a ``HilLoop`` on it under a
``ManualClock`` runs without an interface and deterministically.
"""

from bevhil.testing.harness import HarnessError, PlantHarness
from bevhil.testing.membus import MemoryBus

__all__ = ["HarnessError", "PlantHarness", "MemoryBus"]
