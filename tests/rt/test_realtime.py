"""Real-time settings: refusals are logged warnings naming what and why, never errors."""

from __future__ import annotations

import gc
import logging

from bevhil.rt.realtime import RealtimeRequest, apply_realtime, restore


def test_impossible_affinity_is_a_warning(caplog):
    caplog.set_level(logging.WARNING, "bevhil.rt.realtime")
    res = apply_realtime(RealtimeRequest(cpus=(4095,), freeze_gc=False, switch_interval_s=None))
    try:
        assert res.errors and res.errors[0].startswith("CPU affinity [4095]: ")
        assert "CPU affinity [4095]" in caplog.text
        assert res.cpus  # still runs on the CPUs it had
    finally:
        restore(res)


def test_gc_frozen_and_restored():
    was = gc.isenabled()
    res = apply_realtime(RealtimeRequest(freeze_gc=True, switch_interval_s=None))
    assert res.gc_frozen and not gc.isenabled()
    restore(res)
    assert gc.isenabled() == was and gc.get_freeze_count() == 0
