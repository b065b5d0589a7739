"""``FaultEngine``: faults into the node's fault table, their events out of it.

One engine per loop (:class:`bevhil.rt.loop.HilLoop` makes it); the three ways to drive
faults use it: a scenario (:mod:`bevhil.faults.scenario`, loaded before the loop starts),
the pytest harness (``PlantHarness.fault``) and the control socket
(:mod:`bevhil.faults.server`). The compiled cycle does the work (no Python per frame);
the engine fills free rows, arms them, clears them on request and, when the cycle flags an
event, writes each start and end as a structured event of the run (``events.jsonl``:
``{"fault": {"id", "kind", "target", "params", "event", "cycle", "t_s"}}``) and frees the
row. Thread-safe: apply/clear may come from any thread.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from collections.abc import Mapping as AbcMapping
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from bevhil.canio.dbc import load_dbc
from bevhil.faults.spec import FaultDef, FaultSpecError, resolve
from bevhil.node import fault_kernels as fk
from bevhil.node.mapping import Mapping
from bevhil.node.tables import NodeTables

if TYPE_CHECKING:  # annotations only
    from cantools.database.can import Database

log = logging.getLogger("bevhil.faults")

__all__ = ["FaultEngine", "FaultHandle", "FaultSpecError"]

_PLANT_EXCLUSIVE = "plant"


class EventSink(Protocol):
    """Where each fault's start and end is written (the run's recorder: events.jsonl)."""

    def event(self, message: str, *, source: str = ..., t: float | None = ..., **fields: Any) -> None: ...


@dataclasses.dataclass
class FaultRecord:
    """What the engine knows of one fault (also after it ended)."""

    id: int
    fault: FaultDef
    row: int = -1  # table row while loaded, -1 before and after
    k0: float = -1.0  # start cycle (-1: the next cycle)
    k_on: int | None = None
    k_off: int | None = None
    how: str = ""  # "ended" (its duration), "cleared", "never began"

    def as_dict(self, period_s: float) -> dict[str, Any]:
        f = self.fault
        return {"id": self.id, "kind": f.kind, "target": f.target, "params": f.params,
                "duration_s": None if math.isinf(f.duration_s) else f.duration_s,
                "applied_s": None if self.k_on is None else self.k_on * period_s,
                "ended_s": None if self.k_off is None else self.k_off * period_s,
                "end": self.how or None}


class FaultHandle:
    """A fault applied through the engine: :meth:`clear` ends it (also as a context
    manager's exit)."""

    def __init__(self, engine: FaultEngine, rec: FaultRecord):
        self._engine = engine
        self._rec = rec

    @property
    def id(self) -> int:
        return self._rec.id

    @property
    def applied(self) -> bool:
        """True once the cycle started it (it may have ended since)."""
        return self._rec.k_on is not None

    @property
    def active(self) -> bool:
        self._engine.service()
        return self._rec.k_on is not None and self._rec.k_off is None

    @property
    def ended(self) -> bool:
        self._engine.service()
        return self._rec.k_off is not None

    @property
    def applied_s(self) -> float | None:
        """Loop time of the first cycle it acted on, s since the loop's start."""
        k = self._rec.k_on
        return None if k is None else k * self._engine.period_s

    @property
    def ended_s(self) -> float | None:
        k = self._rec.k_off
        return None if k is None else k * self._engine.period_s

    def wait_applied(self, timeout_s: float = 5.0) -> FaultHandle:
        self._engine.wait(lambda: self._rec.k_on is not None, timeout_s,
                          f"fault {self.id} to start")
        return self

    def clear(self, wait_s: float = 5.0) -> None:
        """End the fault at the next cycle (waits up to *wait_s* for the cycle to do it)."""
        self._engine.clear(self.id)
        if wait_s > 0:
            self._engine.wait(lambda: self._rec.k_off is not None, wait_s,
                              f"fault {self.id} to end")

    def __enter__(self) -> FaultHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._rec.k_off is None:
            self.clear()

    def __repr__(self) -> str:
        return f"<FaultHandle {self.id}: {self._rec.fault.describe()}>"


class FaultEngine:
    """The faults of one node (*table*: its ``flt`` array, *buf*: its plant buffer)."""

    def __init__(self, table: np.ndarray, tables: NodeTables, mapping: Mapping, period_s: float,
                 *, recorder: EventSink | None = None, external_plant: bool = False):
        self.table = table
        self.tables = tables
        self.mapping = mapping
        self.period_s = float(period_s)
        self.recorder = recorder
        self.external_plant = external_plant
        self._lock = threading.RLock()
        self._next_id = 1
        self._records: dict[int, FaultRecord] = {}
        self._by_row: dict[int, FaultRecord] = {}
        self._queue: list[tuple[float, int]] = []  # (k0, id) of faults not loaded yet
        self._choices_cache: dict[tuple[str, str], dict[str, int]] = {}
        self._db: Database | None = None
        #: how many faults began and ended (the run's meta and report)
        self.applied = 0
        self.ended = 0

    # ---- definitions ----
    def define(self, spec: AbcMapping, where: str = "fault") -> FaultDef:
        """Check *spec* against this node's mapping (raises FaultSpecError)."""
        return resolve(spec, self.tables, self.mapping, self.period_s, where=where,
                       external_plant=self.external_plant, choices=self._choices)

    def _choices(self, mname: str, sname: str) -> dict[str, int]:
        key = (mname, sname)
        if key not in self._choices_cache:
            if self._db is None:

                self._db = load_dbc(self.mapping.dbc_path)
            sig = self._db.get_message_by_name(mname).get_signal_by_name(sname)
            self._choices_cache[key] = {str(v): int(r) for r, v in (sig.choices or {}).items()}
        return self._choices_cache[key]

    # ---- applying ----
    def apply(self, spec: AbcMapping | FaultDef, **overrides: Any) -> FaultHandle:
        """Apply one fault: at once (the next cycle), or at ``at`` s since the loop began."""
        if not isinstance(spec, FaultDef):
            spec = self.define({**spec, **overrides})
        with self._lock:
            rec = self._new_record(spec)
            self._check_exclusive(rec, [r for r in self._records.values() if r.k_off is None
                                        and r is not rec and r.how == ""])
            if not self._load(rec):
                del self._records[rec.id]
                raise FaultSpecError(f"fault ({spec.kind}): expected a free row of the fault "
                                     f"table, but all {fk.NFAULT} hold faults pending or active")
        return FaultHandle(self, rec)

    def load_scenario(self, defs: Iterable[FaultDef]) -> list[FaultHandle]:
        """Queue a timeline (every fault with its ``at``); rows are loaded as they free."""
        defs = list(defs)
        with self._lock:
            recs = [self._new_record(d) for d in defs]
            _check_overlaps(recs, self.period_s)
            for r in sorted(recs, key=lambda r: r.k0):
                bisect.insort(self._queue, (r.k0, r.id))
            self._fill()
        return [FaultHandle(self, r) for r in recs]

    def clear(self, fault_id: int) -> None:
        with self._lock:
            rec = self._records.get(fault_id)
            if rec is None:
                raise FaultSpecError(f"fault clear: expected the id of a fault ("
                                     f"{', '.join(map(str, self._records)) or 'none applied'}), "
                                     f"but got {fault_id!r}")
            if rec.row >= 0:
                self.table[rec.row, fk.FT_CLEAR] = 1.0
            elif rec.k_off is None:  # still queued: it never begins
                self._queue = [(k, i) for k, i in self._queue if i != fault_id]
                rec.how = "never began"
                rec.k_off = -1

    def clear_all(self) -> None:
        with self._lock:
            for rec in list(self._records.values()):
                if rec.k_off is None:
                    self.clear(rec.id)

    def _new_record(self, d: FaultDef) -> FaultRecord:
        rec = FaultRecord(self._next_id, d)
        self._next_id += 1
        if d.at_s is not None:
            rec.k0 = float(round(d.at_s / self.period_s))
        self._records[rec.id] = rec
        return rec

    def _check_exclusive(self, rec: FaultRecord, others: list[FaultRecord]) -> None:
        """Plant faults of one kind act on one parameter: one at a time."""
        d = rec.fault
        if d.msg >= 0:
            return
        for o in others:
            if o.fault.kind == d.kind:
                raise FaultSpecError(f"fault ({d.kind}): expected no other {d.kind} fault at "
                                     f"the same time, but fault {o.id} is pending or active "
                                     f"(clear it first)")

    def _load(self, rec: FaultRecord) -> bool:
        free = np.flatnonzero(self.table[:, fk.FT_STATE] == fk.ST_FREE)
        if not free.size:
            return False
        r = int(free[0])
        f = rec.fault
        dur = math.inf if math.isinf(f.duration_s) else max(1.0, round(f.duration_s / self.period_s))
        rec.row = r
        self._by_row[r] = rec
        fk.arm_row(self.table[r], kind=f.code, msg=f.msg, bind=f.bind, a=f.a, b=f.b,
                   fault_id=rec.id, k0=rec.k0, k1=rec.k0 + dur if rec.k0 >= 0 else math.inf,
                   dur=dur)
        return True

    def _fill(self) -> None:
        while self._queue:
            k0, fid = self._queue[0]
            if not self._load(self._records[fid]):
                return
            self._queue.pop(0)

    # ---- events (the shell calls this when the cycle flags EV_FAULT) ----
    def service(self, now_wall: float | None = None) -> int:
        """Log the starts and ends the cycle flagged, free ended rows, load queued faults.
        Returns the number of events."""
        t = self.table
        if not (t[:, fk.FT_EV_ON].any() or t[:, fk.FT_EV_OFF].any()):
            return 0
        wall = time.time() if now_wall is None else now_wall
        n = 0
        with self._lock:
            for row in np.flatnonzero((t[:, fk.FT_EV_ON] != 0.0) | (t[:, fk.FT_EV_OFF] != 0.0)):
                r = int(row)
                rec = self._by_row.get(r)
                if rec is None:  # pragma: no cover - a row the engine did not load
                    t[r, fk.FT_EV_ON] = t[r, fk.FT_EV_OFF] = 0.0
                    continue
                if t[r, fk.FT_EV_ON] != 0.0:
                    t[r, fk.FT_EV_ON] = 0.0
                    rec.k_on = int(t[r, fk.FT_KON])
                    self.applied += 1
                    self._event(rec, "applied", rec.k_on, wall)
                    n += 1
                if t[r, fk.FT_EV_OFF] != 0.0 and t[r, fk.FT_STATE] == fk.ST_DONE:
                    t[r, fk.FT_EV_OFF] = 0.0
                    rec.k_off = int(t[r, fk.FT_KOFF])
                    if t[r, fk.FT_KON] < 0:
                        rec.how = "never began"
                    else:
                        rec.how = "cleared" if t[r, fk.FT_CLEAR] != 0.0 else "ended"
                        self.ended += 1
                    self._event(rec, rec.how, rec.k_off, wall)
                    n += 1
                    rec.row = -1
                    del self._by_row[r]
                    t[r, fk.FT_STATE] = fk.ST_FREE  # the row is Python's again
            self._fill()
        return n

    def _event(self, rec: FaultRecord, what: str, k: int, wall: float) -> None:
        f = rec.fault
        t_s = k * self.period_s
        text = f"fault {rec.id} {what} at t = {t_s:.3f} s (cycle {k}): {f.describe()}"
        fields = {"fault": {"id": rec.id, "kind": f.kind, "target": f.target,
                            "params": f.params, "event": what, "cycle": k, "t_s": t_s}}
        if self.recorder is not None:
            self.recorder.event(text, source=log.name, t=wall, **fields)
        log.info("%s", text, extra={"bevhil_recorded": True})

    # ---- views ----
    def records(self) -> list[FaultRecord]:
        with self._lock:
            return list(self._records.values())

    def summary(self) -> list[dict]:
        """Every fault of the run: kind, target, parameters, start and end (s)."""
        return [r.as_dict(self.period_s) for r in self.records()]

    def wait(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while True:
            self.service()
            if pred():
                return
            if time.monotonic() > end:
                raise TimeoutError(f"waited {timeout_s:g} s for {what}: is the loop running?")
            time.sleep(0.002)


def _check_overlaps(recs: list[FaultRecord], period_s: float) -> None:
    """More than NFAULT at once cannot be held; a plant fault kind twice at once is refused."""
    spans = []
    for r in recs:
        k0 = max(r.k0, 0.0)
        d = r.fault.duration_s
        k1 = math.inf if math.isinf(d) else k0 + max(1.0, round(d / period_s))
        spans.append((k0, k1, r))
    edges = sorted([(a, 1) for a, _, _ in spans] + [(b, -1) for _, b, _ in spans],
                   key=lambda e: (e[0], e[1]))
    now = 0
    for k, step in edges:
        now += step
        if now > fk.NFAULT:
            raise FaultSpecError(f"faults: expected at most {fk.NFAULT} faults at once, but "
                                 f"{now} overlap at t = {k * period_s:g} s")
    plant = [s for s in spans if s[2].fault.msg < 0]
    for i, (a0, a1, ra) in enumerate(plant):
        for b0, b1, rb in plant[i + 1:]:
            if ra.fault.kind == rb.fault.kind and a0 < b1 and b0 < a1:
                raise FaultSpecError(f"faults: expected one {ra.fault.kind} fault at a time, but "
                                     f"faults {ra.id} and {rb.id} overlap at t = "
                                     f"{max(a0, b0) * period_s:g} s")
