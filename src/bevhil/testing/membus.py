"""An in-memory python-can bus: the loop (or any python-can code) without an interface.

:class:`MemoryBus` receives what was put into it, in order, and counts (and keeps) what is
sent on it. Under a :class:`bevhil.rt.clock.ManualClock` a ``HilLoop`` on it runs
deterministically: the tests drive it so, and the benchmarks measure it so.

This module imports python-can and the standard library only: the benchmarks load it by
its file path to run it against older trees of bevhil too.
"""

from __future__ import annotations

import collections
import queue
from collections.abc import Callable
from typing import Any

import can

__all__ = ["MemoryBus"]


class MemoryBus(can.BusABC):
    """A python-can bus in memory.

    Received: :meth:`put` (a ``can.Message``) or :meth:`inject` (id and data) queue a frame;
    ``recv`` returns them in order, and None when none is left: at once, or with
    ``blocking=True`` after waiting up to its timeout as python-can's buses do (the
    bridge's receive thread waits in it; frames may then be put from any thread).
    Sent: ``sent_count`` counts every frame; ``sent`` keeps them, unless
    ``keep_sent=False`` (a long benchmark). Never fails a send.
    """

    def __init__(self, *, blocking: bool = False, keep_sent: bool = True,
                 channel_info: str = "memory") -> None:
        super().__init__(channel=channel_info)
        self.channel_info = channel_info
        self.blocking = blocking
        self.keep_sent = keep_sent
        #: frames to receive: a deque, or a ``queue.SimpleQueue`` when blocking
        self.rx: collections.deque[can.Message] | queue.SimpleQueue[can.Message]
        #: queue one received frame
        self.put: Callable[[can.Message], None]
        if blocking:
            self.rx = queue.SimpleQueue()
            self.put = self.rx.put
        else:
            self.rx = collections.deque()
            self.put = self.rx.append
        self.sent_count = 0
        self.sent: list[can.Message] = []

    def inject(self, arbitration_id: int, data: bytes, dlc: int | None = None,
               **kw: Any) -> None:
        """Queue a received standard-id frame (*dlc*: default ``len(data)``; not checked)."""
        self.put(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False,
                             dlc=len(data) if dlc is None else dlc, check=False, **kw))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        rx = self.rx
        if isinstance(rx, collections.deque):
            return (rx.popleft() if rx else None), True
        try:
            return rx.get(timeout=timeout), True
        except queue.Empty:
            return None, True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent_count += 1
        if self.keep_sent:
            self.sent.append(msg)
