"""One run directory: CAN log(s), plant trace, per-cycle timing, events and meta.json.

Layout and names: :mod:`bevhil.rundir` (docs/hil-loop.md, "Run directory and formats").

Processes. The files are written by a separate writer process
(:mod:`bevhil.rt.logwriter`, started before the loop raises its priority, so it runs with
normal scheduling): python-can's log writers and CSV formatting are Python, and in the
loop's process they held the GIL the loop needs. The loop thread only packs each frame into
a fixed byte buffer (:meth:`Recorder.frame`) and fills preallocated row chunks
(:attr:`Recorder.trace`, :attr:`Recorder.timing`); :meth:`Recorder.tick` writes the buffer
to the writer's pipe (non-blocking) every ``push_interval_s`` or when it holds
``push_bytes``.

Bounded and honest. The buffer has a fixed size (``max_buffer_bytes``) and frames waiting
are capped (``queue_size``): when the writer is behind (a hung disk) or gone, what does not
fit is dropped and counted per stream (frames, trace rows, timing rows, events), and disk
I/O never blocks the loop. :meth:`Recorder.stop` drains with a deadline
(``stop_timeout_s``): it never waits longer for a stuck writer, which is then killed. The
final meta.json (written atomically) gives, per file, what the loop offered, what it
dropped, what never reached the writer, what the writer wrote and the first real error
(errno and file); one failing file never stops the others (:mod:`bevhil.rundir.writer`).

A run folder is never reused: :meth:`Recorder.start` takes a new or empty folder only
(:func:`bevhil.rundir.claim_run_dir`), creating meta.json with ``O_EXCL``.
"""

from __future__ import annotations

import collections
import fcntl
import json
import logging
import math
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can
import numpy as np

from bevhil.errors import BevhilError
from bevhil.replay import record as rr
from bevhil.replay.pack import pack_node_rx, pack_ring_frames
from bevhil.rt import logwriter as lw
from bevhil.rt.timing import TIMING_COLUMNS, RowBuffer
from bevhil.rundir.atomic import write_json_atomic
from bevhil.rundir.create import claim_run_dir, point_latest
from bevhil.rundir.frames import iter_frame_chunks
from bevhil.rundir.layout import EVENTS_FILE, META_FILE, TIMING_FILE, TRACE_FILE, can_log_names, part_name
from bevhil.rundir.reader import Run
from bevhil.rundir.writer import recording_section
from bevhil.sim.trace import NCOL, TRACE_COLUMNS

log = logging.getLogger(__name__)

__all__ = ["Recorder", "RecorderError", "TRACE_FILE", "TIMING_FILE", "META_FILE", "EVENTS_FILE"]

_PIPE_SIZE = 1 << 20  # bytes; Linux's default maximum for an unprivileged pipe
_F_SETPIPE_SZ = 1031
_RESERVE = 64  # bytes of the buffer kept for the STOP record
_LITTLE = sys.byteorder == "little"


class RecorderError(BevhilError, OSError):
    """The recorder could not start (its writer process could not open the files)."""


class _ByteQueue:
    """A fixed-size byte FIFO (no allocation after construction): ``put`` copies in or
    refuses, ``view``/``consume`` hand the front to ``os.write``."""

    __slots__ = ("buf", "mv", "cap", "head", "tail", "peak")

    def __init__(self, cap: int):
        self.buf = bytearray(cap)
        self.mv = memoryview(self.buf)
        self.cap = cap
        self.head = 0
        self.tail = 0
        self.peak = 0

    def __len__(self) -> int:
        return self.tail - self.head

    def _room(self, n: int, limit: int) -> bool:
        live = self.tail - self.head
        if live + n > limit:
            return False
        if self.tail + n > self.cap:  # move the live bytes to the front (memmove)
            self.mv[0:live] = self.mv[self.head:self.tail]
            self.head, self.tail = 0, live
        return True

    def put(self, data: bytes | bytearray | memoryview, reserve: int = _RESERVE) -> bool:
        n = len(data)
        if not self._room(n, self.cap - reserve):
            return False
        self.mv[self.tail:self.tail + n] = data
        self.tail += n
        if self.tail - self.head > self.peak:
            self.peak = self.tail - self.head
        return True

    def put2(self, a: bytes | bytearray | memoryview, b: bytes | bytearray | memoryview) -> bool:
        """Both or neither."""
        na, nb = len(a), len(b)
        if not self._room(na + nb, self.cap - _RESERVE):
            return False
        t = self.tail
        self.mv[t:t + na] = a
        self.mv[t + na:t + na + nb] = b
        self.tail = t + na + nb
        if self.tail - self.head > self.peak:
            self.peak = self.tail - self.head
        return True

    def view(self) -> memoryview:
        return self.mv[self.head:self.tail]

    def consume(self, n: int) -> None:
        self.head += n
        if self.head >= self.tail:
            self.head = self.tail = 0

    def clear(self) -> None:
        self.head = self.tail = 0


