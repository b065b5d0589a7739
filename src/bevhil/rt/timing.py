"""Per-cycle timing in preallocated chunks, and the ``timing.bin`` file format.

The loop writes one row per executed cycle into the current chunk of a :class:`RowBuffer`
(a ``(rows, ncols)`` float64 array taken from a pool allocated at start-up): element
stores only, no list growth, no array allocation in the hot path. A full chunk (or a
partial one at each flush interval) is handed to the recorder, which copies it for its
writer process and gives the array back to the pool. If the pool is empty (a consumer
fell behind) the rows are dropped and counted in :attr:`RowBuffer.dropped_rows`; the loop never
waits for the disk.

``timing.bin`` (little-endian):

* bytes 0..255: an ASCII JSON header padded with spaces to 255 bytes, then ``\\n``:
  ``{"format": "bevhil-timing", "version": 1, "dtype": "<f8", "columns": [...],
  "period_s": P, "t0_note": ...}``;
* then rows of ``len(columns)`` float64 values, one row per executed cycle, in order.

A file cut short (SIGKILL) ends at the last flush; a trailing partial row is ignored by
:func:`read_timing`. Columns (:data:`TIMING_COLUMNS`):

``cycle``      deadline index k (cycle k's deadline is ``k * period_s`` after the first)
``due_s``      the deadline, s since the first deadline
``late_s``     wake lateness: wake time - deadline, s (>= 0)
``compute_s``  from wake to the end of the cycle's work (rx, plant step, tx, record), s
``rx``         frames drained from the bus in the cycle
``tx``         frames sent in the cycle
``overrun``    1 if, when the loop came back to wait, the next deadline had passed
``skipped``    deadlines dropped right after this cycle (policy "skip"; else 0)
``state``      PlantState during the cycle (0 Init .. 4 Fault)
"""

from __future__ import annotations

import json
import os
from collections import deque
from collections.abc import Callable, Iterable

import numpy as np

__all__ = ["TIMING_COLUMNS", "TC", "HEADER_SIZE", "RowBuffer", "timing_header", "read_timing",
           "TM_CYCLE", "TM_DUE", "TM_LATE", "TM_COMPUTE", "TM_RX", "TM_TX", "TM_OVERRUN",
           "TM_SKIPPED", "TM_STATE"]

TIMING_COLUMNS = ("cycle", "due_s", "late_s", "compute_s", "rx", "tx", "overrun", "skipped",
                  "state")
TC = {name: i for i, name in enumerate(TIMING_COLUMNS)}
#: the columns by name, for code that fills rows (the compiled raw path too)
TM_CYCLE, TM_DUE, TM_LATE, TM_COMPUTE, TM_RX, TM_TX, TM_OVERRUN, TM_SKIPPED, TM_STATE = range(9)
HEADER_SIZE = 256
FORMAT = "bevhil-timing"
VERSION = 1


class RowBuffer:
    """Fixed-capacity float64 row chunks from a preallocated pool.

    The loop fills ``cur[n, col]`` and calls :meth:`commit`; :meth:`hand_over` passes
    ``(self, array, rows)`` to ``submit`` (a non-blocking callable) and continues in a fresh
    chunk. The consumer returns the array with :meth:`give_back` (thread-safe).
    """

    __slots__ = ("ncols", "rows", "pool", "cur", "n", "submit", "dropped_rows", "rows_total")

    def __init__(self, ncols: int, rows_per_chunk: int, n_chunks: int,
                 submit: Callable[[tuple], bool]):
        if rows_per_chunk < 1 or n_chunks < 2:
            raise ValueError(f"RowBuffer: expected rows_per_chunk >= 1 and n_chunks >= 2, "
                             f"but got {rows_per_chunk} and {n_chunks}")
        self.ncols = ncols
        self.rows = rows_per_chunk
        self.pool: deque[np.ndarray] = deque(np.zeros((rows_per_chunk, ncols))
                                             for _ in range(n_chunks))
        self.cur = self.pool.popleft()
        self.n = 0
        self.submit = submit
        self.dropped_rows = 0
        self.rows_total = 0

    def commit(self) -> None:
        """The row ``cur[n]`` is complete."""
        self.n += 1
        self.rows_total += 1
        if self.n == self.rows:
            self.hand_over()

    def extend(self, rows: np.ndarray) -> None:
        """Append the rows of a 2-D array (its first ``ncols`` columns)."""
        i, total = 0, rows.shape[0]
        nc = self.ncols
        while i < total:
            take = min(self.rows - self.n, total - i)
            self.cur[self.n:self.n + take] = rows[i:i + take, :nc]
            self.n += take
            self.rows_total += take
            i += take
            if self.n == self.rows:
                self.hand_over()

    def hand_over(self) -> None:
        """Send the rows so far to the consumer (nothing if there are none)."""
        n = self.n
        if n == 0:
            return
        pool = self.pool
        if not pool:  # writer behind: keep the chunk, lose its rows
            self.dropped_rows += n
            self.n = 0
            return
        if self.submit((self, self.cur, n)):
            self.cur = pool.popleft()
        else:
            self.dropped_rows += n
        self.n = 0

    def give_back(self, arr: np.ndarray) -> None:
        self.pool.append(arr)


def timing_header(period_s: float, columns: Iterable[str] = TIMING_COLUMNS) -> bytes:
    """The 256-byte header of ``timing.bin``."""
    head = json.dumps({"format": FORMAT, "version": VERSION, "dtype": "<f8",
                       "columns": list(columns), "period_s": period_s,
                       "header_size": HEADER_SIZE}, separators=(",", ":"))
    raw = head.encode("ascii")
    if len(raw) > HEADER_SIZE - 1:
        raise ValueError("timing header too long")
    return raw.ljust(HEADER_SIZE - 1, b" ") + b"\n"


def read_timing(path: str | os.PathLike) -> tuple[dict, np.ndarray]:
    """``(header dict, rows x columns float64 array)`` of a ``timing.bin``."""
    with open(path, "rb") as fh:
        head = fh.read(HEADER_SIZE)
        if len(head) < HEADER_SIZE:
            raise ValueError(f"{os.fspath(path)}: expected a {HEADER_SIZE}-byte header, "
                             f"but got {len(head)} bytes")
        meta = json.loads(head.decode("ascii"))
        if meta.get("format") != FORMAT:
            raise ValueError(f"{os.fspath(path)}: expected format {FORMAT!r}, "
                             f"but got {meta.get('format')!r}")
        body = fh.read()
    ncols = len(meta["columns"])
    nrows = len(body) // (8 * ncols)
    data = np.frombuffer(body[: nrows * 8 * ncols], dtype="<f8").reshape(nrows, ncols)
    return meta, data
