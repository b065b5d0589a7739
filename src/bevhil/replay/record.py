"""The replay record: what a run folder keeps so the run can be re-simulated bit for bit.

A bench run is deterministic given, per executed cycle, the wake time ``now`` (s, the
monitor's clock), the deadline index ``k``, the deadlines skipped before it, the
lateness, the overrun flag, the frames the node consumed in it, and the sends that
failed (a failed PlantStatus hands its latched flags to the next one). ``timing.bin``
already has ``k``, ``late_s``, ``overrun``, ``skipped`` and ``rx`` per cycle; the replay
record adds, under ``RUN_DIR/replay/``:

``record.json``  written at start: bevhil's version, the loop settings the node was
                 built with (rate, overrun policy, catch-up bound, status window, receive
                 limit, trace decimation), SHA-256 of every copied file
``config.toml``  the effective configuration (every key, after the command line's
                 overrides), ``config.source.toml`` a copy of the file it came from
``mapping.toml`` the mapping file (when the run used one), and the DBC as ``dbc/NAME``
``initial.npz``  the node's and the plant's arrays right before the first cycle, the
                 road (terrain table) and the node tables
``cycles.bin``   one row per executed cycle, float64 ``cycle``, ``now_s`` (the first
                 row, ``cycle = -1``, holds the first deadline t0 the monitor was armed at)
``frames.bin``   one 80-byte row per frame the node consumed (``kind`` 0) or whose send
                 failed (``kind`` 1): :data:`FRAME_DTYPE`
``trace.bin``    the trace rows as float64 (``trace.csv`` holds them as ``%.10g`` text)

The binary files have the ``timing.bin`` header (256 bytes of JSON) with their own
``format``; a trailing partial row (a killed process) is ignored.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only
    from numpy.typing import DTypeLike

__all__ = ["REPLAY_DIR", "CYCLES_FILE", "FRAMES_FILE", "TRACE_BIN_FILE", "RECORD_FILE",
           "INITIAL_FILE", "CYCLE_COLUMNS", "FRAME_DTYPE", "FRAME_WORDS", "KIND_RX",
           "KIND_TX_FAILED", "binary_header", "read_binary", "sha256_file", "RECORD_VERSION"]

REPLAY_DIR = "replay"
CYCLES_FILE = f"{REPLAY_DIR}/cycles.bin"
FRAMES_FILE = f"{REPLAY_DIR}/frames.bin"
TRACE_BIN_FILE = f"{REPLAY_DIR}/trace.bin"
RECORD_FILE = f"{REPLAY_DIR}/record.json"
INITIAL_FILE = f"{REPLAY_DIR}/initial.npz"
RECORD_VERSION = 1

CYCLE_COLUMNS = ("cycle", "now_s")
#: one frame row: the cycle it was consumed (or failed to send) in, its id, kind, bus
#: index (the mapping's order), flags (``bevhil.node.tables.FL_*``), length, data
FRAME_DTYPE = np.dtype([("cycle", "<i8"), ("id", "<u4"), ("kind", "u1"), ("bus", "u1"),
                        ("flags", "u1"), ("len", "u1"), ("data", "u1", (64,))])
FRAME_WORDS = FRAME_DTYPE.itemsize // 8  # 10 float64 words: rows travel as ROWS records
#: the ROWS tables of the writer's records (bevhil.rundir.records)
T_CYCLES_TABLE = 2
T_FRAMES_TABLE = 3
KIND_RX = 0
KIND_TX_FAILED = 1
HEADER_SIZE = 256

FORMATS = {CYCLES_FILE: "bevhil-replay-cycles", FRAMES_FILE: "bevhil-replay-frames",
           TRACE_BIN_FILE: "bevhil-trace"}


def binary_header(fmt: str, columns: Iterable[str], extra: dict | None = None) -> bytes:
    """The 256-byte header of a replay binary file (``timing.bin``'s layout)."""
    head = {"format": fmt, "version": RECORD_VERSION, "dtype": "<f8" if fmt != FORMATS[FRAMES_FILE]
            else "frame80", "columns": list(columns), "header_size": HEADER_SIZE}
    head.update(extra or {})
    raw = json.dumps(head, separators=(",", ":")).encode("ascii")
    if len(raw) > HEADER_SIZE - 1:
        raw = json.dumps({k: head[k] for k in ("format", "version", "dtype", "header_size")},
                         separators=(",", ":")).encode("ascii")
    return raw.ljust(HEADER_SIZE - 1, b" ") + b"\n"


def read_binary(path: str | os.PathLike, fmt: str, dtype: DTypeLike, width: int = 0) -> tuple[dict, np.ndarray]:
    """``(header, rows)`` of a replay binary file: *dtype* rows (float64 with *width*
    columns, or :data:`FRAME_DTYPE`); a trailing partial row is left out."""
    p = Path(path)
    with open(p, "rb") as fh:
        head = fh.read(HEADER_SIZE)
        body = fh.read()
    if len(head) < HEADER_SIZE:
        raise ValueError(f"{p}: expected a {HEADER_SIZE}-byte header, but got {len(head)} bytes")
    meta = json.loads(head.decode("ascii"))
    if meta.get("format") != fmt:
        raise ValueError(f"{p}: expected format {fmt!r}, but got {meta.get('format')!r}")
    dt = np.dtype(dtype)
    unit = dt.itemsize * (width or 1)
    n = len(body) // unit
    arr = np.frombuffer(body[:n * unit], dtype=dt)
    if width:
        arr = arr.reshape(n, width)
    return meta, arr


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 16), b""):
            h.update(chunk)
    return h.hexdigest()
