"""SeqpacketBus: python-can over an AF_UNIX SOCK_SEQPACKET pair of can_frame records."""

from __future__ import annotations

import can
import pytest

from bevhil.canio.seqpacket import SeqpacketBus, socket_pair
from bevhil.rt.rawio import pack_frame, unpack_frame


@pytest.fixture
def ends():
    a, b = socket_pair()
    bus = SeqpacketBus(a, "p0")
    yield bus, b
    bus.shutdown()
    b.close()


@pytest.mark.parametrize("kw, size", [
    ({}, 16),
    ({"is_extended_id": True, "arbitration_id": 0x18FF50E5}, 16),
    ({"is_fd": True, "bitrate_switch": True, "data": bytes(range(20))}, 72),
])
def test_send_writes_one_record_the_raw_path_reads(ends, kw, size):
    bus, peer = ends
    args = dict(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03")
    args.update(kw)
    bus.send(can.Message(**args))
    rec = peer.recv(100)
    assert len(rec) == size
    fid, ext, fd, data = unpack_frame(rec)
    assert (fid, ext, fd, data) == (args["arbitration_id"], args["is_extended_id"],
                                    size == 72, bytes(args["data"]))
    if kw.get("bitrate_switch"):
        assert rec[5] & 0x01


def test_recv_decodes_classic_fd_rtr_and_error_frames(ends):
    bus, peer = ends
    peer.send(pack_frame(0x7FF, b"\xaa" * 8))
    peer.send(pack_frame(0x1ABCDEF, b"\x01", extended=True, fd=True, brs=True))
    peer.send(pack_frame(0x100, b"", rtr=True))
    peer.send((0x20000000 | 0x4).to_bytes(4, "little") + bytes([8, 0, 0, 0]) + bytes(8))
    m1, m2, m3, m4 = (bus.recv(1.0) for _ in range(4))
    assert (m1.arbitration_id, bytes(m1.data), m1.is_fd) == (0x7FF, b"\xaa" * 8, False)
    assert (m2.arbitration_id, m2.is_extended_id, m2.is_fd, m2.bitrate_switch) == \
        (0x1ABCDEF, True, True, True)
    assert m3.is_remote_frame and m3.arbitration_id == 0x100
    assert m4.is_error_frame
    assert bus.recv(0.01) is None


def test_a_record_of_the_wrong_size_is_an_error_naming_both(ends):
    bus, peer = ends
    peer.send(b"\x00" * 10)
    with pytest.raises(can.CanOperationError, match="expected a record of 16 or 72 bytes, but got 10"):
        bus.recv(1.0)


def test_a_closed_peer_is_an_error(ends):
    bus, peer = ends
    peer.close()
    with pytest.raises(can.CanOperationError, match="peer closed its end"):
        bus.recv(1.0)
