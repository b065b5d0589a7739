"""The writing half of a run directory: every file of a run, each on its own.

:class:`RunFiles` runs in the recorder's writer process (:mod:`bevhil.rt.logwriter`) and
turns the loop's records (:mod:`bevhil.rundir.records`) into the files. Each file is a
*sink* with its own counts and its own error: a file that fails (``EFBIG`` under ``ulimit
-f``, ``ENOSPC``, ``EIO``) stops, says why once (events.jsonl, stderr) and counts what it
could not take as lost, and the other files go on. Counts per file:
``received``  records of its stream that reached the writer
``written``   of those, the ones whose bytes the operating system took (rows, lines,
              frames; a CAN log written by python-can counts a frame once a flush that
              included it succeeded)
``lost``      received and not written (the file failed)
``pending``   received, not yet flushed (0 once the file is closed)

Files are created with ``O_EXCL`` (never overwritten), flushed at every FLUSH record and
fsynced when closed.
"""

from __future__ import annotations

import errno as errno_mod
import json
import os
import struct
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TextIO

import can

from bevhil.replay import record as rr
from bevhil.rt.timing import HEADER_SIZE, timing_header
from bevhil.rundir import records as rc
from bevhil.rundir.atomic import fsync_dir, write_json_atomic
from bevhil.rundir.layout import EVENTS_FILE, META_FILE, TIMING_FILE, TRACE_FILE, part_name

__all__ = ["RunFiles", "error_info", "recording_section"]

#: a sink's bytes waiting for a flush beyond this are written at once (bounded memory)
MAX_PENDING_BYTES = 1 << 20


def error_info(exc: BaseException, file: str) -> dict:
    """``{"errno", "code", "message", "file"}`` of an exception (errno 0 if it has none)."""
    num = getattr(exc, "errno", None) or 0
    code = errno_mod.errorcode.get(num, "") if num else type(exc).__name__
    msg = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return {"errno": num, "code": code, "message": msg, "file": file}


def error_text(err: dict) -> str:
    return f"{err['file']}: {err['code'] or 'error'} ({err['message']})"


class _Sink:
    stream = ""

    def __init__(self, name: str, on_error: Callable):
        self.name = name
        self.received = 0
        self.written = 0
        self.lost = 0
        self.error: dict | None = None
        self._on_error = on_error

    @property
    def failed(self) -> bool:
        return self.error is not None

    @property
    def pending(self) -> int:
        return self.received - self.written - self.lost

    def fail(self, exc: BaseException, doing: str) -> None:
        if self.error is None:
            self.error = error_info(exc, self.name)
            self.error["while"] = doing
            self._on_error(self)
        self.lost = self.received - self.written

    def stats(self) -> dict:
        return {"stream": self.stream, "received": self.received, "written": self.written,
                "lost": self.lost, "pending": self.pending, "error": self.error}


class _FdSink(_Sink):
    """A file written with os.write from a byte buffer. ``unit`` > 0: fixed-size records
    after the header; 0: newline-terminated lines after the header's lines."""

    def __init__(self, path: Path, name: str, header: bytes, unit: int, on_error: Callable):
        super().__init__(name, on_error)
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        self.unit = unit
        self._buf = bytearray(header)
        self._header_units = 0 if unit else header.count(b"\n")
        self._done = 0  # bytes written
        self._partial = 0  # bytes of a unit written in part (fixed-size units)

    def add(self, data: bytes | bytearray | memoryview, units: int) -> None:
        self.received += units
        if self.error is not None:
            self.lost += units
            return
        self._buf += data
        if len(self._buf) >= MAX_PENDING_BYTES:
            self.flush()

    def flush(self) -> None:
        buf = self._buf
        if self.error is not None or not buf:
            return
        try:
            while buf:
                n = os.write(self.fd, buf)
                self._count(buf, n)
                del buf[:n]
        except OSError as exc:
            buf.clear()
            self.fail(exc, "writing")

    def _count(self, buf: bytearray, n: int) -> None:
        if self.unit:
            self._done += n
            total = max(0, self._done - self._header_bytes()) // self.unit
            self.written = total
        else:
            lines = buf.count(b"\n", 0, n)
            skip = min(lines, self._header_units)
            self._header_units -= skip
            self.written += lines - skip

    def _header_bytes(self) -> int:
        return self.header_size

    header_size = 0

    def close(self) -> None:
        self.flush()
        try:
            if self.error is None:
                os.fsync(self.fd)
        except OSError as exc:
            self.fail(exc, "fsync")
        finally:
            os.close(self.fd)
        self.lost = self.received - self.written


