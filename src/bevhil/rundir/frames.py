"""CAN frames as columns: :class:`FrameChunk`, and the readers that produce them from any
CAN log of a run (python-can's formats, MF4, and the spool of an unfinished MF4).

Reading a run's CAN log once, in chunks of columns, is what ``bevhil report`` does: the
period analysis, the command-to-response latency and the figure all take the same chunks.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from bevhil.rundir import records as rc

__all__ = ["FrameChunk", "SpoolContent", "parse_records", "iter_frame_chunks",
           "chunks_from_logreader", "chunks_from_spool", "CHUNK"]

CHUNK = 1 << 16


@dataclass
class FrameChunk:
    """``n`` frames in log order. ``ts`` wall-clock seconds as the log stores them;
    ``flags`` the record flags (:data:`bevhil.rundir.records.F_EXTENDED` ...); ``length``
    the data length (a remote frame's DLC); ``channel`` an index into ``channels`` (-1:
    none); ``data`` ``n x 64`` bytes (zero beyond ``length``)."""

    ts: np.ndarray
    ids: np.ndarray
    flags: np.ndarray
    length: np.ndarray
    channel: np.ndarray
    data: np.ndarray
    channels: list = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.ts.shape[0])

    def flag(self, bit: int) -> np.ndarray:
        set_: np.ndarray = (self.flags & bit) != 0
        return set_

    @property
    def extended(self) -> np.ndarray:
        return self.flag(rc.F_EXTENDED)

    @property
    def rx(self) -> np.ndarray:
        return self.flag(rc.F_RX)

    @property
    def error(self) -> np.ndarray:
        return self.flag(rc.F_ERROR)

    @property
    def remote(self) -> np.ndarray:
        return self.flag(rc.F_REMOTE)

    def select(self, mask: np.ndarray) -> FrameChunk:
        return FrameChunk(self.ts[mask], self.ids[mask], self.flags[mask], self.length[mask],
                          self.channel[mask], self.data[mask], self.channels)

    def messages(self) -> Iterator:
        """The frames as :class:`can.Message` (slow; for tests and small logs)."""

        for i in range(len(self)):
            f = int(self.flags[i])
            n = int(self.length[i])
            remote = bool(f & rc.F_REMOTE)
            ch = int(self.channel[i])
            yield can.Message(
                timestamp=float(self.ts[i]), arbitration_id=int(self.ids[i]),
                is_extended_id=bool(f & rc.F_EXTENDED), is_remote_frame=remote,
                is_error_frame=bool(f & rc.F_ERROR), is_fd=bool(f & rc.F_FD),
                bitrate_switch=bool(f & rc.F_BRS), error_state_indicator=bool(f & rc.F_ESI),
                is_rx=bool(f & rc.F_RX), dlc=n if remote else None,
                data=None if remote else self.data[i, :n].tobytes(),
                channel=self.channels[ch] if 0 <= ch < len(self.channels) else None,
                check=False)

    @staticmethod
    def empty() -> FrameChunk:
        return FrameChunk(np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.uint8),
                          np.zeros(0, np.uint8), np.zeros(0, np.int16),
                          np.zeros((0, 64), np.uint8))


# ---- the record stream (the writer's input, an MF4 run's spool) ----
@dataclass
class SpoolContent:
    """What :func:`parse_records` found: frames, channel names by index, trace rows, the
    clock record, and the bytes consumed (a trailing partial record is left)."""

    frames: FrameChunk
    channels: dict[int, str]
    trace: list[np.ndarray]
    clock: tuple[float, float] | None
    consumed: int


def parse_records(buf: bytes | bytearray | memoryview, channels: dict[int, str] | None = None) -> SpoolContent:
    """Parse whole records of ``buf`` (bytes-like): FRAME, CHANNEL, trace ROWS, CLOCK."""
    mv = memoryview(buf)
    size = len(mv)
    hs = rc.HEAD.size
    unpack_head = rc.HEAD.unpack_from
    chans = dict(channels or {})
    frame_offs: list[int] = []
    frame_lens: list[int] = []
    trace: list[np.ndarray] = []
    clock = None
    o = 0
    while size - o >= hs:
        kind, n = unpack_head(mv, o)
        if size - o - hs < n:
            break
        b = o + hs
        if kind == rc.FRAME:
            frame_offs.append(b)
            frame_lens.append(n)
        elif kind == rc.CHANNEL:
            chans[mv[b]] = bytes(mv[b + 1:b + n]).decode("utf-8", "replace")
        elif kind == rc.ROWS:
            table, rows, cols = rc.ROWS_HEAD.unpack_from(mv, b)
            if table == rc.T_TRACE and rows:
                arr = np.frombuffer(mv[b + rc.ROWS_HEAD.size:b + rc.ROWS_HEAD.size
                                       + 8 * rows * cols], dtype="<f8").reshape(rows, cols)
                trace.append(arr.copy())
        elif kind == rc.CLOCK:
            clock = rc.CLOCK_BODY.unpack_from(mv, b)
        o = b + n
    raw = np.frombuffer(mv[:o], dtype=np.uint8) if o else np.zeros(0, np.uint8)
    offs = np.asarray(frame_offs, dtype=np.int64)
    lens = np.asarray(frame_lens, dtype=np.int64)
    m = offs.shape[0]

    def take(start: int, width: int) -> np.ndarray:
        return raw[offs[:, None] + (start + np.arange(width))] if m else \
            np.zeros((0, width), np.uint8)

    ts = take(0, 8).copy().view("<f8").reshape(m)
    ids = take(8, 4).copy().view("<u4").reshape(m).astype(np.int64)
    flags = take(12, 1).reshape(m).copy()
    chan = take(13, 1).reshape(m).astype(np.int16)
    length = take(14, 1).reshape(m).copy()
    data = np.zeros((m, 64), np.uint8)
    if m:
        avail = np.clip(lens - rc.FRAME_HEAD.size, 0, 64)
        width = int(avail.max())
        if width:
            idx = offs[:, None] + rc.FRAME_HEAD.size + np.arange(width)
            idx = np.minimum(idx, raw.shape[0] - 1)
            part = raw[idx]
            part[np.arange(width)[None, :] >= avail[:, None]] = 0
            data[:, :width] = part
    chan[chan == 255] = -1
    names = [chans.get(i, "") for i in range(max(chans) + 1)] if chans else []
    return SpoolContent(FrameChunk(ts, ids, flags, length, chan, data, names), chans, trace,
                        clock, o)


def chunks_from_spool(path: str | os.PathLike, block: int = 1 << 24,
                      trace_out: list | None = None) -> Iterator[FrameChunk]:
    """The frames of a spool file (an unfinished MF4), ``trace_out`` collects trace rows."""
    chans: dict[int, str] = {}
    carry = b""
    with open(path, "rb") as fh:
        while True:
            data = fh.read(block)
            if not data and not carry:
                break
            buf = carry + data
            sc = parse_records(buf, chans)
            chans = sc.channels
            if trace_out is not None:
                trace_out.extend(sc.trace)
            carry = buf[sc.consumed:]
            if len(sc.frames):
                yield sc.frames
            if not data:
                break  # a trailing partial record (killed mid-write) is left


# ---- python-can's formats ----
def chunks_from_logreader(path: str | os.PathLike, chunk: int = CHUNK,
                          errors: list | None = None) -> Iterator[FrameChunk]:
    """Frames of any log :class:`can.LogReader` reads. A log that breaks off (a writer
    killed mid-write) ends the iteration; the reason is appended to ``errors``."""

    channels: list = []
    chan_ix: dict = {}
    ts = np.zeros(chunk)
    ids = np.zeros(chunk, np.int64)
    flags = np.zeros(chunk, np.uint8)
    length = np.zeros(chunk, np.uint8)
    chan = np.zeros(chunk, np.int16)
    data = np.zeros((chunk, 64), np.uint8)
    n = 0

    def out(k):
        return FrameChunk(ts[:k].copy(), ids[:k].copy(), flags[:k].copy(), length[:k].copy(),
                          chan[:k].copy(), data[:k].copy(), list(channels))

    reader = can.LogReader(str(path))
    try:
        it = iter(reader)
        while True:
            try:
                msg = next(it)
            except StopIteration:
                break
            except Exception as exc:  # a truncated container, a cut line
                if errors is not None:
                    errors.append(f"{type(exc).__name__}: {exc}")
                break
            f = ((rc.F_EXTENDED if msg.is_extended_id else 0)
                 | (rc.F_REMOTE if msg.is_remote_frame else 0)
                 | (rc.F_ERROR if msg.is_error_frame else 0) | (rc.F_FD if msg.is_fd else 0)
                 | (rc.F_BRS if msg.bitrate_switch else 0)
                 | (rc.F_ESI if msg.error_state_indicator else 0)
                 | (rc.F_RX if msg.is_rx else 0))
            ts[n] = msg.timestamp
            ids[n] = msg.arbitration_id
            flags[n] = f
            d = msg.data
            ln = len(d) if d is not None else 0
            length[n] = msg.dlc if msg.is_remote_frame else min(ln, 64)
            data[n, :] = 0
            if ln and not msg.is_remote_frame:
                data[n, :min(ln, 64)] = np.frombuffer(bytes(d[:64]), np.uint8)
            ch = msg.channel
            ci = chan_ix.get(ch)
            if ci is None:
                ci = -1 if ch is None else len(channels)
                if ch is not None:
                    channels.append(ch)
                chan_ix[ch] = ci
            chan[n] = ci
            n += 1
            if n == chunk:
                yield out(n)
                n = 0
    finally:
        try:
            reader.stop()
        except Exception:  # pragma: no cover - closing a broken reader
            pass
    if n:
        yield out(n)


def iter_frame_chunks(path: str | os.PathLike, chunk: int = CHUNK,
                      errors: list | None = None) -> Iterator[FrameChunk]:
    """Frames of a CAN log by its suffix: ``.mf4`` through asammdf, ``.part`` (the spool of
    an unfinished MF4) directly, every other format through python-can."""
    path = Path(path)
    if path.name.endswith(".mf4.part"):
        yield from chunks_from_spool(path)
    elif path.suffix.lower() == ".mf4":
        from bevhil.rundir.mf4 import chunks_from_mf4  # noqa: PLC0415 (MDF4 only: can.io.mf4 loads asammdf (the optional mf4 extra))

        yield from chunks_from_mf4(path, chunk)
    else:
        yield from chunks_from_logreader(path, chunk, errors)
