"""The replay record of a run folder read back and checked (:func:`load_record`).

Every file the replay needs is checked before anything runs: a missing one is one line
naming it (a run recorded by a bevhil older than the replay record has no ``replay/``),
a file the recording says it lost rows of is refused, and ``cycles.bin``, ``timing.bin``
and ``frames.bin`` must agree cycle by cycle (same ``k``, as many frames as ``rx``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bevhil.errors import BevhilError
from bevhil.replay import record as rr
from bevhil.rt.timing import read_timing
from bevhil.rundir.layout import TIMING_FILE

__all__ = ["ReplayError", "ReplayRecord", "load_record"]


class ReplayError(BevhilError):
    """A run folder that cannot be replayed (one line: which file, expected, got)."""


@dataclass
class ReplayRecord:
    """A run's replay record. Per executed cycle ``i`` (arrays of equal length): ``k``
    deadline index, ``now`` wake time (s), ``late`` lateness (s), ``skipped`` deadlines
    dropped before it, ``overran`` (0/1: the previous cycle overran), ``nrx``; frames
    ``[fr_start[i], fr_start[i] + nrx[i])`` of ``frames`` are the ones it consumed.
    ``failed``: the frame rows of sends that failed (kind 1). ``t0``: the first deadline
    (the monitor is armed at it)."""

    path: Path
    record: dict
    meta: dict
    t0: float
    k: np.ndarray
    now: np.ndarray
    late: np.ndarray
    skipped: np.ndarray
    overran: np.ndarray
    nrx: np.ndarray
    fr_start: np.ndarray
    frames: np.ndarray
    failed: np.ndarray
    trace: np.ndarray
    trace_columns: list
    initial: dict
    notes: list = field(default_factory=list)

    @property
    def cycles(self) -> int:
        return int(self.k.shape[0])

    @property
    def period_s(self) -> float:
        return float(self.record["loop"]["period_s"])

    def file(self, key: str) -> Path:
        """A copied file of the record (``config``, ``mapping``, ``dbc``)."""
        name: str = self.record["files"][key]["file"]
        return self.path / rr.REPLAY_DIR / name


def _need(run: Path, name: str) -> Path:
    p = run / name
    if not p.exists():
        hint = (" (the run was recorded by a bevhil older than the replay record, or "
                "without recording: docs/replay.md)") if name.startswith(rr.REPLAY_DIR) else ""
        raise ReplayError(f"{run}: expected {name} in the run folder, but it is missing{hint}")
    return p


def load_record(run_dir: str | os.PathLike) -> ReplayRecord:
    """Read and check the replay record of *run_dir* (a ``latest`` link is followed)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise ReplayError(f"{run}: expected a run folder, but it does not exist")
    rec_p = _need(run, rr.RECORD_FILE)
    try:
        record = json.loads(rec_p.read_text())
    except ValueError as exc:
        raise ReplayError(f"{rec_p}: expected JSON, but got {exc}") from None
    if record.get("version") != rr.RECORD_VERSION:
        raise ReplayError(f"{rec_p}: expected replay record version {rr.RECORD_VERSION}, but "
                          f"got {record.get('version')!r}")
    if not record.get("replayable", True):
        raise ReplayError(f"{run}: expected a run of the built-in plant, but got: "
                          f"{record.get('why_not')}")
    meta_p = _need(run, "meta.json")
    meta = json.loads(meta_p.read_text())
    notes = []
    state = (meta.get("recording") or {}).get("state")
    if state != "stopped":
        notes.append(f"the recording's state is {state!r}, not 'stopped': the run ended "
                     f"without a clean stop; the cycles recorded up to the last flush are "
                     f"replayed")
    files = (meta.get("recording") or {}).get("files") or {}
    for name in (TIMING_FILE, rr.CYCLES_FILE, rr.FRAMES_FILE, rr.TRACE_BIN_FILE):
        f = files.get(name) or {}
        if f.get("missing"):
            raise ReplayError(f"{run / name}: expected every row recorded, but the recording "
                              f"lost {f['missing']} (meta.json recording.files); a run with "
                              f"lost rows cannot be replayed exactly")
    for key in ("config", "mapping", "dbc"):
        if key not in record.get("files", {}):
            raise ReplayError(f"{rec_p}: expected files.{key}, but it is missing")
        f = record["files"][key]
        p = _need(run, f"{rr.REPLAY_DIR}/{f['file']}")
        if f.get("sha256") and rr.sha256_file(p) != f["sha256"]:
            notes.append(f"{rr.REPLAY_DIR}/{f['file']} changed since the run (SHA-256 "
                         f"{rr.sha256_file(p)[:12]}, recorded {f['sha256'][:12]})")
    init_p = _need(run, rr.INITIAL_FILE)
    with np.load(init_p) as z:
        initial = {k: z[k] for k in z.files}

    try:
        _, timing = read_timing(_need(run, TIMING_FILE))
        _, cyc = rr.read_binary(_need(run, rr.CYCLES_FILE), rr.FORMATS[rr.CYCLES_FILE],
                                "<f8", len(rr.CYCLE_COLUMNS))
        _, frames = rr.read_binary(_need(run, rr.FRAMES_FILE), rr.FORMATS[rr.FRAMES_FILE],
                                   rr.FRAME_DTYPE)
        thead, trace = rr.read_binary(_need(run, rr.TRACE_BIN_FILE),
                                      rr.FORMATS[rr.TRACE_BIN_FILE], "<f8")
    except ValueError as exc:
        raise ReplayError(str(exc)) from None
    cols = list(thead.get("columns") or record.get("trace_columns") or [])
    trace = trace[: (trace.shape[0] // max(1, len(cols))) * len(cols)].reshape(-1, len(cols))
    if cyc.shape[0] == 0 or cyc[0, 0] != -1.0:
        raise ReplayError(f"{run / rr.CYCLES_FILE}: expected a first row (cycle -1, t0), but "
                          f"got {cyc[:1].tolist()}")
    t0 = float(cyc[0, 1])
    cyc = cyc[1:]
    n = min(cyc.shape[0], timing.shape[0])
    if cyc.shape[0] != timing.shape[0]:
        notes.append(f"{rr.CYCLES_FILE} has {cyc.shape[0]} cycles, {TIMING_FILE} "
                     f"{timing.shape[0]}: the first {n} are replayed")
    cyc, timing = cyc[:n], timing[:n]
    bad = np.nonzero(cyc[:, 0] != timing[:, 0])[0]
    if bad.size:
        i = int(bad[0])
        raise ReplayError(f"{run / rr.CYCLES_FILE}: expected the cycles of {TIMING_FILE}, but "
                          f"row {i} is cycle {int(cyc[i, 0])} there and {int(timing[i, 0])} "
                          f"in {TIMING_FILE}")
    k = timing[:, 0].astype(np.int64)
    # the wait's findings are in the row of the cycle before (docs/hil-loop.md, timing.bin)
    skipped = np.zeros(n, dtype=np.int64)
    overran = np.zeros(n, dtype=np.int64)
    skipped[1:] = timing[:-1, 7].astype(np.int64)
    overran[1:] = timing[:-1, 6].astype(np.int64)
    nrx = timing[:, 4].astype(np.int64)
    rx = frames[frames["kind"] == rr.KIND_RX]
    failed = frames[frames["kind"] == rr.KIND_TX_FAILED]
    if rx.shape[0] and np.any(np.diff(rx["cycle"]) < 0):
        rx = rx[np.argsort(rx["cycle"], kind="stable")]
    start = np.searchsorted(rx["cycle"], k, side="left").astype(np.int64)
    end = np.searchsorted(rx["cycle"], k, side="right").astype(np.int64)
    got = end - start
    bad = np.nonzero(got != nrx)[0]
    if bad.size:
        i = int(bad[0])
        raise ReplayError(f"{run / rr.FRAMES_FILE}: expected {int(nrx[i])} frames consumed in "
                          f"cycle {int(k[i])} ({TIMING_FILE} column rx), but got {int(got[i])}")
    return ReplayRecord(path=run, record=record, meta=meta, t0=t0, k=k, now=cyc[:, 1].copy(),
                        late=timing[:, 2].copy(), skipped=skipped, overran=overran, nrx=nrx,
                        fr_start=start, frames=rx, failed=failed, trace=trace,
                        trace_columns=cols, initial=initial, notes=notes)
