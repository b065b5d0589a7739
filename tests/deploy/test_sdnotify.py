"""sd_notify against a real AF_UNIX datagram socket, and the watchdog pinger under a manual clock."""

from __future__ import annotations

import logging
import math
import os
import time
import tracemalloc

import pytest

from bevhil.rt import sdnotify
from bevhil.rt.sdnotify import LoopStatus, Notifier, WatchdogPinger, parse_notify_address, parse_watchdog_usec


def _notifier(listener, **env) -> Notifier:
    environ = {"NOTIFY_SOCKET": listener.address, **{k: str(v) for k, v in env.items()}}
    return Notifier.from_environment(environ)


# ---- protocol ---------------------------------------------------------------


def test_ready_status_stopping_arrive(notify_listener):
    n = _notifier(notify_listener)
    assert n.enabled
    assert n.ready()
    assert n.status("running: SOC 80.0 %")
    assert n.stopping()
    got = [m.payload for m in notify_listener.drain()]
    assert got == [b"READY=1", b"STATUS=running: SOC 80.0 %", b"STOPPING=1"]
    assert n.sent == 3 and n.failures == 0


def test_datagrams_come_from_our_pid(notify_listener):
    # systemd's NotifyAccess=main accepts only datagrams whose SCM_CREDENTIALS pid is the main pid.
    n = _notifier(notify_listener)
    n.watchdog()
    m = notify_listener.recv()
    assert m is not None and m.payload == b"WATCHDOG=1"
    assert m.pid == os.getpid()


def test_ready_with_status_is_one_datagram(notify_path_listener):
    n = _notifier(notify_path_listener)
    n.ready("running")
    n.stopping("stopping: flushing")
    msgs = notify_path_listener.drain()
    assert [m.fields for m in msgs] == [
        {"READY": "1", "STATUS": "running"},
        {"STOPPING": "1", "STATUS": "stopping: flushing"},
    ]


def test_status_newlines_are_flattened(notify_path_listener):
    # A newline would start a new assignment; STATUS must stay one line.
    n = _notifier(notify_path_listener)
    n.status("a\nREADY=1\r\nb")
    (m,) = notify_path_listener.drain()
    assert m.fields == {"STATUS": "a READY=1  b"}


def test_extend_timeout(notify_path_listener):
    n = _notifier(notify_path_listener)
    assert n.extend_timeout(300.0)
    assert not n.extend_timeout(-1.0)
    assert not n.extend_timeout(math.inf)
    got = [m.payload for m in notify_path_listener.drain()]
    assert got == [b"EXTEND_TIMEOUT_USEC=300000000"]


def test_parse_notify_address():
    assert parse_notify_address("/run/systemd/notify") == b"/run/systemd/notify"
    assert parse_notify_address("@bevhil/x") == b"\0bevhil/x"
    with pytest.raises(ValueError) as exc:
        parse_notify_address("run/notify")
    assert str(exc.value) == (
        "NOTIFY_SOCKET: expected an absolute path or an '@abstract' name, but got 'run/notify'"
    )
    for bad in ("", "@", "vsock:2:1234"):
        with pytest.raises(ValueError):
            parse_notify_address(bad)


def test_no_notify_socket_gives_a_noop_notifier():
    n = Notifier.from_environment({"WATCHDOG_USEC": "1000000"})
    assert not n.enabled
    assert [n.ready(), n.status("x"), n.stopping(), n.watchdog(), n.extend_timeout(5)] == [False] * 5
    assert n.watchdog_usec() is None and n.watchdog_interval() is None
    assert n.sent == 0 and n.failures == 0
    assert not WatchdogPinger(n).enabled


def test_invalid_notify_socket_disables_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="bevhil.rt.sdnotify"):
        n = Notifier.from_environment({"NOTIFY_SOCKET": "relative.sock"})
    assert not n.enabled
    assert "NOTIFY_SOCKET: expected an absolute path" in caplog.text


def test_unset_environment_removes_the_variables(monkeypatch, notify_path_listener):
    monkeypatch.setenv("NOTIFY_SOCKET", notify_path_listener.address)
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    n = Notifier.from_environment(unset_environment=True)
    assert n.enabled and n.watchdog_usec() == 1_000_000
    assert not {"NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"} & set(os.environ)


# ---- failures never raise --------------------------------------------------------


def test_send_failures_are_counted_not_raised(tmp_path, caplog):
    n = Notifier.from_environment({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    assert n.enabled
    with caplog.at_level(logging.WARNING, logger="bevhil.rt.sdnotify"):
        results = [n.watchdog() for _ in range(100)]
    assert results == [False] * 100
    assert n.failures == 100 and n.sent == 0
    assert n.last_errno is not None
    # Logged once, then only counted: the loop must not pay for logging on every cycle.
    assert len([r for r in caplog.records if "send to NOTIFY_SOCKET failed" in r.message]) == 1


def test_full_receiver_queue_does_not_block(notify_path_listener):
    # Nobody reads the listener: the kernel queue fills and sendto would block
    # on a blocking socket. Ours is non-blocking: EAGAIN is counted instead.
    n = _notifier(notify_path_listener)
    t0 = time.monotonic()
    for _ in range(5000):
        n.watchdog()
    assert time.monotonic() - t0 < 2.0
    assert n.failures > 0
    assert n.sent + n.failures == 5000


def test_send_after_close_is_a_noop(notify_path_listener):
    n = _notifier(notify_path_listener)
    n.close()
    assert not n.enabled and not n.ready()


# ---- WATCHDOG_USEC / WATCHDOG_PID --------------------------------------------------


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "3000000"}, 3_000_000),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "4242"}, 3_000_000),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "4243"}, None),  # inherited: not for us
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-5"}, None),
        ({"WATCHDOG_USEC": "3s"}, None),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "me"}, None),
    ],
)
def test_parse_watchdog_usec(env, expected):
    assert parse_watchdog_usec(env, pid=4242) == expected


