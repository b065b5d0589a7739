"""PlantNode.warm_caches (kernel.warm): a dry plant step that changes no state."""

from __future__ import annotations

import numpy as np

from bevhil.config import Config
from bevhil.rt.loop import HilLoop


def test_warm_caches_changes_nothing_and_the_next_cycle_is_the_same():
    import can

    with can.Bus(interface="virtual", channel="warm-a") as bus_a, \
            can.Bus(interface="virtual", channel="warm-b") as bus_b:
        _check_warm(HilLoop(Config(), bus_a, duration_s=0.01),
                    HilLoop(Config(), bus_b, duration_s=0.01))


def _check_warm(a: HilLoop, b: HilLoop) -> None:
    from bevhil.node import kernel as kn
    from bevhil.plant import indices as ix

    for lp in (a, b):  # a torque request: a step moves the state
        lp.plant.buf[kn.OFF_U + ix.U_MODE] = ix.MODE_TORQUE
        lp.plant.buf[kn.OFF_U + ix.U_TORQUE] = 200.0
    before = [x.copy() for x in (a.node.s, a.node.n, a.plant.buf)]
    for _ in range(3):
        a.node.warm_caches()
    for x, y in zip(before, (a.node.s, a.node.n, a.plant.buf)):
        assert np.array_equal(x, y, equal_nan=True)
    x = slice(kn.OFF_X, kn.OFF_X + ix.NX)
    assert not np.array_equal(a.node._scratch[x], a.plant.buf[x])  # it did step, on the copy
    for lp in (a, b):
        lp.node.cycle(0, 0.0, 0, 0, 0.0, False)
    assert np.array_equal(a.plant.buf, b.plant.buf, equal_nan=True)
    assert np.array_equal(a.node.s, b.node.s, equal_nan=True)
