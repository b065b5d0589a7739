"""The node and plant of a recorded run, stepped from its replay record.

:class:`Replay` builds the node exactly as the loop did (the recorded effective config, or
another one for a what-if; the recorded mapping and DBC copies; the recorded road), warms
it up the same way, checks it against the recorded initial state, arms the monitor at
the recorded ``t0`` and then runs every recorded cycle with its recorded ``now``, ``k``,
skipped deadlines, lateness, overrun flag and frames, applying the recorded failed sends
after it. The same compiled :func:`bevhil.node.kernel.node_cycle` runs, so with the same
bevhil the trace and the frames sent are the recorded ones bit for bit.

Two ways to run it:
* :meth:`Replay.run` (``bevhil replay``): all cycles in compiled chunks
  (:func:`replay_chunk`), as fast as the machine goes;
* iterating a :class:`Replay` (``bevhil.replay.open(run_dir)``): one :class:`CycleState`
  per cycle from Python, to stop at the cycle where something began. Both give the same
  bits (tests/replay).

Faults: the fault engine logs each start and end of an injected fault with its cycle
in ``events.jsonl``; :func:`apply_faults` loads them into the replay node's fault table
to start and end at those cycles (:mod:`bevhil.replay.faults`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bevhil._jit import njit
from bevhil.config import Config
from bevhil.config.load import config_from_dict, load_config, to_dict
from bevhil.node import kernel as kn
from bevhil.node.mapping import load_mapping
from bevhil.node.node import PlantNode
from bevhil.node.quantities import ControlCommand, PlantState
from bevhil.node.tables import build_tables
from bevhil.plant import indices as ix
from bevhil.replay.compare import Comparison, compare_run
from bevhil.replay.faults import fault_events, load_recorded_faults
from bevhil.replay.load import ReplayRecord, load_record
from bevhil.replay.output import write_outputs
from bevhil.rundir.reader import Run
from bevhil.sim.plant import Plant
from bevhil.sim.scenarios import Scenario
from bevhil.sim.trace import NCOL, TRACE_COLUMNS, fill_trace_row

__all__ = ["Replay", "CycleState", "replay_chunk", "run_replay", "apply_faults"]

# event rows (int64): cycle index i, k, events bits, last PlantControl action
EVC = 4
# tx rows (int64): k, bus, id, flags, len, message, failed
TXC = 7


def apply_faults(replay: Replay, faults: list[dict]) -> int:
    """Re-apply the recorded fault injections at their cycles
    (:func:`bevhil.replay.faults.load_recorded_faults`); returns how many."""
    if not faults:
        return 0

    return load_recorded_faults(replay.node, replay.tables, replay.mapping,
                                replay.record.period_s, faults,
                                where=str(replay.record.path / "events.jsonl"))


@dataclass
class CycleState:
    """One replayed cycle (from :class:`Replay` iteration). ``i`` the cycle's row, ``k`` its
    deadline index, ``now`` its wake time (s), ``t`` plant time after it (s), ``state`` the
    PlantState name, ``rx`` the frames it consumed and ``tx`` the frames it sent as
    ``(frame id, bytes)``, ``events`` what the node flagged (``"timeout"``, ``"recovered"``,
    ``"nonfinite"``, ``"control:RESET"``, ``"fault"`` ...), ``outputs`` the node's outputs (SI,
    :data:`bevhil.node.quantities.OUTPUTS` order, as of its last tx). ``node``/``plant`` are
    the live objects (read them, do not change them)."""

    i: int
    k: int
    now: float
    t: float
    state: str
    rx: list
    tx: list
    events: list
    node: PlantNode
    plant: Plant

    @property
    def soc(self) -> float:
        return float(self.plant.x[_ix().X_SOC])

    @property
    def speed_m_s(self) -> float:
        return float(self.plant.y[_ix().Y_SPEED])


def _ix():
    return ix


def _event_names(bits: int, action: int) -> list[str]:
    out = []
    if bits & (kn.EV_TIMEOUT | kn.EV_TIMEOUT_IDLE):
        out.append("timeout")
    if bits & kn.EV_RECOVERED:
        out.append("recovered")
    if bits & kn.EV_NONFINITE:
        out.append("nonfinite")
    if bits & kn.EV_CONTROL:
        out.append(f"control:{ControlCommand(action).name}")
    if bits & kn.EV_FAULT:
        out.append("fault")  # an injected fault began or ended (replay.faults has which)
    return out


@njit(nogil=True)
def replay_chunk(node_args, ks, nows, lates, skipped, overran, nrx, fr_start, fr_meta,
                 fr_data, fail_start, fail_count, fail_m, i0, i1, rx_meta, rx_data, tx_meta,
                 tx_data, plant_x, plant_u, plant_y, trace_every, trace_k, trace_out,
                 trace_k_out, tx_out, tx_out_data, ev_out, counts):
    """Cycles ``[i0, i1)`` of a record in one compiled call. *counts* (int64[4]) in/out:
    trace rows, tx rows, event rows written, and the next trace deadline index; returns
    the next trace index. The same order as the loop: frames into the receive records,
    :func:`bevhil.node.kernel.node_cycle`, the failed sends' carry, the trace row."""
    (msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms, ring, vals, out, buf,
     init, flt, dq_meta, dq_data) = node_args
    ntr = counts[0]
    ntxo = counts[1]
    nev = counts[2]
    for i in range(i0, i1):
        m = nrx[i]
        f0 = fr_start[i]
        for j in range(m):
            for c in range(4):
                rx_meta[j, c] = fr_meta[f0 + j, c]
            rx_meta[j, 4] = 0
            rx_meta[j, 5] = 0
            for c in range(64):
                rx_data[j, c] = fr_data[f0 + j, c]
        k = ks[i]
        ntx = kn.node_cycle(msg, bind, bindf, enum, muxv, reserved, e2e_rows, par, s, n, ms,
                            ring, vals, out, buf, init, flt, dq_meta, dq_data, rx_meta, rx_data,
                            m, nows[i], k, skipped[i], lates[i], overran[i] != 0, tx_meta,
                            tx_data)
        nf = fail_count[i]
        for j in range(ntx):
            row = tx_out[ntxo]
            row[0] = k
            row[1] = tx_meta[j, 0]
            row[2] = tx_meta[j, 1]
            row[3] = tx_meta[j, 2]
            row[4] = tx_meta[j, 3]
            row[5] = tx_meta[j, 4]
            row[6] = 0
            for jj in range(nf):
                if fail_m[fail_start[i] + jj] == tx_meta[j, 4]:
                    row[6] = 1
            for c in range(64):
                tx_out_data[ntxo, c] = tx_data[j, c]
            ntxo += 1
        for jj in range(nf):
            kn.tx_failed(s, msg, fail_m[fail_start[i] + jj])
        if s[kn.S_EVENTS] != 0.0:
            ev_out[nev, 0] = i
            ev_out[nev, 1] = k
            ev_out[nev, 2] = np.int64(s[kn.S_EVENTS])
            ev_out[nev, 3] = np.int64(s[kn.S_LAST_ACTION])
            s[kn.S_EVENTS] = 0.0
            nev += 1
        if k >= trace_k:
            fill_trace_row(trace_out, ntr, s[kn.S_T], plant_x, plant_u, s[kn.S_DESIRED], plant_y)
            trace_k_out[ntr] = k
            ntr += 1
            trace_k = (k // trace_every + 1) * trace_every
    counts[0] = ntr
    counts[1] = ntxo
    counts[2] = nev
    counts[3] = trace_k
    return trace_k


#: the sections a what-if keeps from the recorded run: the node (monitor, PlantControl,
#: loop) and the bus stay as on the bench, only the plant changes
NODE_SECTIONS = ("loop", "control", "bus", "recording")


def what_if_config(recorded, other):
    """*other*'s plant with *recorded*'s node sections (:data:`NODE_SECTIONS`), validated;
    its ``source`` is *other*'s."""

    data = to_dict(other)
    rec = to_dict(recorded)
    for sec in NODE_SECTIONS:
        if sec in rec:
            data[sec] = rec[sec]
    return config_from_dict(data, other.source)


class Replay:
    """A recorded run rebuilt for replay; iterate it for :class:`CycleState` s, or
    :meth:`run` it to the end. *config*: another configuration (path or Config) for a
    what-if; None: the run's own (``replay/config.toml``)."""

    def __init__(self, run_dir: str | os.PathLike, config: str | os.PathLike | Config | None = None, *,
                 record: ReplayRecord | None = None):
        self.record = rec = record if record is not None else load_record(run_dir)
        self.what_if = config is not None
        recorded = load_config(rec.file("config"))
        if config is None:
            cfg = recorded
        else:
            other = config if isinstance(config, Config) else load_config(config)
            cfg = what_if_config(recorded, other)
        self.cfg = cfg
        lp = rec.record["loop"]
        period = float(lp["period_s"])
        dbc = rec.file("dbc")
        self.mapping = load_mapping(rec.file("mapping"), dbc=str(dbc.resolve()))
        self.tables = build_tables(self.mapping, period)
        ini = rec.initial
        terr = rec.record.get("terrain") or {}
        road = Scenario(name=str(terr.get("name", "recorded")), duration_s=0.0,
                        cycle_t=np.zeros(2), cycle_v=np.zeros(2),
                        grade_x=np.array(ini["grade_x"]), grade_rad=np.array(ini["grade_rad"]),
                        grade_by_distance=bool(terr.get("grade_by_distance", False)))
        self.plant = Plant(cfg, period, terrain=road)
        self.node = PlantNode(self.tables, self.plant, cfg, max_rx=int(lp["max_rx"]),
                              max_catchup_steps=int(lp["max_catchup_steps"]),
                              status_window_cycles=int(lp["status_window_cycles"]))
        # the loop's Init: the same warm-ups (they leave the state as it was)
        self.plant.warm_up()
        self.node.warm_up()
        self.events_recorded = Run(rec.path).events()
        #: the recorded fault injections, re-applied at their cycles (bevhil.replay.faults)
        self.faults = fault_events(self.events_recorded)
        # a scenario's faults wait in the table at the start: they are replayed from
        # their events, so the table is not compared then
        self.initial_diffs = self._check_initial(ini, skip=("flt",) if self.faults else ())
        self.faults_loaded = apply_faults(self, self.faults)
        self.node.reset_monitor(rec.t0)
        self.trace_every = int(lp["trace_every_cycles"])
        self._trace_k = 0
        self.i = 0
        f = rec.frames
        self._fr_meta = np.stack([f["bus"].astype(np.int64), f["id"].astype(np.int64),
                                  f["flags"].astype(np.int64), f["len"].astype(np.int64)],
                                 axis=1) if f.shape[0] else np.zeros((0, 4), np.int64)
        self._fr_data = np.ascontiguousarray(f["data"]) if f.shape[0] else np.zeros((0, 64), np.uint8)
        self._fail_index(rec)
        self.version = rec.record.get("bevhil_version")

    # ---- set-up ----
    def _check_initial(self, ini: dict, skip: tuple[str, ...] = ()) -> list[tuple]:
        """(array, index, recorded, replayed) of the first differences from the recorded
        initial state (empty: the node and plant start exactly as the run's did)."""
        node = self.node
        t = self.tables
        mine = {"s": node.s, "n": node.n, "ms": node.ms, "ring": node.ring, "par": node.par,
                "init": node.init, "buf": self.plant.buf, "flt": node.flt,
                "dq_meta": node.dq_meta, "dq_data": node.dq_data, "msg": t.msg, "bind": t.bind,
                "bindf": t.bindf, "enum": t.enum, "muxv": t.muxv, "reserved": t.reserved,
                "e2e": t.e2e}
        diffs: list[tuple[str, tuple[int, ...] | None, Any, Any]] = []
        for name, a in mine.items():
            if name not in ini or name in skip:
                continue
            b = ini[name]
            if a.shape != b.shape:
                diffs.append((name, None, b.shape, a.shape))
                continue
            if a.dtype.kind == "f":
                ne = a.view(np.uint64) != b.view(np.uint64)
            else:
                ne = a != b
            idx = np.argwhere(ne)
            if idx.size:
                j = tuple(int(v) for v in idx[0])
                diffs.append((name, j, b[j].item(), a[j].item()))
        return diffs

    def _fail_index(self, rec: ReplayRecord) -> None:
        """Failed sends: per cycle row, the message indexes (by bus, id and 29-bit flag)."""
        n = rec.cycles
        self._fail_start = np.zeros(n, dtype=np.int64)
        self._fail_count = np.zeros(n, dtype=np.int64)
        ms: list[int] = []
        fl = rec.failed
        if fl.shape[0]:
            t = self.tables.msg
            key = {(int(t[m, kn.M_BUS]), int(t[m, kn.M_ID]), int(t[m, kn.M_FLAGS]) & 1): m
                   for m in range(t.shape[0]) if t[m, kn.M_ROLE] == 2}
            pos = np.searchsorted(rec.k, fl["cycle"])
            order = np.argsort(pos, kind="stable")
            for j in order:
                i = int(pos[j])
                r = fl[j]
                m = key.get((int(r["bus"]), int(r["id"]), int(r["flags"]) & 1))
                if i >= n or rec.k[i] != r["cycle"] or m is None:
                    continue
                if self._fail_count[i] == 0:
                    self._fail_start[i] = len(ms)
                self._fail_count[i] += 1
                ms.append(m)
        self._fail_m = np.array(ms, dtype=np.int64)

    # ---- stepping from Python ----
    def __iter__(self) -> Replay:
        return self

    def __len__(self) -> int:
        return self.record.cycles

    def __next__(self) -> CycleState:
        rec = self.record
        i = self.i
        if i >= rec.cycles:
            raise StopIteration
        node = self.node
        m = int(rec.nrx[i])
        f0 = int(rec.fr_start[i])
        node.rx_meta[:m, :4] = self._fr_meta[f0:f0 + m]
        node.rx_meta[:m, 4:] = 0
        node.rx_data[:m] = self._fr_data[f0:f0 + m]
        k = int(rec.k[i])
        ntx = node.cycle(m, float(rec.now[i]), k, int(rec.skipped[i]), float(rec.late[i]),
                         bool(rec.overran[i]))
        tx = [(int(node.tx_meta[j, kn.R_ID]), bytes(node.tx_data[j, :node.tx_meta[j, kn.R_LEN]]))
              for j in range(ntx)]
        for jj in range(int(self._fail_count[i])):
            node.tx_failed(int(self._fail_m[self._fail_start[i] + jj]))
        bits = node.take_events()
        events = _event_names(bits, int(node.s[kn.S_LAST_ACTION])) if bits else []
        self.i = i + 1
        if k >= self._trace_k:
            self._trace_k = (k // self.trace_every + 1) * self.trace_every
        rx = [(int(self._fr_meta[f0 + j, 1]), bytes(self._fr_data[f0 + j, :self._fr_meta[f0 + j, 3]]))
              for j in range(m)]
        return CycleState(i=i, k=k, now=float(rec.now[i]), t=float(node.s[kn.S_T]),
                          state=PlantState(node.state).name, rx=rx, tx=tx, events=events,
                          node=node, plant=self.plant)

    def seek(self, k: int) -> CycleState | None:
        """Step until the cycle with deadline index >= *k* has run; its state (None: the
        record ends before)."""
        for st in self:
            if st.k >= k:
                return st
        return None

    def until(self, pred: Callable[[CycleState], object]) -> CycleState | None:
        """Step until ``pred(state)`` is true; that state (None: never)."""
        for st in self:
            if pred(st):
                return st
        return None

    def trace_row(self) -> np.ndarray:
        """The trace row of the plant now (what the loop records on a trace cycle)."""
        row = np.zeros((1, NCOL))
        fill_trace_row(row, 0, self.node.s[kn.S_T], self.plant.x, self.plant.u,
                       self.node.desired_speed, self.plant.y)
        out: np.ndarray = row[0]
        return out

    # ---- to the end, compiled ----
    def run(self, chunk: int = 20000) -> ReplayResult:
        """Every cycle left, in compiled chunks; the trace, the frames sent and the
        node's events (see :class:`ReplayResult`)."""

        rec = self.record
        node, plant = self.node, self.plant
        n = rec.cycles
        ntxm = max(1, int(np.sum(self.tables.msg[:, kn.M_ROLE] == 2)))
        cap_tx = chunk * ntxm
        cap_tr = chunk // max(1, min(self.trace_every, chunk)) + 2
        traces, tks, txs, txd, evs = [], [], [], [], []
        trace_out = np.zeros((cap_tr, NCOL))
        trace_k_out = np.zeros(cap_tr, dtype=np.int64)
        tx_out = np.zeros((cap_tx, TXC), dtype=np.int64)
        tx_out_data = np.zeros((cap_tx, 64), dtype=np.uint8)
        ev_out = np.zeros((chunk, EVC), dtype=np.int64)
        counts = np.zeros(4, dtype=np.int64)
        args = node._args
        t_start = time.perf_counter()
        i = self.i
        while i < n:
            i1 = min(n, i + chunk)
            counts[:3] = 0
            self._trace_k = replay_chunk(
                args, rec.k, rec.now, rec.late, rec.skipped, rec.overran, rec.nrx,
                rec.fr_start, self._fr_meta, self._fr_data, self._fail_start,
                self._fail_count, self._fail_m, i, i1, node.rx_meta, node.rx_data,
                node.tx_meta, node.tx_data, plant.x, plant.u, plant.y, self.trace_every,
                self._trace_k, trace_out, trace_k_out, tx_out, tx_out_data, ev_out, counts)
            a, b, c = int(counts[0]), int(counts[1]), int(counts[2])
            traces.append(trace_out[:a].copy())
            tks.append(trace_k_out[:a].copy())
            txs.append(tx_out[:b].copy())
            txd.append(tx_out_data[:b].copy())
            evs.append(ev_out[:c].copy())
            i = i1
        wall = time.perf_counter() - t_start
        self.i = i
        plant.t = float(node.s[kn.S_T])
        events = []
        for row in (np.concatenate(evs) if evs else np.zeros((0, EVC), np.int64)):
            events.append({"cycle": int(row[1]), "row": int(row[0]),
                           "events": _event_names(int(row[2]), int(row[3]))})
        return ReplayResult(
            trace=np.concatenate(traces) if traces else np.zeros((0, NCOL)),
            trace_k=np.concatenate(tks) if tks else np.zeros(0, np.int64),
            tx=np.concatenate(txs) if txs else np.zeros((0, TXC), np.int64),
            tx_data=np.concatenate(txd) if txd else np.zeros((0, 64), np.uint8),
            events=events, wall_s=wall, cycles=n,
            run_s=float(rec.k[-1] + 1) * rec.period_s if n else 0.0)


@dataclass
class ReplayResult:
    """A replay's output: ``trace`` (rows x :data:`TRACE_COLUMNS`, float64) with the cycle
    of each row in ``trace_k``; ``tx`` (rows: k, bus, id, flags, len, message, failed-on-
    the-bench) and ``tx_data`` the frames the plant sent; ``events`` per cycle;
    ``wall_s`` the replay's time and ``run_s`` the run's length (s)."""

    trace: np.ndarray
    trace_k: np.ndarray
    tx: np.ndarray
    tx_data: np.ndarray
    events: list
    wall_s: float
    cycles: int
    run_s: float

    @property
    def speed(self) -> float:
        """Times faster than real time."""
        return self.run_s / self.wall_s if self.wall_s > 0 else math.inf

    def trace_dict(self) -> dict[str, np.ndarray]:
        return {name: self.trace[:, i] for i, name in enumerate(TRACE_COLUMNS)}


def run_replay(run_dir: str | os.PathLike, out: str | os.PathLike | None = None,
               config: str | os.PathLike | Config | None = None,
               can_log: str = "can.blf") -> tuple[Replay, ReplayResult, Comparison]:
    """Replay *run_dir* to the end, compare with the recording and, with *out*, write the
    outputs (:func:`bevhil.replay.output.write_outputs`). Returns ``(Replay, ReplayResult,
    Comparison)``."""

    rp = Replay(run_dir, config=config)
    res = rp.run()
    cmp = compare_run(rp, res)
    if out is not None:

        write_outputs(Path(out), rp, res, cmp, can_log=can_log)
    return rp, res, cmp
