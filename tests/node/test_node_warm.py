"""PlantNode.warm_caches (kernel.warm): a dry plant step that changes no state."""

from __future__ import annotations

import numpy as np

from bevhil.config import Config
from bevhil.rt.loop import HilLoop


def test_warm_caches_changes_nothing_and_the_next_cycle_is_the_same():
    import can

    a = HilLoop(Config(), can.Bus(interface="virtual", channel="warm-a"), duration_s=0.01)
    b = HilLoop(Config(), can.Bus(interface="virtual", channel="warm-b"), duration_s=0.01)
    for lp in (a, b):
        lp.node.s[:] = a.node.s
    before = [x.copy() for x in (a.node.s, a.node.n, a.plant.buf)]
    for _ in range(3):
        a.node.warm_caches()
    for x, y in zip(before, (a.node.s, a.node.n, a.plant.buf)):
        assert np.array_equal(x, y, equal_nan=True)
    assert not np.array_equal(a.node._scratch, np.zeros_like(a.node._scratch))  # it did step
    for lp in (a, b):
        lp.node.cycle(0, 0.0, 0, 0, 0.0, False)
    assert np.array_equal(a.plant.buf, b.plant.buf, equal_nan=True)
    assert np.array_equal(a.node.s, b.node.s, equal_nan=True)
