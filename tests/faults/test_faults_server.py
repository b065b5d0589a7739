"""The fault control socket's request handling, without a socket or a plant."""

from __future__ import annotations

from bevhil.faults.server import FaultServer


def test_apply_without_a_fault_table_is_a_bad_request(tmp_path):
    srv = FaultServer(engine=None, path=tmp_path / "faults.sock")  # the check comes first
    reply = srv.handle_line(b'{"op": "apply"}')
    assert reply == {"ok": False,
                     "error": "apply: fault: expected a fault table (JSON object), but got None"}
    assert srv.bad_requests == 1
