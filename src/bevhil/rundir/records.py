"""The byte records the loop's process sends to the writer process (and an MF4 run spools).

A record is a 5-byte header ``<BI`` (kind, payload length) and its payload:

``FRAME``    ``<dIBBB`` timestamp (s, wall clock), arbitration id, flags (``F_*``), channel
             index, data length (the DLC for a remote frame); then the data bytes
``CHANNEL``  ``<B`` index, then the channel name (UTF-8): names later frames refer to
``ROWS``     ``<BII`` table (``T_TRACE``, ``T_TIMING``, the replay record's ``T_CYCLES``
             and ``T_FRAMES``), rows, columns; then the rows as little-endian float64
             (``T_FRAMES`` rows are 80-byte frame rows, bevhil.replay.record)
``FLUSH``    flush every file now
``STOP``     close everything and exit (end of file does the same: the loop's process
             died, and every record already sent is still written)
``EVENT``    one event as UTF-8 JSON (``t``, ``level``, ``source``, ``message``)
``CLOCK``    ``<dd`` wall-clock time (s) of the loop's first deadline, and that deadline on
             the loop's own clock
"""

from __future__ import annotations

import json
import struct
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: the record format itself needs no numpy
    import can
    import numpy as np

HEAD = struct.Struct("<BI")
FRAME = 1
CHANNEL = 2
ROWS = 3
FLUSH = 4
STOP = 5
EVENT = 6
CLOCK = 7

FRAME_HEAD = struct.Struct("<dIBBB")
ROWS_HEAD = struct.Struct("<BII")
CLOCK_BODY = struct.Struct("<dd")
T_TRACE = 0
T_TIMING = 1
T_CYCLES = 2
T_FRAMES = 3

F_EXTENDED = 1
F_REMOTE = 2
F_ERROR = 4
F_FD = 8
F_BRS = 16
F_ESI = 32
F_RX = 64


def pack_frame(msg: can.Message, channel_index: int) -> bytes:
    """One ``FRAME`` record for a :class:`can.Message`."""
    flags = ((F_EXTENDED if msg.is_extended_id else 0) | (F_REMOTE if msg.is_remote_frame else 0)
             | (F_ERROR if msg.is_error_frame else 0) | (F_FD if msg.is_fd else 0)
             | (F_BRS if msg.bitrate_switch else 0)
             | (F_ESI if msg.error_state_indicator else 0) | (F_RX if msg.is_rx else 0))
    data = bytes(msg.data) if msg.data is not None else b""
    if msg.is_remote_frame:
        n = msg.dlc
        data = b""
    else:
        n = len(data)
    body = FRAME_HEAD.pack(msg.timestamp, msg.arbitration_id, flags, channel_index, n) + data
    return HEAD.pack(FRAME, len(body)) + body


def pack_channel(index: int, name: str) -> bytes:
    body = bytes([index]) + name.encode("utf-8")
    return HEAD.pack(CHANNEL, len(body)) + body


def rows_head(table: int, rows: int, cols: int) -> bytes:
    """Header and ``ROWS`` payload header for ``rows`` x ``cols`` float64 values."""
    return HEAD.pack(ROWS, ROWS_HEAD.size + 8 * rows * cols) + ROWS_HEAD.pack(table, rows, cols)


def pack_rows(table: int, arr: np.ndarray) -> bytes:
    """A ``ROWS`` record for a (rows x cols) float64 array."""
    rows, cols = arr.shape
    return rows_head(table, rows, cols) + arr.astype("<f8", copy=False).tobytes()


def pack_simple(kind: int) -> bytes:
    return HEAD.pack(kind, 0)


def pack_event(event: dict) -> bytes:
    body = json.dumps(event, separators=(",", ":"), default=str).encode("utf-8")
    return HEAD.pack(EVENT, len(body)) + body


def pack_clock(wall_s: float, loop_s: float) -> bytes:
    return HEAD.pack(CLOCK, CLOCK_BODY.size) + CLOCK_BODY.pack(wall_s, loop_s)