class _Stream:
    __slots__ = ("offered", "dropped", "first_drop_logged")

    def __init__(self) -> None:
        self.offered = 0
        self.dropped = 0
        self.first_drop_logged = False


class _EventHandler(logging.Handler):
    """Log records of the loop's thread (and the recorder's own, from any thread) into a
    bounded queue; the loop moves them to the writer at its flush interval."""

    def __init__(self, rec: Recorder, thread_id: int):
        super().__init__(logging.INFO)
        self.rec = rec
        self.thread_ids = {thread_id}

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread not in self.thread_ids and record.name != __name__:
            return
        if getattr(record, "bevhil_recorded", False):  # written by Recorder.event already
            return
        try:
            self.rec._add_event(record.levelname, record.name, record.getMessage(),
                                record.created)
        except Exception:  # pragma: no cover - logging must never raise into the loop
            pass


class Recorder:
    """Writes one run directory through a writer process fed by a pipe.

    ``can_log``: the CAN log's file name, or several (e.g. ``("can.blf", "can.mf4")``);
    the suffix picks the format (``.mf4``: ASAM MDF4 with the trace as a channel group).
    ``link_latest``: point ``<parent>/latest`` at this run once it records.
    """

    def __init__(self, run_dir: str | os.PathLike, *, can_log: str | Iterable[str] = "can.blf",
                 period_s: float = 0.001, flush_interval_s: float = 0.5,
                 queue_size: int = 100_000, timing_chunk: int = 1000,
                 trace_chunk: int = 100, n_chunks: int = 16,
                 push_interval_s: float = 0.02, push_bytes: int = 16384,
                 start_timeout_s: float = 30.0, max_buffer_bytes: int = 8 << 20,
                 stop_timeout_s: float = 20.0, max_events: int = 1000,
                 link_latest: bool = False):
        self.dir = Path(run_dir)
        self.can_logs = can_log_names(can_log, "recording.can_log")
        self.can_log_name = self.can_logs[0]
        self.period_s = period_s
        self.flush_interval_s = float(flush_interval_s)
        self.queue_size = int(queue_size)
        self.push_interval_s = float(push_interval_s)
        self.push_bytes = int(push_bytes)
        self.start_timeout_s = float(start_timeout_s)
        self.stop_timeout_s = float(stop_timeout_s)
        self.max_buffer_bytes = int(max_buffer_bytes)
        self.max_events = int(max_events)
        self.link_latest = link_latest
        self._q = _ByteQueue(self.max_buffer_bytes)
        self._pending_frames = 0
        self._frames = _Stream()
        self._events_st = _Stream()
        self._errors: list[dict] = []
        self.trace = RowBuffer(NCOL, trace_chunk, n_chunks, self._submit)
        self.timing = RowBuffer(len(TIMING_COLUMNS), timing_chunk, n_chunks, self._submit)
        # the replay record (bevhil.replay.record): per cycle (k, now); frames consumed
        self.cycles = RowBuffer(len(rr.CYCLE_COLUMNS), timing_chunk, n_chunks, self._submit)
        self.replay_frames = RowBuffer(rr.FRAME_WORDS, 256, n_chunks, self._submit)
        self._fr_scratch = np.zeros((8192, rr.FRAME_DTYPE.itemsize), dtype=np.uint8)
        self._fr_words = self._fr_scratch.view(np.float64)
        self._tables = {id(self.trace): lw.T_TRACE, id(self.timing): lw.T_TIMING,
                        id(self.cycles): rr.T_CYCLES_TABLE, id(self.replay_frames): rr.T_FRAMES_TABLE}
        self._next_push = 0.0
        self._next_flush = math.inf
        self._proc: subprocess.Popen | None = None
        self._wfd = -1
        self._sfd = -1
        self._status = bytearray()
        self._status_line: bytes | None = None
        self._writer_done = False
        self._dead = False
        self.error: str | None = None
        self.meta: dict = {}
        self._started = False
        self._stopped = False
        self._channels: dict = {}
        self._pack_frame = lw.pack_frame
        self._events: collections.deque = collections.deque()
        self._rows_logged: set = set()
        self._handler: _EventHandler | None = None
        self.drain: dict = {}
        self.frames_logged = 0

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

    @property
    def events_path(self) -> Path:
        return self.dir / EVENTS_FILE

    @property
    def started(self) -> bool:
        """The writer has opened the files (and ``stop`` has not been called yet)."""
        return self._started and not self._stopped

    # ---- counters (loop side) ----
    @property
    def dropped_frames(self) -> int:
        """Frames the loop's side could not take (buffer full, writer behind or gone)."""
        return self._frames.dropped

    @property
    def frames_queued(self) -> int:
        return self._frames.offered - self._frames.dropped

    @property
    def buffered_bytes(self) -> int:
        """Bytes waiting in the loop's buffer (at most ``max_buffer_bytes``)."""
        return len(self._q)

    @property
    def peak_buffered_bytes(self) -> int:
        return self._q.peak

    # ---- lifecycle ----
    def start(self, meta: dict | None = None) -> None:
        """Take the run folder (new or empty, else :class:`bevhil.rundir.RunDirError`),
        write meta.json, start the writer process and wait until it has opened the files
        (its error is raised here as OSError)."""
        claim_run_dir(self.dir, what="run directory")
        try:  # O_EXCL: two recorders never share a folder
            os.close(os.open(self.meta_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            claim_run_dir(self.dir, what="run directory")  # raises: it is not empty
            raise
        self.meta = dict(meta or {})
        self.meta["recording"] = {"state": "running", "can_log": self.can_log_name,
                                  "can_logs": list(self.can_logs),
                                  "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                               time.gmtime())}
        self.write_meta()
        rfd, wfd = os.pipe()
        try:
            fcntl.fcntl(wfd, _F_SETPIPE_SZ, _PIPE_SIZE)
        except OSError:  # a lower pipe-max-size: the default 64 KiB still works
            pass
        cfg = {"dir": str(self.dir), "can_logs": list(self.can_logs),
               "period_s": self.period_s, "flush_interval_s": self.flush_interval_s,
               "trace_columns": list(TRACE_COLUMNS), "timing_columns": list(TIMING_COLUMNS)}
        cmd = [sys.executable, "-m", "bevhil.rt.logwriter", str(rfd), json.dumps(cfg)]
        self._proc = subprocess.Popen(cmd, pass_fds=(rfd,), stdin=subprocess.DEVNULL,
                                      stdout=subprocess.PIPE, bufsize=0,
                                      start_new_session=False)
        assert self._proc.stdout is not None  # stdout=PIPE
        os.close(rfd)
        self._sfd = self._proc.stdout.fileno()
        line = self._read_first_line(self.start_timeout_s)
        if line != "ok":
            os.close(wfd)
            self._proc.kill()
            self._proc.wait()
            why = (line[len("error: "):] if line.startswith("error: ") else line) or \
                "no answer"
            self.meta["recording"].update(state="not-started", error=why)
            try:
                self.write_meta()
            except OSError:
                pass
            raise RecorderError(f"run directory {self.dir}: expected the writer process to "
                                f"open its files, but got {why}")
        os.set_blocking(wfd, False)
        os.set_blocking(self._sfd, False)
        self._wfd = wfd
        self._started = True
        self._handler = _EventHandler(self, threading.get_ident())
        logging.getLogger("bevhil").addHandler(self._handler)
        if self.link_latest:
            point_latest(self.dir)

    def watch_thread(self, ident: int) -> None:
        """Also take the log records of thread *ident* as events (the raw path's loop
        thread; :mod:`bevhil.rt.loop`)."""
        if self._handler is not None:
            self._handler.thread_ids.add(ident)

    def write_meta(self, extra: dict | None = None) -> None:
        """Update meta.json (atomically: temporary file, fsync, rename)."""
        if extra:
            self.meta.update(extra)
        write_json_atomic(self.meta_path, self.meta)

    def stop(self, meta: dict | None = None, timeout_s: float | None = None) -> None:
        """Hand over partial chunks, send everything (until the deadline), wait for the
        writer to close every file (until the deadline, then kill it), write the final
        meta.json."""
        if not self._started or self._stopped:
            return
        assert self._proc is not None  # started
        self._stopped = True
        t0 = time.monotonic()
        limit = self.stop_timeout_s if timeout_s is None else float(timeout_s)
        deadline = t0 + limit
        self._hand_over_rows()
        self._move_events()
        self._q.put(lw.pack_simple(lw.STOP), reserve=0)
        delivered = self._push_until(deadline)
        left = len(self._q)
        if self._wfd >= 0:
            os.close(self._wfd)  # end of file for the writer
            self._wfd = -1
        finished = self._wait_writer(deadline)
        self.drain = {"seconds": round(time.monotonic() - t0, 3), "deadline_s": limit,
                      "delivered": delivered, "bytes_not_sent": left,
                      "writer_finished": finished}
        if not delivered and not self._dead:
            self._error(f"the writer did not take everything within {limit:g} s: "
                        f"{left} bytes not sent")
        if not finished:
            self._error(f"the writer process did not finish within {limit:g} s: killed")
        code = self._proc.returncode
        if finished and code not in (0, None):
            self._error(f"the writer process exited with status {code}")
        self._remove_handler()
        self._remove_stale_tmp()
        rec = self.stats()
        if rec.get("writer_error"):
            log.error("recorder: %s: %s", self.dir, rec["writer_error"])
        try:
            self.write_meta({"recording": rec, **(meta or {})})
        except OSError as exc:
            log.error("recorder: %s: the final meta.json could not be written: %s", self.dir,
                      exc)

    def _remove_stale_tmp(self) -> None:
        """A writer killed while it replaced a file leaves its hidden temporary file."""
        pid = self.native_id
        if pid is None:
            return
        for p in self.dir.glob(f".*.tmp-{pid}*"):
            try:
                p.unlink()
            except OSError:
                pass

    def _error(self, message: str) -> None:
        if self.error is None:
            self.error = message
        self._errors.append({"message": message, "source": "recorder"})

    def stats(self) -> dict:
        """meta.json ``recording``: per stream and per file (docs/hil-loop.md)."""
        streams = {}
        for name, st in (("frames", self._frames), ("events", self._events_st)):
            streams[name] = {"offered": st.offered, "dropped": st.dropped,
                             "queued": st.offered - st.dropped}
        for name, rb in (("trace", self.trace), ("timing", self.timing),
                         ("cycles", self.cycles), ("replay_frames", self.replay_frames)):
            streams[name] = {"offered": rb.rows_total, "dropped": rb.dropped_rows,
                             "queued": rb.rows_total - rb.dropped_rows - rb.n}
        loop = dict(streams, errors=list(self._errors))
        w = self._last_status
        note = None
        if not self._writer_done and self._proc is not None:
            note = ("the writer did not report its end (killed, or stuck past the deadline): "
                    "what each file holds was counted on disk")
            w = self._counted_on_disk(w)
        start = {k: v for k, v in (self.meta.get("recording") or {}).items()
                 if k in ("can_log", "can_logs", "started_utc")}
        start.setdefault("can_log", self.can_log_name)
        start.setdefault("can_logs", list(self.can_logs))
        rec = recording_section(start, loop, w, state="stopped", note=note, extra={
            "drain": self.drain,
            "buffer": {"max_bytes": self.max_buffer_bytes,
                       "peak_bytes": self._q.peak, "queue_frames": self.queue_size},
            "writer": {"pid": self.native_id,
                       "exit_status": None if self._proc is None else self._proc.returncode,
                       "reported_end": self._writer_done}})
        if self.error and not rec.get("writer_error"):
            rec["writer_error"] = self.error
        self.frames_logged = rec.get("frames_logged") or 0
        return rec

    def _counted_on_disk(self, w: dict | None) -> dict:
        """The writer's last report with ``written`` replaced by what the files hold."""

        w = json.loads(json.dumps(w)) if w else {}
        files = w.setdefault("files", {})
        disk = Run(self.dir).on_disk()
        for name in self.can_logs:
            p = self.dir / name
            if not p.exists() and (self.dir / part_name(name)).exists():
                disk[name] = 0  # an MF4 is written at close: none, its spool has them
                continue
            n = 0
            try:
                for fr in iter_frame_chunks(p, errors=[]):
                    n += len(fr)
            except Exception:  # an unreadable log: what was read so far
                pass
            disk[name] = n
        streams = {TIMING_FILE: "timing", TRACE_FILE: "trace", EVENTS_FILE: "events"}
        for name, n in disk.items():
            f = files.setdefault(name, {"stream": streams.get(name, "frames"), "received": 0,
                                        "written": 0, "lost": 0, "pending": 0,
                                        "error": None})
            f["written"] = n
            f["received"] = max(f.get("received") or 0, n)
            f["lost"] = f["received"] - n
            f["pending"] = 0
            f["counted_on_disk"] = True
        for key, name in (("timing_rows", TIMING_FILE), ("trace_rows", TRACE_FILE)):
            w[key] = max(w.get(key) or 0, disk.get(name, 0))
        if self.can_logs:
            w["frames"] = max([w.get("frames") or 0] + [disk.get(n, 0) for n in self.can_logs])
        w.setdefault("events", disk.get(EVENTS_FILE, 0))
        return w

    # ---- hot path (loop thread) ----
    def frame(self, msg: can.Message) -> None:
        """Queue one frame for the CAN log (never blocks; counted if dropped)."""
        st = self._frames
        st.offered += 1
        if self._pending_frames >= self.queue_size or self._dead:
            self._drop(st, 1, "frames")
            return
        ch = msg.channel
        idx = self._channels.get(ch)
        if idx is None:
            idx = self._channel_index(ch)
        if self._q.put(self._pack_frame(msg, idx)):
            self._pending_frames += 1
        else:
            self._drop(st, 1, "frames")

    def frame_records(self, records: bytes | memoryview, count: int, channels: Iterable[str | None]) -> None:
        """Queue *count* frames already packed as the writer's FRAME records (the raw
        path packs them in compiled code, :func:`bevhil.rt.rawio.pack_frames`); their
        channel indexes are those of *channels* (names, in bus order), registered here."""
        st = self._frames
        st.offered += count
        if self._pending_frames + count > self.queue_size or self._dead:
            self._drop(st, count, "frames")
            return
        for ch in channels:
            if ch not in self._channels:
                self._channel_index(ch)
        if self._q.put(records):
            self._pending_frames += count
        else:
            self._drop(st, count, "frames")

    def _drop(self, st: _Stream, n: int, what: str) -> None:
        st.dropped += n
        if not st.first_drop_logged:
            st.first_drop_logged = True
            log.warning("recorder: %s dropped (%s): the writer is behind or gone; "
                        "counting further drops", what,
                        "writer gone" if self._dead else
                        f"buffer {len(self._q)} of {self.max_buffer_bytes} bytes")

    def channel_index(self, ch: object) -> int:
        """The writer's index of channel *ch* (registered on first use)."""
        idx = self._channels.get(ch)
        return self._channel_index(ch) if idx is None else idx

    def _channel_index(self, ch: object) -> int:  # python-can's msg.channel: a name, a number, None
        idx = 255 if ch is None or len(self._channels) >= 254 else len(self._channels)
        if idx != 255:
            self._q.put(lw.pack_channel(idx, str(ch)), reserve=_RESERVE // 2)
        self._channels[ch] = idx
        return idx

    def _submit(self, item: tuple[RowBuffer, np.ndarray, int]) -> bool:
        buf, arr, n = item
        if self._dead:
            return False
        table = self._tables[id(buf)]
        rows = arr[:n]
        if not _LITTLE:  # pragma: no cover - big-endian hosts
            rows = rows.astype("<f8")
        # numpy's stubs give ndarray __buffer__ on Python 3.12+ only; it has the buffer protocol
        ok = self._q.put2(lw.rows_head(table, n, rows.shape[1]), memoryview(rows).cast("B"))  # type: ignore[arg-type]
        if ok:
            buf.give_back(arr)
        elif table not in self._rows_logged:
            self._rows_logged.add(table)
            log.warning("recorder: %s rows dropped (buffer %d of %d bytes): the writer is "
                        "behind; counting further drops",
                        {lw.T_TRACE: "trace", lw.T_TIMING: "timing", rr.T_CYCLES_TABLE:
                         "replay cycles"}.get(table, "replay frames"), len(self._q),
                        self.max_buffer_bytes)
        return ok

    def _hand_over_rows(self) -> None:
        for rb in (self.trace, self.timing, self.cycles, self.replay_frames):
            rb.hand_over()

    # ---- the replay record (bevhil.replay.record) ----
    def replay_start(self, t0: float) -> None:
        """The first deadline the monitor was armed at: cycles row ``(-1, t0)``."""
        cb = self.cycles
        cb.cur[cb.n, 0] = -1.0
        cb.cur[cb.n, 1] = t0
        cb.commit()

    def replay_cycle(self, k: int, now: float, rx_meta: np.ndarray, rx_data: np.ndarray, nrx: int) -> None:
        """One executed cycle of the python-can path: ``(k, now)`` and the *nrx* receive
        records the node consumed (one compiled call packs them)."""
        cb = self.cycles
        row = cb.cur
        n = cb.n
        row[n, 0] = k
        row[n, 1] = now
        cb.commit()
        if nrx:

            pack_node_rx(k, rx_meta, rx_data, nrx, self._fr_scratch)
            self.replay_frames.extend(self._fr_words[:nrx])

    def replay_tx_failed(self, k: int, bus: int, frame_id: int, flags: int) -> None:
        """A send of cycle *k* failed (python-can path; rare)."""
        o = self._fr_scratch[0]
        o[:] = 0
        o[0:8] = np.frombuffer(np.int64(k).tobytes(), np.uint8)
        o[8:12] = np.frombuffer(np.uint32(frame_id).tobytes(), np.uint8)
        o[12] = rr.KIND_TX_FAILED
        o[13] = bus
        o[14] = flags
        self.replay_frames.extend(self._fr_words[:1])

    def replay_ring(self, timing: np.ndarray, nt: int, frames: np.ndarray, fdata: np.ndarray, nf: int,
                    now_col: int) -> None:
        """A drained ring set of the raw path: ``(k, now)`` of its *nt* timing rows and its
        frames (received, and sends that failed) as frame rows."""
        if nt:
            self.cycles.extend(timing[:nt][:, [0, now_col]])
        if nf:

            n = pack_ring_frames(frames, fdata, nf, self._fr_scratch)
            if n:
                self.replay_frames.extend(self._fr_words[:n])

    def _add_event(self, level: str, source: str, message: str, t: float,
                   fields: dict | None = None) -> None:
        st = self._events_st
        st.offered += 1
        if len(self._events) >= self.max_events:
            st.dropped += 1
            return
        e = {"t": t, "level": level, "source": source, "message": message}
        if fields:
            e.update(fields)
        self._events.append(e)

    def event(self, message: str, *, level: str = "INFO", source: str = "bevhil",
              t: float | None = None, **fields: Any) -> None:
        """A structured event for events.jsonl (any thread): *fields* (JSON values) go
        beside t/level/source/message, e.g. ``fault={...}`` (docs/faults.md). Log the same
        line with ``extra={"bevhil_recorded": True}`` so it is not recorded twice."""
        self._add_event(level, source, message, time.time() if t is None else t, fields)

    def _move_events(self) -> None:
        ev = self._events
        st = self._events_st
        while ev:
            e = ev.popleft()
            if self._dead or not self._q.put(lw.pack_event(e)):
                st.dropped += 1

    def arm_flush(self, now: float) -> None:
        self._next_flush = now + self.flush_interval_s
        self._next_push = now + self.push_interval_s
        # the wall-clock time of the loop's first deadline (the MF4's time base)
        self._q.put(lw.pack_clock(time.time(), now))

    def tick(self, now: float) -> None:
        """Once per cycle: send the buffer every push interval (or when it is large); at
        each flush interval hand over the partial chunks, events and a FLUSH, and read the
        writer's last status line."""
        if now >= self._next_flush:
            self._next_flush += self.flush_interval_s
            if self._next_flush <= now:
                self._next_flush = now + self.flush_interval_s
            self._hand_over_rows()
            if self._events:
                self._move_events()
            self._q.put(lw.pack_simple(lw.FLUSH), reserve=_RESERVE // 2)
            self._push()
            self._poll_status()
        elif len(self._q) and (now >= self._next_push or len(self._q) >= self.push_bytes):
            self._push()
        if now >= self._next_push:
            self._next_push = now + self.push_interval_s

    def _push(self) -> bool:
        """Write what the pipe takes now; True when the buffer is empty."""
        q = self._q
        while len(q) and self._wfd >= 0:
            try:
                n = os.write(self._wfd, q.view())
            except BlockingIOError:
                return False
            except OSError as exc:  # the writer died: stop recording, keep the loop
                self._writer_gone(exc)
                return False
            q.consume(n)
        if not len(q):
            self._pending_frames = 0
            return True
        return False

    def _writer_gone(self, exc: OSError) -> None:
        self._error(f"the writer process is gone ({exc})")
        log.error("recorder: %s; recording stopped", self.error)
        try:
            os.close(self._wfd)
        except OSError:
            pass
        self._wfd = -1
        self._dead = True
        self._q.clear()
        self._pending_frames = 0

    def _push_until(self, deadline: float) -> bool:
        while True:
            if self._push():
                return True
            if self._wfd < 0:
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            select.select([self._sfd] if self._sfd >= 0 else [], [self._wfd], [],
                          min(left, 0.05))
            self._poll_status()

    # ---- the writer's status lines ----
    def _read_first_line(self, timeout_s: float) -> str:
        assert self._proc is not None  # read right after the writer started
        deadline = time.monotonic() + timeout_s
        fd = self._sfd
        buf = b""
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                buf += chunk
                if b"\n" in buf:
                    line, rest = buf.split(b"\n", 1)
                    self._status += rest
                    return line.decode("utf-8", "replace").strip()
            elif self._proc.poll() is not None:
                break
        return buf.decode("utf-8", "replace").strip()

    def _poll_status(self) -> bool:
        """Read what the writer said (non-blocking); False at end of file."""
        fd = self._sfd
        if fd < 0:
            return False
        eof = False
        while True:
            try:
                chunk = os.read(fd, 1 << 16)
            except BlockingIOError:
                break
            except OSError:
                eof = True
                break
            if not chunk:
                eof = True
                break
            self._status += chunk
        st = self._status
        end = st.rfind(b"\n")
        if end >= 0:
            start = st.rfind(b"\n", 0, end) + 1
            line = bytes(st[start:end])
            # an earlier "done" is never replaced by a later (impossible) "stats"
            if line.startswith(b"done ") or not self._writer_done:
                self._take_status(line)
            del st[:end + 1]
        return not eof

    def _take_status(self, line: bytes) -> None:
        """Keep the line; it is parsed only when the counts are needed (never in a cycle)."""
        kind, _, body = line.partition(b" ")
        if kind not in (b"stats", b"done"):
            return
        self._status_line = body
        if kind == b"done":
            self._writer_done = True

    @property
    def _last_status(self) -> dict | None:
        if self._status_line is None:
            return None
        try:
            status: dict = json.loads(self._status_line)  # the writer's status lines are objects
        except ValueError:
            return None
        return status

    def _wait_writer(self, deadline: float) -> bool:
        """Read status until the writer ends or the deadline; True if it ended by itself."""
        proc = self._proc
        assert proc is not None and proc.stdout is not None  # started, stdout=PIPE
        fd = self._sfd
        open_ = True
        while open_:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            ready, _, _ = select.select([fd], [], [], min(left, 0.1))
            if ready:
                open_ = self._poll_status()
            if proc.poll() is not None and not ready:
                self._poll_status()
                break
        if not open_:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()) + 0.5)
            except subprocess.TimeoutExpired:
                pass
        finished = proc.poll() is not None
        if not finished:
            proc.kill()
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - stuck in the kernel
                pass
            self._poll_status()
        try:
            proc.stdout.close()
        except OSError:
            pass
        self._sfd = -1
        return finished

    def _remove_handler(self) -> None:
        if self._handler is not None:
            logging.getLogger("bevhil").removeHandler(self._handler)
            self._handler = None

    @property
    def native_id(self) -> int | None:
        """Process id of the writer (to set its scheduling)."""
        return None if self._proc is None else self._proc.pid
