"""Fixtures for deployment tests: a real sd_notify receiver socket.

``NotifyListener`` plays systemd's part of the protocol: it binds an AF_UNIX
datagram socket (a filesystem path in tmp_path, or an abstract name), turns
on SO_PASSCRED so each datagram carries the sender's pid (what systemd checks
for NotifyAccess=main), and collects datagrams on a background thread with
their arrival time on time.monotonic().
"""

from __future__ import annotations

import dataclasses
import os
import socket
import struct
import tempfile
import threading
import time
import uuid
from pathlib import Path

import pytest

_UCRED = struct.Struct("iII")  # struct ucred: pid_t pid; uid_t uid; gid_t gid


@dataclasses.dataclass(frozen=True)
class Message:
    t: float  # time.monotonic() at arrival
    pid: int | None  # sender pid from SCM_CREDENTIALS
    payload: bytes

    @property
    def fields(self) -> dict[str, str]:
        out = {}
        for line in self.payload.decode("utf-8").split("\n"):
            key, sep, value = line.partition("=")
            assert sep, f"notify datagram line: expected KEY=VALUE, but got {line!r}"
            out[key] = value
        return out


class NotifyListener:
    def __init__(self, address: str, bind_to: bytes | str) -> None:
        self.address = address  # the NOTIFY_SOCKET value
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.sock.bind(bind_to)
        self.sock.settimeout(0.05)
        self.messages: list[Message] = []
        self._cond = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None

    # -- synchronous use (in-process tests) --
    def recv(self, timeout: float = 1.0) -> Message | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                data, anc, _flags, _addr = self.sock.recvmsg(4096, socket.CMSG_SPACE(_UCRED.size))
            except TimeoutError:
                continue
            pid = None
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = _UCRED.unpack(cdata[: _UCRED.size])[0]
            return Message(time.monotonic(), pid, data)
        return None

    def drain(self, quiet: float = 0.1) -> list[Message]:
        out = []
        while (m := self.recv(quiet)) is not None:
            out.append(m)
        return out

    # -- background collection (child-process tests) --
    def start(self) -> NotifyListener:
        self._thread = threading.Thread(target=self._run, name="notify-listener", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop:
            m = self.recv(0.05)
            if m is not None:
                with self._cond:
                    self.messages.append(m)
                    self._cond.notify_all()

    def wait_for(self, key: str, value: str | None = None, timeout: float = 10.0, after: int = 0) -> int:
        """Index of the first message at or after index ``after`` that sets ``key`` (to ``value``)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for i in range(after, len(self.messages)):
                    f = self.messages[i].fields
                    if key in f and (value is None or f[key] == value):
                        return i
                left = deadline - time.monotonic()
                if left <= 0:
                    got = [m.payload for m in self.messages[after:]]
                    raise AssertionError(f"notify: expected {key}={value or '*'} within {timeout} s, but got {got}")
                self._cond.wait(left)

    def snapshot(self) -> list[Message]:
        with self._cond:
            return list(self.messages)

    def close(self) -> None:
        self._stop = True
        if self._thread is not None:
            self._thread.join(2.0)
        self.sock.close()


def _socket_path(tmp_path: Path) -> Path:
    path = tmp_path / "notify.sock"
    if len(os.fsencode(path)) < 100:  # sun_path is 108 bytes
        return path
    return Path(tempfile.mkdtemp(prefix="bevhil-")) / "notify.sock"


@pytest.fixture
def notify_path_listener(tmp_path):
    path = _socket_path(tmp_path)
    lst = NotifyListener(str(path), str(path))
    yield lst
    lst.close()


@pytest.fixture
def notify_abstract_listener():
    name = f"bevhil-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    lst = NotifyListener("@" + name, b"\0" + name.encode())
    yield lst
    lst.close()


@pytest.fixture(params=["path", "abstract"])
def notify_listener(request):
    """Both kinds of NOTIFY_SOCKET: a filesystem path and an abstract name."""
    return request.getfixturevalue(f"notify_{request.param}_listener")


@pytest.fixture
def fake_service_script() -> Path:
    return Path(__file__).with_name("fake_service.py")
