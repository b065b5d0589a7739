"""ASAM MDF4 (``.mf4``) CAN logs, written and read with asammdf.

Layout of a bevhil MF4 (MDF 4.10), the bus-logging form python-can's ``MF4Writer`` writes
and CANape, asammdf (``extract_bus_logging`` with a DBC) and python-can's ``MF4Reader`` read:
* group 0 ``CAN_DataFrame``, group 1 ``CAN_ErrorFrame``, group 2 ``CAN_RemoteFrame``: bus
  events (acquisition source: bus, CAN), one record per frame with the members
  ``BusChannel, ID, IDE, DLC, DataLength, DataBytes, Dir (0 Rx, 1 Tx), EDL, BRS, ESI``;
  time = seconds since the header's start time (the loop's first deadline, UTC);
* group 3 ``bevhil plant trace``: every trace column (bevhil.sim.trace.TRACE_COLUMNS) as a
  channel with its unit (``pack_voltage_v`` in V, ``vehicle_speed_m_s`` in m/s, ...); the
  group's time is the loop's start plus plant time (``t_s``, also a channel), so it lines up
  with the frames to within the deadlines the loop skipped (meta.json ``loop.skipped``).

The recorder's writer process spools frames and trace rows to ``<name>.mf4.part`` while the
run records (appending bytes costs it next to nothing) and writes the MF4 from the spool when
the run closes: to a temporary file, fsync, rename; then the spool is deleted. If the
writer is killed first, the spool stays: :func:`mf4_from_spool` (``bevhil report`` calls it)
turns it into the MF4 later.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
from can.io.mf4 import ERR_DTYPE, RTR_DTYPE, STD_DTYPE
from can.util import channel2int

from bevhil.rundir import records as rc
from bevhil.rundir.atomic import fsync_dir, tmp_name
from bevhil.rundir.frames import CHUNK, FrameChunk, chunks_from_spool
from bevhil.sim.trace import TRACE_COLUMNS

if TYPE_CHECKING:  # annotations only: asammdf is the optional mf4 extra, imported on use
    from asammdf import MDF, Signal
    from asammdf.blocks import mdf_v4

#: asammdf's compression of the data blocks (0: none, 1: deflate, 2: transposed deflate,
#: 3: zstd, 4: transposed zstd, 5: lz4)
Compression = Literal[0, 1, 2, 3, 4, 5]

__all__ = ["unit_of", "write_mf4", "mf4_from_spool", "chunks_from_mf4", "read_mf4_trace",
           "TRACE_GROUP"]

TRACE_GROUP = "bevhil plant trace"

_UNITS = (("_rad_s", "rad/s"), ("_m_s2", "m/s^2"), ("_m_s", "m/s"), ("_nm", "N*m"),
          ("_kg", "kg"), ("_rad", "rad"), ("_j", "J"), ("_w", "W"), ("_v", "V"), ("_a", "A"),
          ("_n", "N"), ("_m", "m"), ("_s", "s"), ("_pct", "%"))


def unit_of(column: str) -> str:
    """The unit a trace column's name ends in (``soc`` is a fraction: ``1``)."""
    if column == "soc":
        return "1"
    for suffix, unit in _UNITS:
        if column.endswith(suffix):
            return unit
    return ""


def _dtypes():
    return STD_DTYPE, ERR_DTYPE, RTR_DTYPE


def _len2dlc(n: np.ndarray) -> np.ndarray:
    table = np.array([min(i, 8) for i in range(9)] + [9] * 4 + [10] * 4 + [11] * 4
                     + [12] * 4 + [13] * 8 + [14] * 16 + [15] * 16, dtype=np.uint8)
    return table[np.minimum(n.astype(np.int64), 64)]


