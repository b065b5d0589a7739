"""Recorded fault injections re-applied at their cycles (docs/faults.md, docs/replay.md).

The fault engine logs every start and end of a fault as an event of the run
(``events.jsonl``: ``{"fault": {"id", "kind", "target", "params", "event", "cycle",
"t_s"}}``). The compiled cycle starts a pending row of the fault table at the first
deadline ``k >= FT_K0`` and ends it at the first ``k >= FT_K1`` (or on ``FT_CLEAR``);
``FT_KON``/``FT_KOFF`` are those cycles, and they are what the events carry. So a replay
that loads each recorded fault into the replay node's table before the first cycle, with
``FT_K0`` its "applied" cycle and ``FT_K1`` its "ended"/"cleared" cycle, makes the cycle
start and end it where the bench did, whatever cleared it there (a duration, the
harness, the control socket). Its definition (kind, target, parameters) is resolved
against the replay's tables with the fault engine's own ``define``.

Limits: at most ``fault_kernels.NFAULT`` faults per run (the rows are loaded at once,
in the order they began, not reused); a fault that never began changes nothing and is
left out.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from bevhil.faults.engine import FaultEngine
from bevhil.faults.spec import KINDS
from bevhil.node import fault_kernels as fk
from bevhil.replay.load import ReplayError

if TYPE_CHECKING:  # annotations only
    from bevhil.node.mapping import Mapping
    from bevhil.node.node import PlantNode
    from bevhil.node.tables import NodeTables

__all__ = ["fault_events", "load_recorded_faults"]


def fault_events(events: list[dict]) -> list[dict]:
    """The fault-injection events of a run, as ``{"id", "kind", "target", "params",
    "event", "cycle", ...}`` (bevhil.faults logs them as ``{"fault": {...}}``)."""
    out = []
    for e in events:
        f = e.get("fault")
        if isinstance(f, dict) and "cycle" in f:
            out.append(f)
    return out


def _spec(f: dict) -> dict:
    """The fault engine's spec of a recorded fault (its target split back into keys)."""

    kind = KINDS[f["kind"]]
    spec = {"kind": f["kind"], **(f.get("params") or {})}
    target = str(f.get("target") or "")
    if kind.target == "signal":
        mname, _, sname = target.partition(".")
        spec["message"], spec["signal"] = mname, sname
    elif kind.target in ("message", "rx"):
        spec["message"] = target
    return spec


def load_recorded_faults(node: PlantNode, tables: NodeTables, mapping: Mapping, period_s: float,
                         faults: list[dict],
                         where: str = "events.jsonl") -> int:
    """Load the recorded *faults* (:func:`fault_events`) into *node*'s fault table, each
    to start at its "applied" cycle and end at its "ended"/"cleared" cycle (never, if the
    run ended first). Returns the rows loaded."""

    eng = FaultEngine(node.flt, tables, mapping, period_s)
    by_id: dict = {}
    for f in faults:
        by_id.setdefault(f.get("id"), {})[f.get("event")] = f
    started = sorted(((evs["applied"]["cycle"], fid, evs) for fid, evs in by_id.items()
                      if "applied" in evs), key=lambda t: (t[0], t[1]))
    if len(started) > node.flt.shape[0]:
        raise ReplayError(f"{where}: expected at most {node.flt.shape[0]} faults (the rows "
                          f"of the fault table) to replay, but the run has {len(started)}")
    for r, (k_on, fid, evs) in enumerate(started):
        on = evs["applied"]
        off = evs.get("ended") or evs.get("cleared")
        try:
            d = eng.define(_spec(on), where=f"{where}: fault {fid}")
        except Exception as exc:
            raise ReplayError(f"{where}: fault {fid} ({on.get('kind')} {on.get('target')}): "
                              f"expected a definition this node accepts, but got: {exc}") from None
        k1 = float(off["cycle"]) if off is not None else math.inf
        fk.arm_row(node.flt[r], kind=d.code, msg=d.msg, bind=d.bind, a=d.a, b=d.b,
                   fault_id=float(fid), k0=float(k_on), k1=k1, dur=k1 - float(k_on))
    return len(started)
