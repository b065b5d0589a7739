"""``SeqpacketBus``: a python-can bus over one end of an ``AF_UNIX`` ``SOCK_SEQPACKET`` pair.

Each record is a ``struct can_frame`` (16 bytes) or ``struct canfd_frame`` (72 bytes), the
layout of a raw ``AF_CAN`` socket: the other end can be the plant's raw fast path
(:class:`bevhil.rt.rawio.RawSocket`), so a python-can node (the reference ECU, a test)
talks to the compiled loop with no CAN in the kernel. ``bevhil demo`` uses it for its
embedded default (two nodes in one process, the plant on the raw path). A pair has two
ends: one peer, no broadcast to a third node.
"""

from __future__ import annotations

import select
import socket
import struct
import time
from typing import Any

import can

from bevhil.rt.rawio import CAN_MTU, CANFD_MTU, pack_frame, unpack_frame

__all__ = ["SeqpacketBus", "socket_pair"]


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """A connected ``AF_UNIX`` ``SOCK_SEQPACKET`` pair (record boundaries kept)."""
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)


class SeqpacketBus(can.BusABC):
    """python-can's interface to *sock*, one end of a :func:`socket_pair`.

    ``send`` writes one record (blocking up to *timeout*, then ``can.CanOperationError``);
    received records get the receive time (``time.time()``) as timestamp. A record of
    another size than 16 or 72 bytes is an error naming both.
    """

    def __init__(self, sock: socket.socket, channel: str = "seqpacket", **kwargs: Any):
        self._sock = sock
        self.channel_info = f"AF_UNIX SOCK_SEQPACKET {channel}"
        self._closed = False
        super().__init__(channel=channel, **kwargs)
        self.channel = channel

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        rec = pack_frame(msg.arbitration_id, bytes(msg.data), extended=msg.is_extended_id,
                         fd=msg.is_fd, brs=msg.bitrate_switch, rtr=msg.is_remote_frame)
        try:
            if timeout is not None:
                _, w, _ = select.select([], [self._sock], [], timeout)
                if not w:
                    raise can.CanOperationError(
                        f"{self.channel_info}: expected to send within {timeout} s, but the "
                        f"peer's receive queue stayed full")
            self._sock.send(rec)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: send failed: {exc}",
                                        exc.errno) from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            r, _, _ = select.select([self._sock], [], [], timeout)
            if not r:
                return None, False
            rec = self._sock.recv(CANFD_MTU + 1)
        except OSError as exc:
            raise can.CanOperationError(f"{self.channel_info}: receive failed: {exc}",
                                        exc.errno) from exc
        if not rec:  # the peer closed its end
            raise can.CanOperationError(f"{self.channel_info}: expected a frame, but the "
                                        f"peer closed its end")
        if len(rec) not in (CAN_MTU, CANFD_MTU):
            raise can.CanOperationError(f"{self.channel_info}: expected a record of {CAN_MTU} "
                                        f"or {CANFD_MTU} bytes, but got {len(rec)}")
        fid, ext, fd, data = unpack_frame(rec)
        cid = struct.unpack_from("=I", rec)[0]
        msg = can.Message(timestamp=time.time(), arbitration_id=fid, is_extended_id=ext,
                          is_remote_frame=bool(cid & 0x40000000),
                          is_error_frame=bool(cid & 0x20000000), is_fd=fd,
                          bitrate_switch=fd and bool(rec[5] & 0x01), data=data,
                          dlc=len(data), channel=self.channel, is_rx=True)
        return msg, False

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        self._sock.close()
