"""The recorder's writer process: the byte records it reads and its ``main``.

The loop's process only packs records into a byte buffer and writes it to a pipe now and
then (:class:`bevhil.rt.recorder.Recorder`); this process turns them into the run
directory's files: python-can's log writers and the trace's CSV formatting are Python,
and in the loop's process they would hold the GIL the loop needs.

A record is a 5-byte header ``<BI`` (kind, payload length) and its payload:

``FRAME``    ``<dIBBB`` timestamp (s), arbitration id, flags (``F_*``), channel index,
             data length; then the data bytes
``CHANNEL``  ``<B`` index, then the channel name (UTF-8): names later frames refer to
``ROWS``     ``<BII`` table (``T_TRACE``, ``T_TIMING``), rows, columns; then the rows as
             little-endian float64
``FLUSH``    flush every file now
``STOP``     close everything and exit (end of file does the same: the loop's process
             died, and every record already sent is still written)

Run as ``python -m bevhil.rt.logwriter FD RUN_DIR CAN_LOG FLUSH_S``; it reports
``ok`` (files open) or ``error: ...`` as one line on stdout, ``done frames=N`` when it has
closed the files, and ignores SIGINT and SIGTERM
(the loop's process ends it, after draining, with ``STOP``).
"""

from __future__ import annotations

import os
import select
import signal
import struct
import sys
import time

HEAD = struct.Struct("<BI")
FRAME = 1
CHANNEL = 2
ROWS = 3
FLUSH = 4
STOP = 5

FRAME_HEAD = struct.Struct("<dIBBB")
ROWS_HEAD = struct.Struct("<BII")
T_TRACE = 0
T_TIMING = 1

F_EXTENDED = 1
F_REMOTE = 2
F_ERROR = 4
F_FD = 8
F_BRS = 16
F_ESI = 32
F_RX = 64


def pack_frame(msg, channel_index: int) -> bytes:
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


def pack_rows(table: int, arr) -> bytes:
    """A ``ROWS`` record for a (rows x cols) float64 array."""
    rows, cols = arr.shape
    body = ROWS_HEAD.pack(table, rows, cols) + arr.astype("<f8", copy=False).tobytes()
    return HEAD.pack(ROWS, len(body)) + body


def pack_simple(kind: int) -> bytes:
    return HEAD.pack(kind, 0)


# ---- the process ----
class _Writer:
    def __init__(self, run_dir: str, can_log: str):
        import can  # here, not at the top: pack_* serve the loop's process without it

        self.can = can
        self.logger = can.Logger(os.path.join(run_dir, can_log))
        # the loop's process created both with their headers
        self.trace = open(os.path.join(run_dir, "trace.csv"), "a", newline="")
        self.timing = open(os.path.join(run_dir, "timing.bin"), "ab")
        self.channels: dict[int, object] = {}
        self.frames = 0
        self.flush()

    def record(self, kind: int, body: memoryview) -> bool:
        """Handle one record; False on STOP."""
        if kind == FRAME:
            ts, arb, flags, ch, n = FRAME_HEAD.unpack_from(body)
            o = FRAME_HEAD.size
            remote = bool(flags & F_REMOTE)
            msg = self.can.Message(
                timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & F_EXTENDED),
                is_remote_frame=remote, is_error_frame=bool(flags & F_ERROR),
                is_fd=bool(flags & F_FD), bitrate_switch=bool(flags & F_BRS),
                error_state_indicator=bool(flags & F_ESI), is_rx=bool(flags & F_RX),
                dlc=n if remote else None, data=None if remote else bytes(body[o:o + n]),
                channel=self.channels.get(ch), check=False)
            self.logger.on_message_received(msg)
            self.frames += 1
        elif kind == CHANNEL:
            name = bytes(body[1:]).decode("utf-8")
            # BLF/ASC store a small channel number: "vcan0" maps to 0; names without a
            # number in 0..254 are left out of the log (python-can would overflow on them)
            n = self.can.util.channel2int(name)
            self.channels[body[0]] = name if n is not None and 0 <= n < 255 else None
        elif kind == ROWS:
            table, rows, cols = ROWS_HEAD.unpack_from(body)
            raw = body[ROWS_HEAD.size:ROWS_HEAD.size + 8 * rows * cols]
            if table == T_TIMING:
                self.timing.write(raw)
            else:
                vals = struct.unpack(f"<{rows * cols}d", raw)
                fh = self.trace
                for r in range(rows):
                    fh.write(",".join(f"{v:.10g}" for v in vals[r * cols:(r + 1) * cols]) + "\n")
        elif kind == FLUSH:
            self.flush()
        elif kind == STOP:
            return False
        return True

    def flush(self) -> None:
        lg = self.logger
        flush = getattr(lg, "_flush", None)  # BLF keeps a compressed container in memory
        if flush is not None:
            flush()
        fh = getattr(lg, "file", None)
        if fh is not None and not fh.closed:
            fh.flush()
        self.trace.flush()
        self.timing.flush()

    def close(self) -> None:
        self.logger.stop()
        self.trace.close()
        self.timing.close()


def serve(fd: int, writer: _Writer, flush_interval_s: float) -> None:
    """Read records from ``fd`` until STOP or end of file; flush at least every interval."""
    buf = bytearray()
    last_flush = time.monotonic()
    hs = HEAD.size
    while True:
        ready, _, _ = select.select([fd], [], [], flush_interval_s)
        if ready:
            chunk = os.read(fd, 1 << 20)
            if not chunk:
                return  # the loop's process is gone: write what came, close
            buf += chunk
            mv = memoryview(buf)
            o = 0
            try:
                while len(buf) - o >= hs:
                    kind, n = HEAD.unpack_from(mv, o)
                    if len(buf) - o - hs < n:
                        break
                    if not writer.record(kind, mv[o + hs:o + hs + n]):
                        return
                    o += hs + n
            finally:
                mv.release()
            del buf[:o]
        if time.monotonic() - last_flush >= flush_interval_s:
            writer.flush()
            last_flush = time.monotonic()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    fd, run_dir, can_log, flush_s = int(argv[0]), argv[1], argv[2], float(argv[3])
    try:
        writer = _Writer(run_dir, can_log)
    except Exception as exc:  # unknown suffix, unwritable directory, ...
        _say(f"error: {type(exc).__name__}: {exc}")
        return 2
    _say("ok")
    try:
        serve(fd, writer, flush_s)
    finally:
        writer.close()
        _say(f"done frames={writer.frames}")
    return 0


def _say(line: str) -> None:
    """One status line to the loop's process (this process's stdout is that pipe)."""
    sys.stdout.write(line.replace("\n", " ") + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
