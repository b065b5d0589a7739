"""The recorder's writer process: reads the loop's records from a pipe and writes the run
directory's files (:class:`bevhil.rundir.writer.RunFiles`).

The loop's process only packs records into a byte buffer and writes it to a pipe now and
then (:class:`bevhil.rt.recorder.Recorder`); this process turns them into files: python-can's
log writers and the trace's CSV formatting are Python, and in the loop's process they would
hold the GIL the loop needs. The record format is :mod:`bevhil.rundir.records` (its names
are re-exported here: ``HEAD``, ``FRAME_HEAD``, ``pack_frame``, ...).

Run as ``python -m bevhil.rt.logwriter FD CONFIG_JSON``. CONFIG_JSON: ``dir``, ``can_logs``,
``period_s``, ``flush_interval_s``, ``trace_columns``, ``timing_columns``. On stdout (a
pipe to the loop's process, non-blocking: a line that does not fit is left out) it says
``ok`` once the files are open (or ``error: ...``), ``stats {json}`` after every flush and
``done {json}`` when every file is closed. It ignores SIGINT, SIGTERM, SIGHUP and SIGABRT:
a Ctrl-C, a ``systemctl stop`` or a watchdog timeout (KillMode=control-group signals every
process) or a dropped SSH session must not cut the files short; the loop's process ends it
with ``STOP`` after draining, or by closing the pipe (end of file: it died, and every record
already sent is still written; the writer then writes the final part of meta.json itself).
"""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import time
from collections.abc import Callable

from bevhil.rundir.records import (  # noqa: F401
    CHANNEL,
    CLOCK,
    EVENT,
    F_BRS,
    F_ERROR,
    F_ESI,
    F_EXTENDED,
    F_FD,
    F_REMOTE,
    F_RX,
    FLUSH,
    FRAME,
    FRAME_HEAD,
    HEAD,
    ROWS,
    ROWS_HEAD,
    STOP,
    T_TIMING,
    T_TRACE,
    pack_channel,
    pack_clock,
    pack_event,
    pack_frame,
    pack_rows,
    pack_simple,
    rows_head,
)
from bevhil.rundir.writer import RunFiles

READ_BYTES = 1 << 20


def serve(fd: int, files: RunFiles, flush_interval_s: float,
          report: Callable[[], object] | None = None) -> bool:
    """Read records from ``fd`` until STOP (True) or end of file (False); flush at least
    every interval, and call ``report()`` after each flush."""
    buf = bytearray()
    last_flush = time.monotonic()
    hs = HEAD.size
    stopped = False
    while not stopped:
        ready, _, _ = select.select([fd], [], [], flush_interval_s)
        flushed = False
        if ready:
            try:
                chunk = os.read(fd, READ_BYTES)
            except OSError:
                chunk = b""
            if not chunk:
                return False  # the loop's process is gone: write what came, close
            buf += chunk
            mv = memoryview(buf)
            o = 0
            try:
                while len(buf) - o >= hs:
                    kind, n = HEAD.unpack_from(mv, o)
                    if len(buf) - o - hs < n:
                        break
                    if kind == FLUSH:
                        flushed = True
                    with mv[o + hs:o + hs + n] as body, mv[o:o + hs + n] as raw:
                        more = files.record(kind, body, raw)
                    o += hs + n
                    if not more:
                        stopped = True
                        break
            finally:
                mv.release()
            del buf[:o]
        if flushed or time.monotonic() - last_flush >= flush_interval_s:
            if not flushed:
                files.flush()
            last_flush = time.monotonic()
            if report is not None:
                report()
    return True


class _Status:
    """The status lines to the loop's process (stdout, a non-blocking pipe)."""

    def __init__(self):
        self.fd = sys.stdout.fileno()
        self.gone = False

    def say(self, line: str, block: bool = False) -> None:
        if self.gone:
            return
        data = (line.replace("\n", " ") + "\n").encode("utf-8")
        try:
            os.set_blocking(self.fd, block)
            try:
                n = os.write(self.fd, data)
            except BlockingIOError:
                return  # the loop's process reads them at its flush interval: skip this one
            if n < len(data):  # never half a line: the rest, waiting for room
                os.set_blocking(self.fd, True)
                data = data[n:]
                while data:
                    data = data[os.write(self.fd, data):]
        except OSError:  # its process is gone
            self.gone = True


def _stderr(line: str) -> None:
    try:
        os.write(2, f"bevhil recorder: {line}\n".encode("utf-8", "replace"))
    except OSError:  # a terminal that hung up
        pass


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # SIGABRT: the unit's watchdog signal, which KillMode=control-group sends to every
    # process; the loop's process dies of it, this one finishes the files
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGABRT):
        signal.signal(sig, signal.SIG_IGN)
    fd, cfg = int(argv[0]), json.loads(argv[1])
    status = _Status()

    try:
        files = RunFiles(cfg["dir"], cfg["can_logs"], period_s=cfg["period_s"],
                         trace_columns=cfg["trace_columns"],
                         timing_columns=cfg["timing_columns"], say_error=_stderr)
    except Exception as exc:  # unknown suffix, unwritable directory, a file already there
        status.say(f"error: {type(exc).__name__}: {exc}", block=True)
        return 2
    status.say("ok", block=True)

    def report():
        status.say("stats " + json.dumps(files.stats(), default=str))

    stopped = False
    try:
        stopped = serve(fd, files, float(cfg["flush_interval_s"]), report)
    finally:
        files.close()
        if not stopped:
            files.finish_meta_without_loop(
                "the loop's process ended without stopping the recording (killed or "
                "crashed): the writer wrote every record it had received; the loop's "
                "counts are unknown")
        status.say("done " + json.dumps(files.stats(), default=str), block=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