class _TimingSink(_FdSink):
    stream = "timing"

    def __init__(self, run_dir: Path, period_s: float, columns: Sequence[str], on_error: Callable):
        self.header_size = HEADER_SIZE
        self.ncols = len(columns)
        super().__init__(run_dir / TIMING_FILE, TIMING_FILE, timing_header(period_s, columns),
                         8 * len(columns), on_error)


class _BinSink(_FdSink):
    """A replay-record binary file (bevhil.replay.record): header, then fixed rows."""

    def __init__(self, run_dir: Path, name: str, stream: str, header: bytes, unit: int,
                 on_error: Callable):
        self.stream = stream
        self.header_size = rr.HEADER_SIZE
        (run_dir / name).parent.mkdir(exist_ok=True)
        super().__init__(run_dir / name, name, header, unit, on_error)


class _TraceSink(_FdSink):
    stream = "trace"

    def __init__(self, run_dir: Path, columns: Iterable[str], on_error: Callable):
        super().__init__(run_dir / TRACE_FILE, TRACE_FILE,
                         (",".join(columns) + "\n").encode("ascii"), 0, on_error)

    def add_rows(self, vals: tuple, rows: int, cols: int) -> None:
        if self.error is not None:
            self.received += rows
            self.lost += rows
            return
        text = "".join(",".join(f"{v:.10g}" for v in vals[r * cols:(r + 1) * cols]) + "\n"
                       for r in range(rows))
        self.add(text.encode("ascii"), rows)


class _EventsSink(_FdSink):
    stream = "events"

    def __init__(self, run_dir: Path, on_error: Callable):
        super().__init__(run_dir / EVENTS_FILE, EVENTS_FILE, b"", 0, on_error)

    def add_event(self, event: dict) -> None:
        self.add((json.dumps(event, separators=(",", ":"), default=str) + "\n")
                 .encode("utf-8"), 1)


