"""``BusLink``: one bus of the loop, with its loss, recovery and reopening.

Bus faults (the interface goes down, is deleted, or its transmit queue is full) never stop
the loop. A failed receive, or a send failing with ENETDOWN, ENODEV, ENXIO or EBADF, marks
the bus **lost**: one error is logged, and every :data:`BUS_RETRY_S` the bus is opened
again with the same settings and kernel filters (a deleted interface unbinds a SocketCAN
socket for good). :data:`BUS_OK_SENDS` consecutive successful sends end the loss (one
warning; a lone success while the kernel takes an interface down, or a frame left in the
receive queue, does not). Other send errors (ENOBUFS: the queue is full; python-can's
"Transmit buffer full") are only counted. The counters go to the loop's result
(``bus_errors``, ``tx_errors``, ``tx_errors_by_errno``, ``bus_faults``, ``bus_reopens``,
``bus_reopen_failures``, ``bus_lost_s``).
"""

from __future__ import annotations

import errno
import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Generic, Protocol, TypeVar

if TYPE_CHECKING:  # annotations only: the loop imports this module
    from bevhil.rt.loop import LoopResult

log = logging.getLogger(__name__)

__all__ = ["BusLink", "BUS_RETRY_S", "BUS_OK_SENDS", "LOST_ERRNOS", "errno_of", "errno_name"]

#: Seconds between attempts to open the bus again while it is lost.
BUS_RETRY_S = 0.5
#: Consecutive successful sends that end a bus loss (about 25 ms of status traffic).
BUS_OK_SENDS = 10
#: errno values of a send that mean the interface is gone (down, deleted, socket closed).
LOST_ERRNOS = frozenset((errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF))


class ClosableBus(Protocol):
    """A bus of either kind a link holds (python-can's ``BusABC``, ``rawio.RawSocket``)."""

    def shutdown(self) -> None: ...


B = TypeVar("B", bound=ClosableBus)


def errno_of(exc: BaseException) -> int | None:
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "errno", None)
    if code is None and isinstance(exc.__cause__, OSError):
        code = exc.__cause__.errno
    return code


def errno_name(code: int | None) -> str:
    if code is None:
        return "TX_BUFFER_FULL"  # python-can socketcan: the socket was not writable
    return errno.errorcode.get(code, f"errno {code}")


class BusLink(Generic[B]):
    """The state of one bus: *bus* (python-can or :class:`bevhil.rt.rawio.RawSocket`),
    *reopen* (a zero-argument callable opening it again, or None: wait for the same bus),
    *result* (the loop's :class:`~bevhil.rt.loop.LoopResult`, whose counters it keeps),
    *on_new_bus* (called with the new bus after a reopen), *describe_loss* (the text after
    "bus lost at t = ... s": what the plant does meanwhile)."""

    def __init__(self, bus: B, reopen: Callable[[], B] | None, result: LoopResult, *,
                 name: str | None = None, on_new_bus: Callable[[B], object] | None = None,
                 describe_loss: Callable[[], str] = lambda: ""):
        self.bus = bus
        self.given = bus
        self.reopen = reopen
        self.result = result
        self.name = name or str(getattr(bus, "channel_info", "") or type(bus).__name__)
        self.on_new_bus = on_new_bus
        self.describe_loss = describe_loss
        self.lost = False
        self.lost_at = 0.0
        self.retry_at = math.inf
        self.reopens_this_loss = 0
        self.ok_sends = 0

    # ---- events ----
    def rx_failed(self, code: int | None, exc: BaseException, now: float, what: str = "receive") -> None:
        name = errno_name(code) if code is not None else type(exc).__name__
        be = self.result.bus_errors
        be[name] = be.get(name, 0) + 1
        self._lose(what, exc, now)

    def tx_failed(self, code: int | None, exc: BaseException, now: float, frame: str) -> None:
        res = self.result
        res.tx_errors += 1
        name = errno_name(code)
        by = res.tx_errors_by_errno
        by[name] = by.get(name, 0) + 1
        self.ok_sends = 0
        if code in LOST_ERRNOS:
            self._lose("send", exc, now)
        elif by[name] == 1:
            log.warning("bus %s: send of %s failed: %s; counting further %s failures "
                        "(never fatal)", self.name, frame, exc, name)

    def tx_ok(self, now: float) -> None:
        if self.lost:
            self.ok_sends += 1
            if self.ok_sends >= BUS_OK_SENDS:
                self._back(now)

    def tick(self, now: float, plant_t: float = math.nan) -> None:
        """While lost: open the bus again when due (unless sends work again)."""
        if not self.lost or self.ok_sends or now < self.retry_at or self.reopen is None:
            return
        self.retry_at = now + BUS_RETRY_S
        res = self.result
        try:
            new = self.reopen()
        except Exception as exc:  # BusError/OSError: the interface is still missing
            res.bus_reopen_failures += 1
            log.debug("bus %s: reopen failed: %s", self.name, exc)
            return
        old = self.bus
        self.bus = new
        if self.on_new_bus is not None:
            self.on_new_bus(new)
        res.bus_reopens += 1
        self.reopens_this_loss += 1
        try:  # also the caller's bus: its later shutdown() is then a no-op
            old.shutdown()
        except Exception:  # pragma: no cover - a dead socket may fail to close
            pass
        log.debug("bus %s: reopened (attempt %d)", self.name, self.reopens_this_loss)

    def finish(self, now: float) -> None:
        """At the end of the run: the time lost so far, and close a bus opened here."""
        if self.lost:
            self.result.bus_lost_s += max(0.0, now - self.lost_at)
        if self.bus is not self.given:
            try:
                self.bus.shutdown()
            except Exception as exc:  # pragma: no cover
                log.warning("bus %s: shutdown failed: %s", self.name, exc)

    # ---- state ----
    def _lose(self, what: str, exc: BaseException, now: float) -> None:
        if self.lost:
            return
        self.lost = True
        self.lost_at = now
        self.retry_at = now + BUS_RETRY_S
        self.reopens_this_loss = 0
        self.ok_sends = 0
        self.result.bus_faults += 1
        log.error("bus %s: %s failed: %s; bus lost%s; reopening every %g s", self.name, what,
                  exc, self.describe_loss(), BUS_RETRY_S)

    def _back(self, now: float) -> None:
        self.lost = False
        self.retry_at = math.inf
        lost = max(0.0, now - self.lost_at)
        self.result.bus_lost_s += lost
        log.warning("bus %s: working again after %.3f s (%d reopen(s))%s", self.name, lost,
                    self.reopens_this_loss, self.after_back)

    #: said after "working again" (the loop: how commands are accepted again)
    after_back = ""
