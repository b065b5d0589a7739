"""bevhil's pytest plugin: fixtures, marker, and the harness on vcan."""

import os

import pytest

from bevhil import _jit

pytest_plugins = ["pytester"]


def test_plugin_is_registered_through_its_entry_point(pytestconfig):
    assert pytestconfig.pluginmanager.has_plugin("bevhil")


def test_marker_and_options_reach_the_fixture(pytester, monkeypatch):
    if not os.environ.get("NUMBA_CACHE_DIR"):
        # pytester points HOME at its tmp folder, so the inner run would compile every kernel
        # again (~45 s on a fresh machine) into ~/.cache there; keep this session's cache
        monkeypatch.setenv("XDG_CACHE_HOME", str(_jit.CACHE_DIR.parents[1]))
    pytester.makepyfile("""
        import pytest

        @pytest.mark.bevhil(rate_hz=500)
        def test_rate(bevhil_plant):
            assert bevhil_plant.loop.rate_hz == 500
            bevhil_plant.hold_command(torque_nm=5.0, duration_s=0.3)
            assert bevhil_plant.received("MotorStatus") > 5
    """)
    res = pytester.runpytest_subprocess("-q", "-p", "no:cacheprovider")
    res.assert_outcomes(passed=1)


def test_factory_builds_a_plant_on_a_road(bevhil_harness_factory):
    h = bevhil_harness_factory(scenario="hill-up", grade_index="distance")
    h.start()
    h.hold_command(torque_nm=0.0, duration_s=0.2)
    assert h.status("VehicleStatus")["Grade"] == 0.0
    from bevhil.plant.indices import P_GRADE_BY_DIST

    assert h.loop.plant.p[P_GRADE_BY_DIST] == 1.0  # distance-indexed terrain


@pytest.mark.vcan
@pytest.mark.bevhil(interface="socketcan", channel="vcan0")
def test_the_same_fixture_on_vcan(bevhil_plant):
    bevhil_plant.hold_command(torque_nm=40.0, duration_s=1.0)
    assert bevhil_plant.status("PlantStatus")["PlantState"] == "Running"
    assert bevhil_plant.status("VehicleStatus")["VehicleSpeed"] > 1.0
    assert bevhil_plant.loop.bus.channel_info.startswith("socketcan") or \
        "vcan0" in str(bevhil_plant.loop.bus.channel_info)
