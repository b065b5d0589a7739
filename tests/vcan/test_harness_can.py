"""Tests that need vcan0: under ``make test`` they run inside the harness's guest.

Timing figures from here describe the guest (UML), not the plant: measure jitter
on the host.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]

ECHO_PEER = textwrap.dedent(
    """
    import can, sys
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        print("ready", flush=True)
        msg = bus.recv(timeout=20)
        if msg is None:
            sys.exit("echo peer: expected a frame within 20 s, but got none")
        bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data[::-1],
                             is_extended_id=msg.is_extended_id))
    """
)


def test_socketcan_frames_between_two_processes():
    peer = subprocess.Popen(
        [sys.executable, "-c", ECHO_PEER], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert peer.stdout.readline() == "ready\n", peer.stderr.read()
        with can.Bus(interface="socketcan", channel="vcan0") as bus:
            bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02\x03\x04", is_extended_id=False))
            reply = bus.recv(timeout=20)
        assert reply is not None, "expected the echo peer's reply within 20 s, but got none"
        assert (reply.arbitration_id, bytes(reply.data)) == (0x124, b"\x04\x03\x02\x01")
        assert peer.wait(timeout=20) == 0, peer.stderr.read()
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait()


def test_native_mode_where_vcan_exists():
    # Inside the guest (or on a host with vcan) the harness needs no guest: it uses
    # vcan0 as it is and creates the extra interface itself.
    extra = "vcanbevhil9"
    created = not Path("/sys/class/net", extra).exists()
    try:
        proc = subprocess.run(
            [str(ROOT / "scripts" / "vcan-run"), "--mode", "native", "--interfaces", f"vcan0,{extra}",
             "--", "sh", "-c", f"ip link show {extra} && exit 3"],
            capture_output=True,
            text=True,
            timeout=60,
        )  # fmt: skip
        assert proc.returncode == 3, proc.stderr
        assert f": {extra}: <NOARP,UP,LOWER_UP>" in proc.stdout
    finally:
        if created and Path("/sys/class/net", extra).exists():
            subprocess.run(["ip", "link", "del", extra], check=False)