def _new_mdf(start: float) -> MDF:
    from asammdf import MDF, Signal  # noqa: PLC0415 (optional dependency: the mf4 extra)
    from asammdf.blocks.v4_blocks import SourceInformation  # noqa: PLC0415 (optional dependency: the mf4 extra)
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS  # noqa: PLC0415 (optional dependency: the mf4 extra)

    mdf = MDF(version="4.10")
    mdf.header.start_time = datetime.fromtimestamp(start, tz=UTC)
    src = SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)
    for name, dt in zip(("CAN_DataFrame", "CAN_ErrorFrame", "CAN_RemoteFrame"), _dtypes()):
        mdf.append(Signal(name=name, samples=np.array([], dtype=dt),
                          timestamps=np.array([], dtype="<f8"), source=src))
    return mdf


def _channel_numbers(names: list) -> np.ndarray:
    out = np.zeros(max(1, len(names) + 1), np.uint8)  # index -1 (none) -> the last: 0
    for i, name in enumerate(names):
        n = channel2int(name) if name is not None else None
        out[i] = n if n is not None and 0 <= n < 256 else 0
    return out


def _extend(mdf: MDF, fr: FrameChunk, start: float) -> None:
    std_dt, err_dt, rtr_dt = _dtypes()
    chan = _channel_numbers(fr.channels)[fr.channel.astype(np.int64)]
    rel = fr.ts - start
    err = fr.error
    rtr = fr.remote & ~err
    std = ~err & ~rtr
    for group, mask, dt, name in ((0, std, std_dt, "CAN_DataFrame"),
                                  (1, err, err_dt, "CAN_ErrorFrame"),
                                  (2, rtr, rtr_dt, "CAN_RemoteFrame")):
        if not mask.any():
            continue
        n = int(mask.sum())
        rec = np.zeros(n, dtype=dt)
        fl = fr.flags[mask]
        ln = fr.length[mask]
        fd = (fl & rc.F_FD) != 0
        rec[f"{name}.BusChannel"] = chan[mask]
        rec[f"{name}.ID"] = fr.ids[mask]
        rec[f"{name}.IDE"] = (fl & rc.F_EXTENDED) != 0
        rec[f"{name}.Dir"] = np.where((fl & rc.F_RX) != 0, 0, 1)
        rec[f"{name}.DLC"] = np.where(fd, _len2dlc(ln), ln)
        if group != 2:
            rec[f"{name}.DataLength"] = ln
            rec[f"{name}.DataBytes"] = fr.data[mask]
            rec[f"{name}.EDL"] = fd
            rec[f"{name}.BRS"] = (fl & rc.F_BRS) != 0
            rec[f"{name}.ESI"] = (fl & rc.F_ESI) != 0
        else:
            rec[f"{name}.DataLength"] = 0
        mdf.extend(group, [(np.ascontiguousarray(rel[mask]), None), (rec, None)])


def write_mf4(out: str | os.PathLike, frames: Iterable[FrameChunk],
              trace: np.ndarray | list | None = None, trace_columns: Iterable[str] = (),
              start: float | None = None, trace_t0: float | None = None,
              compression: Compression = 2) -> dict:
    """Write an MF4 at ``out`` (temporary file, fsync, rename): the frames as bus events,
    the trace rows (``rows x columns``, plant time first; or a list of such arrays, read
    once the frames are written) as a channel group. ``start``:
    the header's start time (wall clock, s; default the first frame's); ``trace_t0``: the
    wall time of plant time 0 (default ``start``). Returns ``{"frames": n, "trace_rows": m}``.
    """
    out = Path(out)
    chunks = iter(frames)
    first = next(chunks, None)
    if start is None:
        start = float(first.ts.min()) if first is not None and len(first) else (
            trace_t0 if trace_t0 is not None else 0.0)
    if first is not None and len(first):
        start = min(start, float(first.ts.min()))
    start = math.floor(start * 1e6) / 1e6  # the header keeps microseconds
    mdf = _new_mdf(start)
    n = 0
    try:
        for fr in ([first] if first is not None else []):
            _extend(mdf, fr, start)
            n += len(fr)
        for fr in chunks:
            _extend(mdf, fr, start)
            n += len(fr)
        rows = 0
        cols = list(trace_columns)
        if isinstance(trace, list):  # arrays filled while the frames were read
            trace = np.concatenate(trace) if trace else None
        if trace is not None and len(trace) and cols:
            from asammdf import Signal  # noqa: PLC0415 (optional dependency: the mf4 extra)

            t = np.ascontiguousarray(trace[:, 0]) + ((trace_t0 if trace_t0 is not None
                                                      else start) - start)
            sigs = [Signal(samples=np.ascontiguousarray(trace[:, i]), timestamps=t, name=c,
                           unit=unit_of(c), comment=f"bevhil trace column {c}")
                    for i, c in enumerate(cols[:trace.shape[1]])]
            mdf.append(sigs, acq_name=TRACE_GROUP, comment="bevhil plant trace (SI units)")
            rows = int(trace.shape[0])
        # (asammdf gives a name not ending in .mf4 that suffix: tmp_name keeps it last)
        tmp = Path(mdf.save(tmp_name(out), overwrite=True, compression=compression))
    finally:
        mdf.close()
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, out)
    fsync_dir(out.parent)
    return {"frames": n, "trace_rows": rows}


