"""The fault control socket: faults applied and cleared at run time on an attended bench.

Enabled by ``faults.control_socket`` (a path) in the config, off by default. A local Unix
stream socket (mode 0660: the unit's user and group), one JSON object per line each way::

    {"op": "apply", "fault": {"kind": "stuck", "message": "BatteryStatus",
                              "signal": "SOC", "value": 50}}      -> {"ok": true, "id": 3}
    {"op": "clear", "id": 3}                                      -> {"ok": true}
    {"op": "clear_all"}                                           -> {"ok": true}
    {"op": "list"}                      -> {"ok": true, "faults": [{"id": 3, ...}, ...]}

A bad request gets ``{"ok": false, "error": "..."}`` (counted, the connection stays
open). ``bevhil fault`` is the client.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import socketserver
import stat
import threading
from pathlib import Path

from bevhil.errors import BevhilError, ConfigError
from bevhil.faults.engine import FaultEngine

log = logging.getLogger("bevhil.faults")

__all__ = ["FaultServer", "request", "FaultClientError"]

MAX_LINE = 65536


class FaultClientError(BevhilError):
    """The control socket could not be reached, or refused a request."""


class _Handler(socketserver.StreamRequestHandler):
    def handle(self) -> None:
        srv: FaultServer = self.server.owner  # type: ignore[attr-defined]
        while True:
            line = self.rfile.readline(MAX_LINE + 1)
            if not line:
                return
            reply = srv.handle_line(line)
            try:
                self.wfile.write((json.dumps(reply) + "\n").encode())
            except OSError:
                return


class _Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True


class FaultServer:
    """Serves *engine* on the Unix socket *path* from a thread of its own."""

    def __init__(self, engine: FaultEngine, path: str | os.PathLike):
        self.engine = engine
        self.path = Path(path)
        self.requests = 0
        self.bad_requests = 0
        self._srv: _Server | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> FaultServer:
        p = self.path
        if p.exists() or p.is_symlink():
            if not stat.S_ISSOCK(os.lstat(p).st_mode):
                raise ConfigError(f"faults.control_socket: expected a socket path, but {p} "
                                  f"is another kind of file")
            if _listening(p):
                raise ConfigError(f"faults.control_socket: expected a free path, but another "
                                  f"process serves {p}")
            p.unlink()  # a stale socket of an earlier run
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            old = os.umask(0o117)
            try:
                self._srv = _Server(str(p), _Handler)
            finally:
                os.umask(old)
        except OSError as exc:
            raise ConfigError(f"faults.control_socket: expected a path to listen on, but "
                              f"{p}: {exc.strerror or exc}") from None
        self._srv.owner = self  # type: ignore[attr-defined]
        self._thread = threading.Thread(target=self._srv.serve_forever, kwargs={
            "poll_interval": 0.2}, name="bevhil-faults", daemon=True)
        self._thread.start()
        log.info("fault control socket on %s", p)
        return self

    def stop(self) -> None:
        if self._srv is None:
            return
        self._srv.shutdown()
        self._srv.server_close()
        self._srv = None
        try:
            self.path.unlink()
        except OSError:
            pass

    def handle_line(self, line: bytes) -> dict:
        self.requests += 1
        try:
            if len(line) > MAX_LINE:
                raise ValueError(f"expected a line of at most {MAX_LINE} bytes")
            req = json.loads(line)
            if not isinstance(req, dict):
                raise ValueError(f"expected a JSON object, but got {req!r}")
            return self._do(req)
        except (BevhilError, ValueError, TypeError, TimeoutError) as exc:
            self.bad_requests += 1
            return {"ok": False, "error": str(exc)}

    def _do(self, req: dict) -> dict:
        op = req.get("op")
        eng = self.engine
        if op == "apply":
            fault = req.get("fault")
            if not isinstance(fault, dict):
                raise ValueError(f"apply: fault: expected a fault table (JSON object), but got {fault!r}")
            h = eng.apply(fault)
            return {"ok": True, "id": h.id}
        if op == "clear":
            fid = req.get("id")
            if isinstance(fid, bool) or not isinstance(fid, int):
                raise ValueError(f"clear: id: expected a fault id (integer), but got {fid!r}")
            eng.clear(fid)
            return {"ok": True}
        if op == "clear_all":
            eng.clear_all()
            return {"ok": True}
        if op == "list":
            eng.service()
            return {"ok": True, "faults": eng.summary()}
        raise ValueError(f"op: expected apply, clear, clear_all or list, but got {op!r}")


def _listening(p: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(p))
        return True
    except OSError:
        return False
    finally:
        s.close()


def request(path: str | os.PathLike, req: dict, timeout_s: float = 5.0) -> dict:
    """Send one request to the control socket at *path*; its reply (raises
    FaultClientError when unreachable or when the reply says ``ok: false``)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout_s)
    try:
        s.connect(str(path))
        s.sendall((json.dumps(req) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    except OSError as exc:
        raise FaultClientError(f"fault control socket {path}: expected a running plant "
                               f"serving it (faults.control_socket), but: "
                               f"{exc.strerror or exc}") from None
    finally:
        s.close()
    try:
        reply: dict = json.loads(buf)  # the server replies with objects only
    except ValueError:
        raise FaultClientError(f"fault control socket {path}: expected a JSON reply, but got "
                               f"{buf[:200]!r}") from None
    if not reply.get("ok"):
        raise FaultClientError(str(reply.get("error", reply)))
    return reply