class _CanLogSink(_Sink):
    """A CAN log written by python-can's writer for its suffix."""

    stream = "frames"

    def __init__(self, run_dir: Path, name: str, on_error: Callable):
        super().__init__(name, on_error)
        self.can = can
        self.path = run_dir / name
        os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        self.logger = can.Logger(str(self.path))
        self._flushing = 0  # frames given to python-can since the last successful flush

    def add(self, msg: can.Message) -> None:
        self.received += 1
        if self.error is not None:
            self.lost += 1
            return
        try:
            self.logger.on_message_received(msg)
            self._flushing += 1
        except Exception as exc:  # OSError from a container write, ValueError, ...
            self.fail(exc, "writing")

    def flush(self) -> None:
        if self.error is not None:
            return
        lg = self.logger
        try:
            fl = getattr(lg, "_flush", None)  # BLF keeps a compressed container in memory
            if fl is not None:
                fl()
            fh = getattr(lg, "file", None)
            if fh is not None and not fh.closed:
                fh.flush()
        except Exception as exc:
            self.fail(exc, "flushing")
            return
        self.written += self._flushing
        self._flushing = 0

    def close(self) -> None:
        lg = self.logger
        if self.error is None:
            try:
                lg.stop()
                self.written += self._flushing
                self._flushing = 0
                fd = os.open(self.path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            except Exception as exc:
                self.fail(exc, "closing")
        else:
            # keep what made it: a BLF still gets its final header (start time, counts)
            if hasattr(lg, "_buffer"):
                lg._buffer = []
                lg._buffer_size = 0  # type: ignore[attr-defined]  # BLFWriter's, as _buffer
            try:
                lg.stop()
            except Exception:
                pass
        self.lost = self.received - self.written


class _Mf4Sink(_Sink):
    """An MF4 CAN log: records spooled to ``NAME.part`` while the run records, the MF4
    written from the spool at close (:func:`bevhil.rundir.mf4.mf4_from_spool`)."""

    stream = "frames"

    def __init__(self, run_dir: Path, name: str, trace_columns: Iterable[str], on_error: Callable):
        super().__init__(name, on_error)
        self.path = run_dir / name
        self.part = run_dir / part_name(name)
        self.fd = os.open(self.part, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        self.trace_columns = list(trace_columns)
        self._buf = bytearray()
        self._buf_frames = 0
        self.spooled = 0
        self.trace_rows = 0
        self.trace_written = 0
        self.seconds_to_write: float | None = None

    def add_record(self, raw: bytes | bytearray | memoryview, frames: int) -> None:
        self.received += frames
        if self.error is not None:
            self.lost += frames
            return
        self._buf += raw
        self._buf_frames += frames
        if len(self._buf) >= MAX_PENDING_BYTES:
            self.flush()

    def flush(self) -> None:
        if self.error is not None or not self._buf:
            return
        try:
            view = memoryview(self._buf)
            try:
                while view:
                    n = os.write(self.fd, view)
                    view = view[n:]
            finally:
                view.release()
        except OSError as exc:
            self._buf.clear()
            self._buf_frames = 0
            self.fail(exc, "spooling")
            return
        self._buf.clear()
        self.spooled += self._buf_frames
        self._buf_frames = 0

    def close(self) -> None:
        self.flush()
        try:
            os.close(self.fd)
        except OSError:
            pass
        t0 = time.monotonic()
        try:  # also after a spool error: what the spool holds still goes into the MF4
            from bevhil.rundir.mf4 import mf4_from_spool  # noqa: PLC0415 (MDF4 only: can.io.mf4 loads asammdf (the optional mf4 extra))

            res = mf4_from_spool(self.part, self.path, trace_columns=self.trace_columns)
            self.written = res["frames"]
            self.trace_written = res["trace_rows"]
        except Exception as exc:  # asammdf missing, disk full, ...: the spool stays
            self.fail(exc, "writing the MF4 from its spool")
        self.seconds_to_write = time.monotonic() - t0
        self.lost = self.received - self.written

    def stats(self) -> dict:
        out = super().stats()
        out.update(spooled=self.spooled, trace_rows=self.trace_rows,
                   trace_written=self.trace_written, spool=self.part.name,
                   seconds_to_write=self.seconds_to_write)
        return out


class RunFiles:
    """Every file of one run, fed with records; see the module docstring."""

    def __init__(self, run_dir: str | os.PathLike, can_logs: Iterable[str], *, period_s: float,
                 trace_columns: Iterable[str], timing_columns: Iterable[str],
                 say_error: Callable[[str], None] | None = None):
        self.can = can
        self.dir = Path(run_dir)
        self.trace_columns = list(trace_columns)
        self._say_error = say_error or (lambda line: None)
        self.events = _EventsSink(self.dir, self._file_failed)
        self.timing = _TimingSink(self.dir, period_s, list(timing_columns), self._file_failed)
        self.trace = _TraceSink(self.dir, self.trace_columns, self._file_failed)

        self.cycles = _BinSink(self.dir, rr.CYCLES_FILE, "cycles", rr.binary_header(
            rr.FORMATS[rr.CYCLES_FILE], rr.CYCLE_COLUMNS, {"period_s": period_s}),
            8 * len(rr.CYCLE_COLUMNS), self._file_failed)
        assert rr.FRAME_DTYPE.names is not None  # a structured dtype
        self.replay_frames = _BinSink(self.dir, rr.FRAMES_FILE, "replay_frames",
                                      rr.binary_header(rr.FORMATS[rr.FRAMES_FILE],
                                                       rr.FRAME_DTYPE.names),
                                      rr.FRAME_DTYPE.itemsize, self._file_failed)
        self.trace_bin = _BinSink(self.dir, rr.TRACE_BIN_FILE, "trace", rr.binary_header(
            rr.FORMATS[rr.TRACE_BIN_FILE], self.trace_columns), 8 * len(self.trace_columns),
            self._file_failed)
        self.cycles_rows = 0
        self.replay_frame_rows = 0
        self.can_logs: list = []
        self.mf4: list[_Mf4Sink] = []
        sink: _Sink
        for name in can_logs:
            if name.lower().endswith(".mf4"):
                sink = _Mf4Sink(self.dir, name, self.trace_columns, self._file_failed)
                self.mf4.append(sink)
            else:
                sink = _CanLogSink(self.dir, name, self._file_failed)
            self.can_logs.append(sink)
        self._py_logs = [s for s in self.can_logs if isinstance(s, _CanLogSink)]
        self.channels: dict[int, object] = {}
        self.frames = 0
        self.trace_rows = 0
        self.timing_rows = 0
        self.clock: tuple[float, float] | None = None
        self.errors: list[dict] = []
        self.own_events = 0
        self.flush()

    # ---- records ----
    def record(self, kind: int, body: bytes | bytearray | memoryview, raw: bytes | bytearray | memoryview) -> bool:
        """Handle one record (``body`` its payload, ``raw`` header + payload); False on
        STOP."""
        if kind == rc.FRAME:
            self.frames += 1
            for s in self.mf4:
                s.add_record(raw, 1)
            if self._py_logs:
                msg = self._message(body)
                for log_sink in self._py_logs:
                    log_sink.add(msg)
        elif kind == rc.ROWS:
            table, rows, cols = rc.ROWS_HEAD.unpack_from(body)
            data = body[rc.ROWS_HEAD.size:rc.ROWS_HEAD.size + 8 * rows * cols]
            if table == rc.T_TIMING:
                self.timing_rows += rows
                self.timing.add(data, rows)
            elif table == rc.T_CYCLES:
                self.cycles_rows += rows
                self.cycles.add(data, rows)
            elif table == rc.T_FRAMES:
                self.replay_frame_rows += rows
                self.replay_frames.add(data, rows)
            else:
                self.trace_bin.add(data, rows)
                self.trace_rows += rows

                self.trace.add_rows(struct.unpack(f"<{rows * cols}d", data), rows, cols)
                for s in self.mf4:
                    s.trace_rows += rows
                    s.add_record(raw, 0)
        elif kind == rc.CHANNEL:
            name = bytes(body[1:]).decode("utf-8", "replace")
            # BLF/ASC store a small channel number: "vcan0" maps to 0; names without a
            # number in 0..254 are left out of the log (python-can would overflow on them)
            n = self.can.util.channel2int(name)
            self.channels[body[0]] = name if n is not None and 0 <= n < 255 else None
            for s in self.mf4:
                s.add_record(raw, 0)
        elif kind == rc.EVENT:
            try:
                ev = json.loads(bytes(body).decode("utf-8"))
            except ValueError:
                ev = {"t": time.time(), "level": "ERROR", "source": "writer",
                      "message": "an unreadable event record"}
            self.events.add_event(ev)
        elif kind == rc.CLOCK:
            self.clock = rc.CLOCK_BODY.unpack_from(body)
            for s in self.mf4:
                s.add_record(raw, 0)
        elif kind == rc.FLUSH:
            self.flush()
        elif kind == rc.STOP:
            return False
        return True

    def _message(self, body):
        ts, arb, flags, ch, n = rc.FRAME_HEAD.unpack_from(body)
        o = rc.FRAME_HEAD.size
        remote = bool(flags & rc.F_REMOTE)
        return self.can.Message(
            timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & rc.F_EXTENDED),
            is_remote_frame=remote, is_error_frame=bool(flags & rc.F_ERROR),
            is_fd=bool(flags & rc.F_FD), bitrate_switch=bool(flags & rc.F_BRS),
            error_state_indicator=bool(flags & rc.F_ESI), is_rx=bool(flags & rc.F_RX),
            dlc=n if remote else None, data=None if remote else bytes(body[o:o + n]),
            channel=self.channels.get(ch), check=False)

    # ---- events and errors ----
    def event(self, level: str, message: str, **extra: Any) -> None:
        """An event of the writer's own (counted apart from the loop's)."""
        ev = {"t": time.time(), "level": level, "source": "writer", "message": message}
        ev.update(extra)
        self.own_events += 1
        self.events.add_event(ev)

    def _file_failed(self, sink: _Sink) -> None:
        err = sink.error
        assert err is not None  # called once the sink has failed
        self.errors.append(err)
        unit = {"frames": "frames", "trace": "rows", "timing": "rows"}.get(sink.stream,
                                                                             "lines")
        text = (f"{error_text(err)} while {err.get('while', 'writing')}: this file stops "
                f"after {sink.written} {unit}; the other files go on")
        self._say_error(text)
        if sink is not self.events:
            self.event("ERROR", text, errno=err["errno"], code=err["code"], file=err["file"])

    # ---- flushing and closing ----
    def sinks(self) -> list:
        return [self.timing, self.trace, self.events, *self.can_logs, *self._replay_sinks()]

    def _replay_sinks(self) -> list:
        return [self.cycles, self.replay_frames, self.trace_bin]

    def flush(self) -> None:
        for s in self.sinks():
            s.flush()

    def close(self) -> None:
        for s in [self.timing, self.trace, *self._replay_sinks(), *self.can_logs, self.events]:
            try:
                s.close()
            except Exception as exc:  # pragma: no cover - every close guards its own I/O
                s.fail(exc, "closing")
        fsync_dir(self.dir)

    def stats(self) -> dict:
        return {"frames": self.frames, "trace_rows": self.trace_rows,
                "timing_rows": self.timing_rows,
                "cycles_rows": self.cycles_rows, "replay_frames_rows": self.replay_frame_rows,
                "events": self.events.received - self.own_events,
                "own_events": self.own_events,
                "clock": self.clock,
                "files": {s.name: s.stats() for s in self.sinks()},
                "errors": list(self.errors)}

    def finish_meta_without_loop(self, reason: str) -> None:
        """The loop's process ended without stopping the recording (killed, crashed): write
        what the writer knows into meta.json (the loop's counts are unknown)."""
        path = self.dir / META_FILE
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError):
            meta = {}
        meta["recording"] = recording_section(meta.get("recording") or {}, None,
                                              self.stats(), state="writer-finished",
                                              note=reason)
        try:
            write_json_atomic(path, meta)
        except OSError as exc:
            self._say_error(f"{META_FILE}: {exc.strerror or exc}: the final part is missing")