def mf4_from_spool(spool: str | os.PathLike, out: str | os.PathLike | None = None, *,
                   trace_columns: Iterable[str] | None = None, start: float | None = None,
                   compression: Compression = 2, remove: bool = True) -> dict:
    """Turn the spool of an MF4 run (``can.mf4.part``) into the MF4 (``can.mf4``)."""

    spool = Path(spool)
    out = Path(out) if out is not None else spool.with_name(spool.name[:-len(".part")])
    trace_rows: list = []  # filled as the frames stream through (bounded memory)
    frames = chunks_from_spool(spool, trace_out=trace_rows)
    clock = _spool_clock(spool)
    t0 = clock[0] if clock else None
    res = write_mf4(out, frames, trace_rows, trace_columns or TRACE_COLUMNS,
                    start=start if start is not None else t0, trace_t0=t0,
                    compression=compression)
    if remove:
        os.unlink(spool)
        fsync_dir(spool.parent)
    return res


def _spool_clock(spool: Path) -> tuple[Any, ...] | None:
    with open(spool, "rb") as fh:
        head = fh.read(4096)
    o = 0
    while len(head) - o >= rc.HEAD.size:
        kind, n = rc.HEAD.unpack_from(head, o)
        if kind == rc.CLOCK and len(head) >= o + rc.HEAD.size + n:
            return rc.CLOCK_BODY.unpack_from(head, o + rc.HEAD.size)
        o += rc.HEAD.size + n
    return None


# ---- reading ----
def _groups(mdf: MDF) -> dict[str, list[int]]:
    from asammdf.blocks.v4_constants import FLAG_CG_BUS_EVENT  # noqa: PLC0415 (optional dependency: the mf4 extra)

    found: dict[str, list[int]] = {}
    # a CAN log is MDF 4 (MDF 3 has no bus events, nor the flags read here)
    groups = cast("list[mdf_v4.Group]", mdf.groups)
    for i, g in enumerate(groups):
        if not g.channel_group.flags & FLAG_CG_BUS_EVENT or not g.channel_group.cycles_nr:
            continue
        names = {c.name for c in g.channels}
        for kind in ("CAN_DataFrame", "CAN_ErrorFrame", "CAN_RemoteFrame"):
            if kind in names:
                found.setdefault(kind, []).append(i)
    return found