def test_watchdog_interval_is_half_of_watchdog_usec(notify_path_listener):
    n = _notifier(notify_path_listener, WATCHDOG_USEC=3_000_000, WATCHDOG_PID=os.getpid())
    assert n.watchdog_usec() == 3_000_000
    assert n.watchdog_interval() == 1.5
    other = _notifier(notify_path_listener, WATCHDOG_USEC=3_000_000, WATCHDOG_PID=os.getpid() + 1)
    assert other.watchdog_usec() is None


# ---- WatchdogPinger under a manual clock -------------------------------------------


def test_pinger_pings_at_exactly_half_the_watchdog_timeout(notify_path_listener):
    n = _notifier(notify_path_listener, WATCHDOG_USEC=3_000_000)
    pinger = WatchdogPinger(n)
    assert pinger.enabled
    ping_times = []
    for k in range(10_001):  # a 1 ms loop from t = 0 to t = 10 s
        now = k / 1000.0
        if pinger.tick(now):
            ping_times.append(now)
    assert ping_times == [0.0, 1.5, 3.0, 4.5, 6.0, 7.5, 9.0]
    assert [m.payload for m in notify_path_listener.drain()] == [b"WATCHDOG=1"] * 7
    # The loop stops calling tick (stalled or dead): no more pings arrive.
    assert notify_path_listener.drain(quiet=0.3) == []


def test_pinger_keeps_absolute_deadlines_with_an_odd_cycle():
    n = _FakeNotifier()
    pinger = WatchdogPinger(n, interval=1.5)
    ping_times = [k * 0.007 for k in range(3000) if pinger.tick(k * 0.007)]  # 7 ms cycle, 21 s
    assert len(ping_times) == 14
    for i, t in enumerate(ping_times):
        # each ping at the first cycle on or after its deadline: no drift accumulates
        assert 1.5 * i <= t + 1e-9 < 1.5 * i + 0.007


def test_pinger_after_a_stall_resumes_without_a_burst():
    n = _FakeNotifier()
    pinger = WatchdogPinger(n, interval=1.5)
    times = [0.0, 1.0, 1.5, 2.0, 7.2, 7.3, 8.0, 8.7, 9.0]
    pinged = [t for t in times if pinger.tick(t)]
    # stalled from 2.0 to 7.2: one ping on return (not three catch-up pings), then every 1.5 s
    assert pinged == [0.0, 1.5, 7.2, 8.7]


def test_pinger_disabled_without_watchdog(notify_path_listener):
    pinger = WatchdogPinger(_notifier(notify_path_listener))  # NOTIFY_SOCKET but no WATCHDOG_USEC
    assert not pinger.enabled
    assert not any(pinger.tick(k * 0.1) for k in range(100))
    assert notify_path_listener.drain() == []


def test_pinger_rejects_a_bad_interval():
    with pytest.raises(ValueError) as exc:
        WatchdogPinger(_FakeNotifier(), interval=0.0)
    assert str(exc.value) == "watchdog interval: expected a positive number of seconds, but got 0.0"


def test_pinger_tick_allocates_nothing_and_calls_nothing_when_not_due():
    n = _FakeNotifier()
    pinger = WatchdogPinger(n, interval=1.5)
    pinger.tick(0.0)
    nows = [0.001 * k for k in range(1, 1000)]  # preallocated: the clock's floats are the caller's
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for now in nows:
            pinger.tick(now)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    filt = [tracemalloc.Filter(True, sdnotify.__file__)]
    grown = [
        s for s in after.filter_traces(filt).compare_to(before.filter_traces(filt), "lineno") if s.size_diff > 0
    ]
    assert grown == []
    assert n.calls == 1  # only the first tick pinged


# ---- LoopStatus --------------------------------------------------------------------


def test_loop_status_is_rate_limited(notify_path_listener):
    n = _notifier(notify_path_listener)
    status = LoopStatus(n, period=1.0)
    for k in range(5000):  # 1 ms loop for 5 s
        status.tick(k / 1000.0, "running", 0.7321, 0.000412, 3)
    msgs = notify_path_listener.drain()
    assert len(msgs) == 5 == status.updates
    assert msgs[0].payload == b"STATUS=running: SOC 73.2 %, late max 0.412 ms, overruns 3"


def test_loop_status_disabled_notifier_does_nothing():
    status = LoopStatus(Notifier.disabled())
    assert not status.tick(0.0, "running", 0.5, 0.0)
    assert status.updates == 0


class _FakeNotifier:
    enabled = True

    def __init__(self):
        self.calls = 0

    def watchdog_interval(self):
        return None

    def watchdog(self):
        self.calls += 1
        return True
