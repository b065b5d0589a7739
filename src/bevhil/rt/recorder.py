"""One run directory: CAN log, plant trace, per-cycle timing and meta.json.

Layout of ``RUN_DIR``::

    can.blf       every received and sent frame (name from recording.can_log; the suffix
                  picks python-can's writer: .asc, .blf, .log, .csv, .trc, ...)
    trace.csv     plant trace at recording.trace_rate_hz, columns bevhil.sim.trace.TRACE_COLUMNS
    timing.bin    one row per executed loop cycle (format in bevhil.rt.timing)
    meta.json     config, bus settings, machine facts, scheduling obtained; counters at stop

Threading. The loop thread only appends to a bounded deque (:meth:`Recorder.frame`) and
fills preallocated row chunks (:attr:`Recorder.trace`, :attr:`Recorder.timing`); a writer
thread (started before the loop raises its priority, so it runs with normal scheduling)
drains the deque, writes, and flushes every file at least every
``recording.flush_interval_s``, so a SIGKILL leaves every file readable up to the last
flush (a BLF file then has a provisional header; python-can's reader still reads it). If
the queue is full the frame is dropped and counted (``dropped_frames`` in meta.json): disk
I/O never blocks the loop. :meth:`Recorder.stop` drains everything, closes the files and
writes the final meta.json.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections import deque
from pathlib import Path

import can

from bevhil.rt.timing import TIMING_COLUMNS, RowBuffer, timing_header
from bevhil.sim.trace import NCOL, TRACE_COLUMNS

log = logging.getLogger(__name__)

__all__ = ["Recorder", "TRACE_FILE", "TIMING_FILE", "META_FILE"]

TRACE_FILE = "trace.csv"
TIMING_FILE = "timing.bin"
META_FILE = "meta.json"

_FLUSH = object()
_STOP = object()


class Recorder:
    """Writes one run directory from a writer thread fed by a bounded queue."""

    def __init__(self, run_dir: str | os.PathLike, *, can_log: str = "can.blf",
                 period_s: float = 0.001, flush_interval_s: float = 0.5,
                 queue_size: int = 100_000, timing_chunk: int = 1000,
                 trace_chunk: int = 100, n_chunks: int = 16):
        self.dir = Path(run_dir)
        self.can_log_name = can_log
        if Path(can_log).name != can_log or not Path(can_log).suffix:
            raise ValueError(f"recording.can_log: expected a file name with a suffix, "
                             f"but got {can_log!r}")
        self.period_s = period_s
        self.flush_interval_s = float(flush_interval_s)
        self.queue_size = int(queue_size)
        self._q: deque = deque()
        self.dropped_frames = 0
        self.frames_logged = 0
        self.trace = RowBuffer(NCOL, trace_chunk, n_chunks, self._submit)
        self.timing = RowBuffer(len(TIMING_COLUMNS), timing_chunk, n_chunks, self._submit)
        self._next_flush = math.inf
        self._thread: threading.Thread | None = None
        self._wake = threading.Event()
        self.error: BaseException | None = None
        self.meta: dict = {}
        self._started = False
        self._channels: dict = {}

    # ---- paths ----
    @property
    def can_log_path(self) -> Path:
        return self.dir / self.can_log_name

    @property
    def trace_path(self) -> Path:
        return self.dir / TRACE_FILE

    @property
    def timing_path(self) -> Path:
        return self.dir / TIMING_FILE

    @property
    def meta_path(self) -> Path:
        return self.dir / META_FILE

    # ---- lifecycle ----
    def start(self, meta: dict | None = None) -> None:
        """Create the directory and files, write meta.json, start the writer thread."""
        self.dir.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta or {})
        self.write_meta()
        self._logger = can.Logger(str(self.can_log_path))
        self._trace_fh = open(self.trace_path, "w", newline="")
        self._trace_fh.write(",".join(TRACE_COLUMNS) + "\n")
        self._timing_fh = open(self.timing_path, "wb")
        self._timing_fh.write(timing_header(self.period_s))
        self._flush_files()
        self._thread = threading.Thread(target=self._run, name="bevhil-recorder", daemon=True)
        self._thread.start()
        self._started = True

    def write_meta(self, extra: dict | None = None) -> None:
        if extra:
            self.meta.update(extra)
        tmp = self.meta_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.meta, indent=2, sort_keys=True, default=str) + "\n")
        os.replace(tmp, self.meta_path)

    def stop(self, meta: dict | None = None) -> None:
        """Hand over partial chunks, drain, close every file, write the final meta.json."""
        if not self._started:
            return
        self._started = False
        self.trace.hand_over()
        self.timing.hand_over()
        self._q.append(_STOP)
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
        self.write_meta({"recording": self.stats(), **(meta or {})})

    def stats(self) -> dict:
        return {"frames_logged": self.frames_logged, "dropped_frames": self.dropped_frames,
                "trace_rows": self.trace.rows_total, "trace_dropped_rows": self.trace.dropped_rows,
                "timing_rows": self.timing.rows_total,
                "timing_dropped_rows": self.timing.dropped_rows,
                "can_log": self.can_log_name, "writer_error": None if self.error is None
                else f"{type(self.error).__name__}: {self.error}"}

    # ---- hot path (loop thread) ----
    def frame(self, msg: can.Message) -> None:
        """Queue one frame for the CAN log (never blocks; counted if dropped)."""
        q = self._q
        if len(q) < self.queue_size:
            q.append(msg)
        else:
            self.dropped_frames += 1

    def _submit(self, item) -> bool:
        self._q.append(item)  # chunks are bounded by their pool, not by queue_size
        return True

    def arm_flush(self, now: float) -> None:
        self._next_flush = now + self.flush_interval_s

    def tick(self, now: float) -> None:
        """Once per cycle: at each flush interval hand over the partial chunks and ask the
        writer to flush."""
        if now >= self._next_flush:
            self._next_flush += self.flush_interval_s
            if self._next_flush <= now:
                self._next_flush = now + self.flush_interval_s
            self.trace.hand_over()
            self.timing.hand_over()
            self._q.append(_FLUSH)
            self._wake.set()

    # ---- writer thread ----
    def _run(self) -> None:
        q = self._q
        period = min(0.02, self.flush_interval_s / 4)
        last_flush = time.monotonic()
        log_frame = self._log_frame
        try:
            while True:
                self._wake.wait(period)
                self._wake.clear()
                n = 0
                while q:
                    item = q.popleft()
                    if item is _STOP:
                        self._drain_close()
                        return
                    if item is _FLUSH:
                        self._flush_files()
                        last_flush = time.monotonic()
                    elif type(item) is tuple:
                        self._write_rows(item)
                    else:
                        log_frame(item)
                    n += 1
                    if n % 200 == 0:
                        time.sleep(0)  # let the loop thread have the GIL
                if time.monotonic() - last_flush >= self.flush_interval_s:
                    self._flush_files()
                    last_flush = time.monotonic()
        except BaseException as exc:  # pragma: no cover - disk full, ...
            self.error = exc
            log.error("recorder: writing %s failed: %s; recording stopped", self.dir, exc)
            self._q = deque(maxlen=1)  # stop growing; loop keeps running

    def _log_frame(self, msg) -> None:
        ch = msg.channel
        if ch is not None and type(ch) is not int:
            ok = self._channels.get(ch)
            if ok is None:  # BLF/ASC store a small channel number: names like
                n = can.util.channel2int(ch)  # "vcan0" map to 0, others would overflow
                ok = self._channels[ch] = n is not None and 0 <= n < 255
            if not ok:
                msg.channel = None
        self._logger.on_message_received(msg)
        self.frames_logged += 1

    @property
    def native_id(self) -> int | None:
        """Kernel thread id of the writer thread (to set its scheduling)."""
        return None if self._thread is None else self._thread.native_id

    def _write_rows(self, item) -> None:
        buf, arr, n = item
        try:
            if buf is self.trace:
                fh = self._trace_fh
                for row in arr[:n].tolist():
                    fh.write(",".join(f"{v:.10g}" for v in row) + "\n")
            else:
                self._timing_fh.write(arr[:n].astype("<f8", copy=False).tobytes())
        finally:
            buf.give_back(arr)

    def _flush_files(self) -> None:
        lg = self._logger
        flush = getattr(lg, "_flush", None)  # BLF keeps a compressed container in memory
        if flush is not None:
            flush()
        fh = getattr(lg, "file", None)
        if fh is not None and not fh.closed:
            fh.flush()
        self._trace_fh.flush()
        self._timing_fh.flush()

    def _drain_close(self) -> None:
        q = self._q
        while q:
            item = q.popleft()
            if type(item) is tuple:
                self._write_rows(item)
            elif item is not _FLUSH and item is not _STOP:
                self._log_frame(item)
        self._logger.stop()
        self._trace_fh.close()
        self._timing_fh.close()