def _to_chunk(kind: str, sig: Signal, start: float) -> FrameChunk:
    s = sig.samples
    n = s.shape[0]
    names = s.dtype.names

    def col(member, default=0):
        key = f"{kind}.{member}"
        return s[key] if key in names else np.full(n, default)

    flags = np.zeros(n, np.uint8)
    flags |= np.where(col("IDE") != 0, rc.F_EXTENDED, 0).astype(np.uint8)
    flags |= np.where(col("Dir") == 0, rc.F_RX, 0).astype(np.uint8)
    flags |= np.where(col("EDL") != 0, rc.F_FD, 0).astype(np.uint8)
    flags |= np.where(col("BRS") != 0, rc.F_BRS, 0).astype(np.uint8)
    flags |= np.where(col("ESI") != 0, rc.F_ESI, 0).astype(np.uint8)
    if kind == "CAN_ErrorFrame":
        flags |= rc.F_ERROR
    if kind == "CAN_RemoteFrame":
        flags |= rc.F_REMOTE
        length = col("DLC").astype(np.uint8)
    else:
        length = col("DataLength").astype(np.uint8)
    data = np.zeros((n, 64), np.uint8)
    key = f"{kind}.DataBytes"
    if key in names:
        raw = np.asarray(s[key]).reshape(n, -1)
        data[:, :min(64, raw.shape[1])] = raw[:, :64]
    bus = col("BusChannel").astype(np.int64)
    chans = sorted(set(bus.tolist()))
    ci = np.searchsorted(np.array(chans, dtype=np.int64), bus).astype(np.int16) if n else \
        np.zeros(0, np.int16)
    return FrameChunk(np.asarray(sig.timestamps, dtype=np.float64) + start,
                      (col("ID").astype(np.int64) & 0x1FFFFFFF), flags, length, ci, data,
                      list(chans))


def _concat(chunks: list[FrameChunk]) -> FrameChunk:
    chunks = [c for c in chunks if len(c)]
    if not chunks:
        return FrameChunk.empty()
    names: list = []
    fixed = []
    for c in chunks:
        remap = []
        for name in c.channels:
            if name not in names:
                names.append(name)
            remap.append(names.index(name))
        table = np.array(remap + [-1], dtype=np.int16)
        fixed.append(table[c.channel.astype(np.int64)])
    return FrameChunk(np.concatenate([c.ts for c in chunks]),
                      np.concatenate([c.ids for c in chunks]),
                      np.concatenate([c.flags for c in chunks]),
                      np.concatenate([c.length for c in chunks]), np.concatenate(fixed),
                      np.concatenate([c.data for c in chunks]), names)


def chunks_from_mf4(path: str | os.PathLike, chunk: int = CHUNK) -> Iterator[FrameChunk]:
    """The CAN frames of an MF4 bus log in time order (data frames read ``chunk`` at a
    time; error and remote frames, rare, read whole and merged in)."""
    from asammdf import MDF  # noqa: PLC0415 (optional dependency: the mf4 extra)

    mdf = MDF(str(path))
    try:
        start = mdf.header.start_time.timestamp()
        groups = _groups(mdf)
        other = [_to_chunk(k, mdf.get(k, g, raw=True), start)
                 for k in ("CAN_ErrorFrame", "CAN_RemoteFrame") for g in groups.get(k, [])]
        rest = _concat(other)
        if len(rest):
            rest = rest.select(np.argsort(rest.ts, kind="stable"))
        j = 0
        for g in groups.get("CAN_DataFrame", []):
            total = mdf.groups[g].channel_group.cycles_nr
            off = 0
            while off < total:
                sig = mdf.get("CAN_DataFrame", g, record_offset=off, record_count=chunk,
                              raw=True)
                off += chunk
                fr = _to_chunk("CAN_DataFrame", sig, start)
                if not len(fr):
                    break
                upto = int(np.searchsorted(rest.ts, fr.ts.max(), side="right")) if len(rest) \
                    else 0
                if upto > j:
                    fr = _concat([fr, rest.select(np.arange(j, upto))])
                    j = upto
                yield fr.select(np.argsort(fr.ts, kind="stable"))
        if j < len(rest):
            yield rest.select(np.arange(j, len(rest)))
    finally:
        mdf.close()


def read_mf4_trace(path: str | os.PathLike) -> dict[str, np.ndarray] | None:
    """The trace group of a bevhil MF4 as columns (None if it has none)."""
    from asammdf import MDF  # noqa: PLC0415 (optional dependency: the mf4 extra)

    mdf = MDF(str(path))
    try:
        # MDF 3 or MDF 4 groups (a union of two lists, which mypy joins to object)
        groups: Sequence[Any] = mdf.groups
        for i, g in enumerate(groups):
            if g.channel_group.acq_name == TRACE_GROUP:
                out = {}
                for c in g.channels[1:]:
                    out[c.name] = np.asarray(mdf.get(c.name, i).samples, dtype=np.float64)
                return out
        return None
    finally:
        mdf.close()
