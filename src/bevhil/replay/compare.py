"""The replayed run against the recorded one: bit for bit, or the first divergence.

The trace is compared as float64 bit patterns (``replay/trace.bin`` holds the recorded
rows exactly; ``trace.csv``'s ``%.10g`` text could not tell a last-bit difference). The
frames the plant sent are compared in order with the recorded CAN log's sent frames
(id and data; sends that failed on the bench are not in the log and are left out).
A divergence names the time, the cycle, the signal and both values.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cantools
import numpy as np

from bevhil.node.kernel import M_FLAGS, M_ID, M_ROLE
from bevhil.node.tables import FL_EXT, ROLE_TX, NodeTables
from bevhil.replay.capture import bevhil_version
from bevhil.rt.loop import machine_facts
from bevhil.rundir import records as rc
from bevhil.rundir.reader import Run
from bevhil.sim.trace import TRACE_COLUMNS

if TYPE_CHECKING:  # annotations only: the engine imports this module
    from bevhil.replay.engine import Replay, ReplayResult

__all__ = ["Comparison", "Divergence", "compare_run", "first_trace_divergence",
           "first_frame_divergence"]


@dataclass
class Divergence:
    """Where two runs first differ: ``what`` (``trace``, ``can``, ``initial``), the plant
    time ``t_s`` and cycle ``k`` (None where unknown), the signal (trace column, or DBC
    message.signal), and the recorded and replayed values."""

    what: str
    t_s: float | None
    k: int | None
    signal: str
    recorded: object
    replayed: object

    def text(self) -> str:
        where = []
        if self.t_s is not None:
            where.append(f"t = {self.t_s:.6f} s")
        if self.k is not None:
            where.append(f"cycle {self.k}")
        at = f" at {', '.join(where)}" if where else ""
        return (f"first divergence ({self.what}){at}: {self.signal}: recorded "
                f"{_fmt(self.recorded)}, replayed {_fmt(self.replayed)}")

    def to_dict(self) -> dict:
        return {"what": self.what, "t_s": self.t_s, "k": self.k, "signal": self.signal,
                "recorded": _jsonable(self.recorded), "replayed": _jsonable(self.replayed)}


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (bytes, bytearray)):
        return v.hex(" ")
    return str(v)


def _jsonable(v):
    if isinstance(v, (bytes, bytearray)):
        return v.hex(" ")
    if isinstance(v, float) and not np.isfinite(v):
        return repr(v)
    if isinstance(v, tuple):
        return list(v)
    return v


@dataclass
class Comparison:
    """``identical``: trace and sent frames equal bit for bit and the initial state too.
    ``divergence``: the first of ``initial``, ``trace``, ``can`` that differs (None if
    identical). Counts of rows and frames on both sides; ``notes`` (versions, config)."""

    identical: bool
    divergence: Divergence | None
    trace_rows: tuple
    frames: tuple
    trace_divergence: Divergence | None = None
    can_divergence: Divergence | None = None
    initial_divergence: Divergence | None = None
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        d = lambda x: None if x is None else x.to_dict()  # noqa: E731
        return {"identical": self.identical, "divergence": d(self.divergence),
                "trace_rows": {"recorded": self.trace_rows[0], "replayed": self.trace_rows[1]},
                "frames_sent": {"recorded": self.frames[0], "replayed": self.frames[1]},
                "trace_divergence": d(self.trace_divergence),
                "can_divergence": d(self.can_divergence),
                "initial_divergence": d(self.initial_divergence), "notes": self.notes}


def first_trace_divergence(rec: np.ndarray, rec_cols: Sequence[str], rep: np.ndarray, rep_cols: Sequence[str],
                           rep_k: np.ndarray | None = None) -> Divergence | None:
    """The first row and column (in row order) where two traces differ in any bit, over
    the columns both have; a shorter trace diverges where it ends."""
    common = [c for c in rec_cols if c in rep_cols]
    ia = [list(rec_cols).index(c) for c in common]
    ib = [list(rep_cols).index(c) for c in common]
    n = min(rec.shape[0], rep.shape[0])
    a = np.ascontiguousarray(rec[:n][:, ia]).view(np.uint64)
    b = np.ascontiguousarray(rep[:n][:, ib]).view(np.uint64)
    ne = np.argwhere(a != b)
    t_col = list(rec_cols).index("t_s") if "t_s" in rec_cols else None
    if ne.size:
        r, c = (int(v) for v in ne[0])
        return Divergence("trace", None if t_col is None else float(rec[r, t_col]),
                          None if rep_k is None else int(rep_k[r]), common[c],
                          float(rec[r, ia[c]]), float(rep[r, ib[c]]))
    if rec.shape[0] != rep.shape[0]:
        r = n
        t = float(rec[r, t_col]) if t_col is not None and r < rec.shape[0] else None
        return Divergence("trace", t, None, "rows", rec.shape[0], rep.shape[0])
    return None


def _recorded_sent(run_dir: str | os.PathLike, tables: NodeTables) -> list:
    """(id, data) of every frame the plant sent, in the recorded CAN log's order: frames
    not marked received whose id (and 11/29-bit format) is one of the mapping's tx
    messages."""

    msg = tables.msg
    ids = {(int(msg[m, M_ID]), bool(msg[m, M_FLAGS] & FL_EXT)) for m in range(msg.shape[0])
           if msg[m, M_ROLE] == ROLE_TX}
    out = []
    for ch in Run(run_dir).frame_chunks():
        ext = (ch.flags & rc.F_EXTENDED) != 0
        for i in np.nonzero(~ch.error)[0]:
            if (int(ch.ids[i]), bool(ext[i])) in ids:
                out.append((int(ch.ids[i]), bytes(ch.data[i, :int(ch.length[i])]),
                            bool(ch.rx[i])))
    # a format that keeps no direction (python-can's CSV) reads every frame as received:
    # then the tx ids alone tell the plant's frames
    if any(not rx for _, _, rx in out):
        out = [f for f in out if not f[2]]
    return [(fid, data) for fid, data, _ in out]


def first_frame_divergence(recorded: list, rp: Replay, res: ReplayResult) -> tuple[Divergence | None, int]:
    """The first sent frame (in order) whose id or data differ; the signal is named with
    the DBC (the first signal whose decoded value differs). Returns (divergence, frames
    replayed that the bench sent)."""
    sent = np.nonzero(res.tx[:, 6] == 0)[0]
    n = min(len(recorded), len(sent))
    period = rp.record.period_s
    for j in range(n):
        row = res.tx[sent[j]]
        fid = int(row[2])
        data = bytes(res.tx_data[sent[j], :int(row[4])])
        rid, rdata = recorded[j]
        if rid == fid and rdata == data:
            continue
        k = int(row[0])
        t = k * period  # the cycle's deadline, s since the first
        name = rp.tables.names[int(row[5])]
        sig, a, b = _signal_diff(rp, fid, rdata, data)
        if rid != fid:
            return Divergence("can", t, k, f"{name} frame id", hex(rid), hex(fid)), len(sent)
        return Divergence("can", t, k, f"{name}.{sig}" if sig else f"{name} data",
                          a if sig else rdata, b if sig else data), len(sent)
    if len(recorded) != len(sent):
        return Divergence("can", None, None, "frames sent", len(recorded), len(sent)), len(sent)
    return None, len(sent)


def _signal_diff(rp: Replay, fid: int, a: bytes, b: bytes) -> tuple[str | None, float | bytes, float | bytes]:
    try:

        db = cantools.database.load_file(str(rp.record.file("dbc")))
        assert isinstance(db, cantools.database.can.Database)  # a DBC loads as one
        m = db.get_message_by_frame_id(fid)
        da = m.decode(a, decode_choices=False, scaling=True)
        dbv = m.decode(b, decode_choices=False, scaling=True)
        assert isinstance(da, dict) and isinstance(dbv, dict)  # not decoding containers
    except Exception:
        return None, a, b
    for s in m.signals:
        va, vb = da.get(s.name), dbv.get(s.name)
        if va != vb:
            # numbers (decode_choices=False); cantools lists a multiplexer before the signals
            # it selects, so it differs first where the two frames carry different signals
            assert isinstance(va, (int, float)) and isinstance(vb, (int, float))
            return s.name, float(va), float(vb)
    return None, a, b


def compare_run(rp: Replay, res: ReplayResult) -> Comparison:
    """The replay *res* of :class:`bevhil.replay.engine.Replay` *rp* against its record."""

    rec = rp.record
    notes = list(rec.notes)
    now_v = bevhil_version()
    if rec.record.get("bevhil_version") != now_v:
        notes.append(f"recorded with bevhil {rec.record.get('bevhil_version')}, replayed with "
                     f"{now_v}")
    notes += _stack_notes(rec.meta.get("machine") or {})
    if rp.what_if:
        notes.append(f"what-if: replayed with {rp.cfg.source} instead of the recorded config")
    init = None
    if rp.initial_diffs:
        name, idx, a, b = rp.initial_diffs[0]
        init = Divergence("initial", None, None, f"initial state {name}{list(idx) if idx else ''}",
                          a, b)
    tdiv = first_trace_divergence(rec.trace, rec.trace_columns, res.trace, TRACE_COLUMNS,
                                  res.trace_k)
    recorded = _recorded_sent(rec.path, rp.tables)
    cdiv, nrep = first_frame_divergence(recorded, rp, res)
    if rp.what_if and init is not None:  # another plant starts differently on purpose
        notes.append(f"what-if: the initial state differs from the recorded one ({init.signal})")
        first = _earliest(tdiv, cdiv)
    else:
        first = init or _earliest(tdiv, cdiv)
    return Comparison(identical=first is None, divergence=first,
                      trace_rows=(int(rec.trace.shape[0]), int(res.trace.shape[0])),
                      frames=(len(recorded), nrep), trace_divergence=tdiv,
                      can_divergence=cdiv, initial_divergence=init, notes=notes)


def _stack_notes(recorded: dict) -> list[str]:
    """What differs in the numeric stack between the bench and here (the compiled code's
    bits depend on numba/LLVM, numpy, libm and the CPU): one note each."""

    here = machine_facts()
    out = []
    for key in ("machine", "python", "numba", "numpy"):
        a, b = recorded.get(key), here.get(key)
        if a is not None and a != b:
            out.append(f"recorded with {key} {a}, replayed with {b}: a difference in the last "
                       f"bits can come from the numeric stack, not from bevhil")
    return out


def _earliest(a: Divergence | None, b: Divergence | None) -> Divergence | None:
    if a is None or b is None:
        return a or b
    ka = a.k if a.k is not None else 1 << 62
    kb = b.k if b.k is not None else 1 << 62
    return a if ka <= kb else b

