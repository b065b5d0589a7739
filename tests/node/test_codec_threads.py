"""TableCodec from two threads at once (the harness encodes commands on the test's thread
while its listener decodes statuses): every encoded frame stays itself."""

from __future__ import annotations

import sys
import threading

from crccheck.crc import Crc8SaeJ1850

from bevhil.config import Config
from bevhil.node.codec import TableCodec
from bevhil.node.mapping import mapping_for


def test_encode_and_decode_from_two_threads_never_mix_frames():
    codec = TableCodec(mapping_for(Config()))
    status = codec.encode("BatteryStatus", {"pack_voltage": 300.0, "pack_current": 10.0,
                                            "soc": 0.5})
    stop = threading.Event()

    def listener():
        while not stop.is_set():
            codec.decode(codec.frame_id("BatteryStatus"), status)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as CPython allows
    t = threading.Thread(target=listener)
    t.start()
    try:
        bad = 0
        for i in range(3000):
            data = codec.encode("MotorCommand", {"torque_request": 10.0, "mode": 1,
                                                 "enable": 1}, counter=i % 16)
            bad += len(data) != 8 or Crc8SaeJ1850.calc(data[:7]) != data[7]
    finally:
        stop.set()
        t.join()
        sys.setswitchinterval(old)
    assert bad == 0