def recording_section(start: dict, loop: dict | None, writer: dict | None, *, state: str,
                      note: str | None = None, extra: dict | None = None) -> dict:
    """meta.json ``recording`` from the loop's counts (None if the loop's process died)
    and the writer's (None if it reported nothing); see docs/hil-loop.md."""
    writer = writer or {}
    wfiles = writer.get("files") or {}
    can_logs = list(start.get("can_logs") or ([start["can_log"]] if start.get("can_log")
                                              else []))
    streams: dict[str, dict] = {}
    for st, key in (("frames", "frames"), ("trace", "trace_rows"), ("timing", "timing_rows"),
                    ("events", "events"), ("cycles", "cycles_rows"),
                    ("replay_frames", "replay_frames_rows")):
        lp = (loop or {}).get(st) or {}
        streams[st] = {"offered": lp.get("offered"), "dropped_in_loop": lp.get("dropped"),
                       "queued": lp.get("queued"), "received": writer.get(key),
                       "not_delivered": (lp["queued"] - writer[key])
                       if lp.get("queued") is not None and writer.get(key) is not None
                       else None}
    files: dict[str, dict] = {}

    replay_streams = {rr.CYCLES_FILE: "cycles", rr.FRAMES_FILE: "replay_frames",
                      rr.TRACE_BIN_FILE: "trace"}
    replay_names = [n for n in replay_streams if n in wfiles or (loop or {}).get("cycles")]
    for name in [TIMING_FILE, TRACE_FILE, EVENTS_FILE, *can_logs, *replay_names]:
        w = wfiles.get(name)
        st = ("timing" if name == TIMING_FILE else "trace" if name == TRACE_FILE
              else "events" if name == EVENTS_FILE else replay_streams.get(name, "frames"))
        s = streams[st]
        written = None if w is None else w["written"]
        offered = s["offered"] if s["offered"] is not None else s["received"]
        if st == "events" and offered is not None:
            offered += writer.get("own_events") or 0  # the writer's own events
        entry = {"stream": st, "offered": offered, "dropped_in_loop": s["dropped_in_loop"],
                 "not_delivered": s["not_delivered"],
                 "received": None if w is None else w["received"], "written": written,
                 "lost_in_file": None if w is None else w["lost"] + w["pending"],
                 "missing": None if written is None or offered is None else offered - written,
                 "error": None if w is None else w["error"]}
        if w is not None and w.get("counted_on_disk"):
            entry["counted_on_disk"] = True
        if w is not None and "spooled" in w:
            entry.update(spooled=w["spooled"], spool=w["spool"],
                         trace_rows=w["trace_rows"], trace_written=w["trace_written"],
                         seconds_to_write=w["seconds_to_write"])
        files[name] = entry
    first = files.get(can_logs[0]) if can_logs else None

    def missing(name):
        f = files.get(name) or {}
        return f.get("missing") if f.get("missing") is not None else None

    errors = list(writer.get("errors") or [])
    errors += list((loop or {}).get("errors", []))
    lost = any((f.get("missing") or 0) > 0 for n, f in files.items() if n != EVENTS_FILE)
    out = dict(start)
    out.update({
        "state": state,
        "can_log": can_logs[0] if can_logs else None,
        "can_logs": can_logs,
        "frames_logged": first["written"] if first else None,
        "dropped_frames": missing(can_logs[0]) if can_logs else None,
        "trace_rows": _known(streams["trace"]),
        "trace_dropped_rows": missing(TRACE_FILE),
        "timing_rows": _known(streams["timing"]),
        "timing_dropped_rows": missing(TIMING_FILE),
        "dropped_rows": (missing(TRACE_FILE) or 0) + (missing(TIMING_FILE) or 0),
        "streams": streams,
        "files": files,
        "errors": errors,
        "writer_error": (error_text(errors[0]) if errors and "file" in errors[0]
                         else (errors[0].get("message") if errors else None)),
        "loss": lost or state != "stopped" or loop is None,
        "note": note,
    })
    if extra:
        out.update(extra)
    return out


def _known(stream: dict) -> int:
    """Rows offered by the loop, or (its counts unknown) received by the writer."""
    n: int = stream["offered"] if stream["offered"] is not None else stream["received"]
    return n


def say(line: str, stream: TextIO | None = None) -> None:  # pragma: no cover - helper for the process
    stream = stream or sys.stderr
    try:
        stream.write(line + "\n")
        stream.flush()
    except (OSError, ValueError):
        pass
