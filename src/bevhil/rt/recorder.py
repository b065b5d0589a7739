"""One run directory: CAN log, plant trace, per-cycle timing and meta.json.

Layout of ``RUN_DIR``::

    can.blf       every received and sent frame (name from recording.can_log; the suffix
                  picks python-can's writer: .asc, .blf, .log, .csv, .trc, ...)
    trace.csv     plant trace at recording.trace_rate_hz, columns bevhil.sim.trace.TRACE_COLUMNS
    timing.bin    one row per executed loop cycle (format in bevhil.rt.timing)
    meta.json     config, bus settings, machine facts, scheduling obtained; counters at stop

Processes. The files are written by a separate writer process
(:mod:`bevhil.rt.logwriter`, started before the loop raises its priority, so it runs with
normal scheduling): python-can's log writers and CSV formatting are Python, and in the
loop's process they held the GIL the loop needs (a status frame's send waited ~50 us for
it). The loop thread only packs each frame into a byte buffer (:meth:`Recorder.frame`)
and fills preallocated row chunks (:attr:`Recorder.trace`, :attr:`Recorder.timing`);
:meth:`Recorder.tick` writes the buffer to the writer's pipe (non-blocking) every
``push_interval_s`` or when it holds ``push_bytes``. The writer flushes every file at least
every ``recording.flush_interval_s``, so a SIGKILL of the writer leaves every file readable
up to its last flush; a SIGKILL of the loop's process closes the writer's pipe, and the
writer then writes everything it got and closes the files properly. If the buffer is full
(``queue_size`` frames waiting: the writer is behind) the frame is dropped and counted
(``dropped_frames`` in meta.json): disk I/O never blocks the loop. :meth:`Recorder.stop`
sends everything, waits for the writer to close the files and writes the final meta.json.
"""

from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import can

from bevhil.rt import logwriter as lw
from bevhil.rt.timing import TIMING_COLUMNS, RowBuffer, timing_header
from bevhil.sim.trace import NCOL, TRACE_COLUMNS

log = logging.getLogger(__name__)

__all__ = ["Recorder", "TRACE_FILE", "TIMING_FILE", "META_FILE"]

TRACE_FILE = "trace.csv"
TIMING_FILE = "timing.bin"
META_FILE = "meta.json"

_PIPE_SIZE = 1 << 20  # bytes; Linux's default maximum for an unprivileged pipe
_F_SETPIPE_SZ = 1031


