"""systemd service notification (``sd_notify``), written to the protocol.

No dependency on python-systemd or libsystemd: the protocol is one datagram of
newline-separated ``KEY=VALUE`` assignments sent to the ``AF_UNIX``
``SOCK_DGRAM`` socket named by ``$NOTIFY_SOCKET`` (see ``sd_notify(3)``):

* a name starting with ``/`` is a filesystem socket;
* a name starting with ``@`` is an abstract socket (the ``@`` becomes a NUL byte).

Everything here is safe to call from the real-time loop: the socket is opened
once, non-blocking, and a failed send is counted (:attr:`Notifier.failures`),
logged once, and never raised. Without ``$NOTIFY_SOCKET`` (run by hand, in
tests, in CI) :meth:`Notifier.from_environment` returns a disabled notifier
whose methods do nothing and make no system call.

Intended use by the real-time loop::

    notifier = Notifier.from_environment()
    notifier.extend_timeout(300.0)          # numba compile may take a while
    warm_up()                                # compile kernels, open the bus
    notifier.ready("running")
    pinger = WatchdogPinger(notifier)        # half of WatchdogSec=, or disabled
    status = LoopStatus(notifier, period=1.0)
    while running:
        now = clock()                        # the loop's own monotonic clock
        step(now)
        pinger.tick(now)                     # pings only when due
        status.tick(now, "running", soc, late_max_s, overruns)
    notifier.stopping()

The watchdog pings come from the loop itself, never from a helper thread, so a
stalled loop stops pinging and systemd (``WatchdogSec=``) kills and restarts it.
"""

from __future__ import annotations

import logging
import math
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)

__all__ = [
    "LoopStatus",
    "Notifier",
    "WatchdogPinger",
    "parse_notify_address",
    "parse_watchdog_usec",
]

_READY = b"READY=1"
_STOPPING = b"STOPPING=1"
_WATCHDOG = b"WATCHDOG=1"


def parse_notify_address(value: str) -> bytes:
    """Turn a ``$NOTIFY_SOCKET`` value into an ``AF_UNIX`` address for ``sendto``.

    ``/run/systemd/notify`` -> ``b"/run/systemd/notify"``;
    ``@foo`` -> ``b"\\0foo"`` (abstract namespace).

    Raises :class:`ValueError` for anything else (an empty name, a relative
    path, or a ``vsock:`` address, which only newer systemd uses for VMs).
    """
    if len(value) > 1 and value[0] == "@":
        return b"\0" + os.fsencode(value[1:])
    if value.startswith("/"):
        return os.fsencode(value)
    raise ValueError(
        f"NOTIFY_SOCKET: expected an absolute path or an '@abstract' name, but got {value!r}"
    )


def parse_watchdog_usec(environ: Mapping[str, str], pid: int) -> int | None:
    """The watchdog timeout in microseconds that systemd asks *this* process to honour.

    Reads ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID`` as ``sd_watchdog_enabled(3)``
    does: returns None when no watchdog is set, when ``$WATCHDOG_PID`` names
    another process (the variables were inherited from a parent), or when the
    values are not positive integers (logged as a warning).
    """
    raw = environ.get("WATCHDOG_USEC")
    if raw is None or raw == "":
        return None
    try:
        usec = int(raw, 10)
    except ValueError:
        log.warning("WATCHDOG_USEC: expected a positive integer, but got %r; watchdog off", raw)
        return None
    if usec <= 0:
        log.warning("WATCHDOG_USEC: expected a positive integer, but got %r; watchdog off", raw)
        return None
    raw_pid = environ.get("WATCHDOG_PID")
    if raw_pid is not None and raw_pid != "":
        try:
            wd_pid = int(raw_pid, 10)
        except ValueError:
            log.warning("WATCHDOG_PID: expected a process id, but got %r; watchdog off", raw_pid)
            return None
        if wd_pid != pid:
            log.debug("WATCHDOG_PID=%d is not our pid %d; watchdog not for us", wd_pid, pid)
            return None
    return usec