class Recorder:
    """Writes one run directory through a writer process fed by a pipe."""

    def __init__(self, run_dir: str | os.PathLike, *, can_log: str = "can.blf",
                 period_s: float = 0.001, flush_interval_s: float = 0.5,
                 queue_size: int = 100_000, timing_chunk: int = 1000,
                 trace_chunk: int = 100, n_chunks: int = 16,
                 push_interval_s: float = 0.02, push_bytes: int = 16384,
                 start_timeout_s: float = 30.0):
        self.dir = Path(run_dir)
        self.can_log_name = can_log
        if Path(can_log).name != can_log or not Path(can_log).suffix:
            raise ValueError(f"recording.can_log: expected a file name with a suffix, "
                             f"but got {can_log!r}")
        self.period_s = period_s
        self.flush_interval_s = float(flush_interval_s)
        self.queue_size = int(queue_size)
        self.push_interval_s = float(push_interval_s)
        self.push_bytes = int(push_bytes)
        self.start_timeout_s = float(start_timeout_s)
        self._buf = bytearray()
        self._pending_frames = 0
        self.dropped_frames = 0
        self.frames_queued = 0
        self.frames_logged = 0
        self.trace = RowBuffer(NCOL, trace_chunk, n_chunks, self._submit)
        self.timing = RowBuffer(len(TIMING_COLUMNS), timing_chunk, n_chunks, self._submit)
        self._next_push = 0.0
        self._next_flush = math.inf
        self._proc: subprocess.Popen | None = None
        self._wfd = -1
        self.error: str | None = None
        self.meta: dict = {}
        self._started = False
        self._channels: dict = {}
        self._pack_frame = lw.pack_frame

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
        """Create the directory, write meta.json, start the writer process and wait until it
        has opened the files (its error, e.g. an unknown log suffix, is raised here)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        self.meta = dict(meta or {})
        self.write_meta()
        with open(self.trace_path, "w", newline="") as fh:
            fh.write(",".join(TRACE_COLUMNS) + "\n")
        with open(self.timing_path, "wb") as fh:
            fh.write(timing_header(self.period_s))
        rfd, wfd = os.pipe()
        try:
            fcntl.fcntl(wfd, _F_SETPIPE_SZ, _PIPE_SIZE)
        except OSError:  # a lower pipe-max-size: the default 64 KiB still works
            pass
        cmd = [sys.executable, "-m", "bevhil.rt.logwriter", str(rfd), str(self.dir),
               self.can_log_name, repr(self.flush_interval_s)]
        self._proc = subprocess.Popen(cmd, pass_fds=(rfd,), stdin=subprocess.DEVNULL,
                                      stdout=subprocess.PIPE, text=True,
                                      start_new_session=False)
        os.close(rfd)
        line = _read_line(self._proc, self.start_timeout_s)
        if line != "ok":
            os.close(wfd)
            self._proc.kill()
            self._proc.wait()
            raise OSError(f"recorder: the writer process could not open {self.dir}: "
                          f"{line or 'no answer'}")
        os.set_blocking(wfd, False)
        self._wfd = wfd
        self._started = True

    def write_meta(self, extra: dict | None = None) -> None:
        if extra:
            self.meta.update(extra)
        tmp = self.meta_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.meta, indent=2, sort_keys=True, default=str) + "\n")
        os.replace(tmp, self.meta_path)

    def stop(self, meta: dict | None = None, timeout_s: float = 60.0) -> None:
        """Hand over partial chunks, send everything, wait for the writer to close every
        file, write the final meta.json."""
        if not self._started:
            return
        self._started = False
        self.trace.hand_over()
        self.timing.hand_over()
        self._buf += lw.pack_simple(lw.STOP)
        self._push(blocking=True)
        if self._wfd >= 0:
            os.close(self._wfd)  # end of file for the writer
            self._wfd = -1
        proc = self._proc
        try:
            out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
            self.error = self.error or f"the writer process did not finish in {timeout_s} s"
        for line in (out or "").splitlines():
            if line.startswith("done frames="):
                self.frames_logged = int(line.split("=", 1)[1])
        if proc.returncode != 0 and self.error is None:
            self.error = f"the writer process exited with status {proc.returncode}"
        if self.error:
            log.error("recorder: %s: %s", self.dir, self.error)
        self.write_meta({"recording": self.stats(), **(meta or {})})

    def stats(self) -> dict:
        return {"frames_logged": self.frames_logged, "dropped_frames": self.dropped_frames,
                "trace_rows": self.trace.rows_total, "trace_dropped_rows": self.trace.dropped_rows,
                "timing_rows": self.timing.rows_total,
                "timing_dropped_rows": self.timing.dropped_rows,
                "can_log": self.can_log_name, "writer_error": self.error}

    # ---- hot path (loop thread) ----
    def frame(self, msg: can.Message) -> None:
        """Queue one frame for the CAN log (never blocks; counted if dropped)."""
        if self._pending_frames >= self.queue_size or (self._started and self._wfd < 0):
            self.dropped_frames += 1
            return
        ch = msg.channel
        idx = self._channels.get(ch)
        if idx is None:
            idx = self._channel_index(ch)
        self._buf += self._pack_frame(msg, idx)
        self._pending_frames += 1
        self.frames_queued += 1

    def frame_records(self, records: bytes | memoryview, count: int, channels) -> None:
        """Queue *count* frames already packed as the writer's FRAME records (the raw
        path packs them in compiled code, :func:`bevhil.rt.rawio.pack_frames`); their
        channel indexes are those of *channels* (names, in bus order), registered here."""
        if self._pending_frames + count > self.queue_size or (self._started and self._wfd < 0):
            self.dropped_frames += count
            return
        for ch in channels:
            if ch not in self._channels:
                self._channel_index(ch)
        self._buf += records
        self._pending_frames += count
        self.frames_queued += count

    def channel_index(self, ch) -> int:
        """The writer's index of channel *ch* (registered on first use)."""
        idx = self._channels.get(ch)
        return self._channel_index(ch) if idx is None else idx

    def _channel_index(self, ch) -> int:
        idx = 255 if ch is None or len(self._channels) >= 254 else len(self._channels)
        if idx != 255:
            self._buf += lw.pack_channel(idx, str(ch))
        self._channels[ch] = idx
        return idx

    def _submit(self, item) -> bool:
        buf, arr, n = item
        table = lw.T_TRACE if buf is self.trace else lw.T_TIMING
        self._buf += lw.pack_rows(table, arr[:n])
        buf.give_back(arr)
        return True

    def arm_flush(self, now: float) -> None:
        self._next_flush = now + self.flush_interval_s
        self._next_push = now + self.push_interval_s

    def tick(self, now: float) -> None:
        """Once per cycle: send the buffer every push interval (or when it is large); at
        each flush interval hand over the partial chunks and ask the writer to flush."""
        if now >= self._next_flush:
            self._next_flush += self.flush_interval_s
            if self._next_flush <= now:
                self._next_flush = now + self.flush_interval_s
            self.trace.hand_over()
            self.timing.hand_over()
            self._buf += lw.pack_simple(lw.FLUSH)
            self._push()
        elif self._buf and (now >= self._next_push or len(self._buf) >= self.push_bytes):
            self._push()
        if now >= self._next_push:
            self._next_push = now + self.push_interval_s

    def _push(self, blocking: bool = False) -> None:
        """Write what the pipe takes now (all of it when ``blocking``)."""
        buf = self._buf
        while buf and self._wfd >= 0:
            try:
                n = os.write(self._wfd, buf)
            except BlockingIOError:
                if not blocking:
                    break
                time.sleep(0.001)
                continue
            except OSError as exc:  # the writer died: stop recording, keep the loop
                self.error = f"the writer process is gone ({exc})"
                log.error("recorder: %s; recording stopped", self.error)
                os.close(self._wfd)
                self._wfd = -1
                self.dropped_frames += self._pending_frames
                buf.clear()
                break
            del buf[:n]
        if not buf:
            self._pending_frames = 0

    @property
    def native_id(self) -> int | None:
        """Process id of the writer (to set its scheduling)."""
        return None if self._proc is None else self._proc.pid


def _read_line(proc: subprocess.Popen, timeout_s: float) -> str:
    """The writer's first status line, or '' if it exits or stays silent."""
    import select

    deadline = time.monotonic() + timeout_s
    fh = proc.stdout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fh], [], [], 0.1)
        if ready:
            return fh.readline().strip()
        if proc.poll() is not None:
            return fh.readline().strip()
    return ""