class Notifier:
    """Sends service state to systemd; a no-op when not run under systemd.

    Every method returns True if a datagram was sent, False if the notifier is
    disabled or the send failed. Failures are counted in :attr:`failures`
    (the first one is logged as a warning, later ones are only counted, so the
    real-time loop never blocks on logging because the notify socket vanished).
    """

    __slots__ = ("_address", "_sock", "_watchdog_usec", "failures", "sent", "last_errno")

    def __init__(self, address: bytes | None, *, watchdog_usec: int | None = None) -> None:
        """Open a notifier for ``address`` (from :func:`parse_notify_address`).

        ``address=None`` makes a disabled notifier. ``watchdog_usec`` is the
        timeout from :func:`parse_watchdog_usec`, or None.
        """
        self._address = address
        self._watchdog_usec = watchdog_usec
        self.failures = 0
        self.sent = 0
        self.last_errno: int | None = None
        self._sock: socket.socket | None = None
        if address is not None:
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock.setblocking(False)
            except OSError as exc:
                log.warning("sd_notify: cannot open an AF_UNIX datagram socket (%s); disabled", exc)
                self.failures += 1
                self.last_errno = exc.errno
            else:
                self._sock = sock

    @classmethod
    def from_environment(
        cls,
        environ: Mapping[str, str] | None = None,
        *,
        pid: int | None = None,
        unset_environment: bool = False,
    ) -> Notifier:
        """Build a notifier from ``$NOTIFY_SOCKET``, ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID``.

        Returns a disabled notifier when ``$NOTIFY_SOCKET`` is unset or invalid
        (an invalid one is logged). With ``unset_environment=True`` the three
        variables are removed from ``os.environ`` (only when ``environ`` is
        None) so that child processes do not notify on our behalf.
        """
        env = os.environ if environ is None else environ
        pid = os.getpid() if pid is None else pid
        raw = env.get("NOTIFY_SOCKET")
        address: bytes | None = None
        if raw:
            try:
                address = parse_notify_address(raw)
            except ValueError as exc:
                log.warning("%s; sd_notify disabled", exc)
        usec = parse_watchdog_usec(env, pid) if address is not None else None
        if unset_environment and environ is None:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)
        return cls(address, watchdog_usec=usec)

    @classmethod
    def disabled(cls) -> Notifier:
        """A notifier that does nothing (for tests and hand-started runs)."""
        return cls(None)

    @property
    def enabled(self) -> bool:
        """True when datagrams are actually sent to systemd."""
        return self._sock is not None

    def watchdog_usec(self) -> int | None:
        """``WatchdogSec=`` in microseconds as systemd passed it, or None if off."""
        return self._watchdog_usec if self.enabled else None

    def watchdog_interval(self) -> float | None:
        """Seconds between keep-alive pings: half of ``WatchdogSec=`` (None if off)."""
        usec = self.watchdog_usec()
        return None if usec is None else usec / 2e6

    def send(self, payload: bytes) -> bool:
        """Send one raw datagram (``b"KEY=VALUE\\nKEY=VALUE"``); never raises."""
        sock = self._sock
        if sock is None:
            return False
        assert self._address is not None  # a socket is opened for an address only
        try:
            sock.sendto(payload, self._address)
        except OSError as exc:
            self.failures += 1
            self.last_errno = exc.errno
            if self.failures == 1:
                log.warning("sd_notify: send to NOTIFY_SOCKET failed (%s); counting further failures", exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``: start-up is finished (Type=notify leaves 'activating')."""
        if self._sock is None:
            return False
        if status is None:
            return self.send(_READY)
        return self.send(_READY + b"\n" + _status_bytes(status))

    def status(self, text: str) -> bool:
        """``STATUS=text``: one line shown by ``systemctl status`` (newlines are flattened)."""
        if self._sock is None:
            return False
        return self.send(_status_bytes(text))

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown has begun (send it on SIGTERM before flushing)."""
        if self._sock is None:
            return False
        if status is None:
            return self.send(_STOPPING)
        return self.send(_STOPPING + b"\n" + _status_bytes(status))

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: one keep-alive ping. Prefer :class:`WatchdogPinger` in the loop."""
        return self.send(_WATCHDOG) if self._sock is not None else False

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC``: ask for ``seconds`` more from now to finish starting or stopping.

        Useful before the numba compile on a cold cache. Systemd only honours it
        while the unit is starting/stopping; it must be re-sent before it runs out.
        """
        if self._sock is None:
            return False
        if not (seconds > 0 and math.isfinite(seconds)):
            log.warning("EXTEND_TIMEOUT_USEC: expected a positive finite number of seconds, but got %r", seconds)
            return False
        return self.send(b"EXTEND_TIMEOUT_USEC=%d" % int(seconds * 1e6))

    def close(self) -> None:
        """Close the socket; the notifier is disabled afterwards."""
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __repr__(self) -> str:
        addr = None if self._address is None else self._address.replace(b"\0", b"@", 1)
        return (
            f"Notifier(address={addr!r}, enabled={self.enabled}, "
            f"watchdog_usec={self._watchdog_usec}, sent={self.sent}, failures={self.failures})"
        )


def _status_bytes(text: str) -> bytes:
    flat = text.replace("\r", " ").replace("\n", " ")
    return b"STATUS=" + flat.encode("utf-8", "replace")


class WatchdogPinger:
    """Sends ``WATCHDOG=1`` from the real-time loop at half of ``WatchdogSec=``.

    Call :meth:`tick` once per loop cycle with the loop's current monotonic
    time in seconds (the clock is the caller's, so a manual clock works in
    tests). When no ping is due, ``tick`` is one float comparison: no
    allocation and no system call. The first call pings at once; later pings
    keep absolute deadlines (``due += interval``), and after a stall the
    schedule restarts from ``now`` instead of sending a burst of catch-up pings.

    Disabled (``tick`` always returns False) when the notifier is disabled or
    systemd set no watchdog; ``interval`` overrides the half-timeout.
    """

    __slots__ = ("_notifier", "_interval", "_due", "pings")

    def __init__(self, notifier: Notifier, interval: float | None = None) -> None:
        if interval is None:
            interval = notifier.watchdog_interval()
        elif not (interval > 0 and math.isfinite(interval)):
            raise ValueError(f"watchdog interval: expected a positive number of seconds, but got {interval!r}")
        self._notifier = notifier
        self._interval = interval
        self.pings = 0
        # -inf: the first tick pings; +inf: never due (disabled).
        self._due = -math.inf if (interval is not None and notifier.enabled) else math.inf

    @property
    def enabled(self) -> bool:
        return self._due != math.inf

    def tick(self, now: float) -> bool:
        """Ping if due at ``now`` (seconds, monotonic); True if a ping was sent."""
        if now < self._due:
            return False
        assert self._interval is not None  # due only with an interval
        due = self._due + self._interval
        self._due = due if due > now else now + self._interval
        self.pings += 1
        return self._notifier.watchdog()


class LoopStatus:
    """Rate-limited ``STATUS=`` line for the loop (at most once per ``period`` seconds).

    :meth:`tick` formats and sends only when due, so calling it every cycle
    costs one comparison otherwise. The text reads e.g.
    ``running: SOC 73.2 %, late max 0.412 ms, overruns 0``.
    """

    __slots__ = ("_notifier", "_period", "_due", "updates")

    def __init__(self, notifier: Notifier, period: float = 1.0) -> None:
        if not (period > 0 and math.isfinite(period)):
            raise ValueError(f"status period: expected a positive number of seconds, but got {period!r}")
        self._notifier = notifier
        self._period = period
        self._due = -math.inf if notifier.enabled else math.inf
        self.updates = 0

    def due(self, now: float) -> bool:
        """True if a status line would be sent at ``now``."""
        return now >= self._due

    def send(self, now: float, text: str) -> bool:
        """Send ``text`` now if due (for callers that build their own line)."""
        if now < self._due:
            return False
        due = self._due + self._period
        self._due = due if due > now else now + self._period
        self.updates += 1
        return self._notifier.status(text)

    def tick(
        self,
        now: float,
        state: str,
        soc: float,
        late_max_s: float,
        overruns: int = 0,
    ) -> bool:
        """Send ``"<state>: SOC <soc*100> %, late max <ms> ms, overruns <n>"`` if due.

        ``soc`` is a fraction 0..1, ``late_max_s`` the worst lateness in the
        last period in seconds.
        """
        if now < self._due:
            return False
        return self.send(
            now,
            f"{state}: SOC {soc * 100.0:.1f} %, late max {late_max_s * 1e3:.3f} ms, overruns {overruns}",
        )
