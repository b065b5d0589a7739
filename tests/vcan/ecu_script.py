"""A scripted ECU as its own process: valid MotorCommands on a SocketCAN channel.

    python tests/vcan/ecu_script.py --channel vcan0 --torque 100 [--period 0.01]
                                    [--duration S] [--counter-start N]

Encodes each frame with cantools (TorqueRequest, ControlMode Torque, Enable 1,
AliveCounter +1 mod 16, Checksum = CRC-8 J1850 over bytes 0..6 by crccheck) and sends it on absolute
deadlines (``due += period``). Prints ``ready`` once the bus is open, and at exit (SIGTERM,
SIGINT or ``--duration``) one JSON line: frames sent, the counter of the last frame sent,
send errors by errno name and bus reopens.

A bus fault does not end it: a send failing because the interface went down or was
deleted (ENETDOWN, ENODEV, ENXIO) closes the bus and opens it again every 0.1 s, as an
ECU's CAN driver recovers; other send errors (ENOBUFS) are counted and the frame is lost.
"""

from __future__ import annotations

import argparse
import errno
import json
import signal
import sys
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[2]
_LOST = {errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--torque", type=float, default=100.0, help="N*m at the motor shaft")
    p.add_argument("--period", type=float, default=0.01, help="s between frames")
    p.add_argument("--duration", type=float, default=None, help="s (default: until SIGTERM)")
    p.add_argument("--counter-start", type=int, default=0)
    args = p.parse_args(argv)

    # after the arguments are parsed: cantools takes a while to import (--help stays quick)
    import cantools
    from crccheck.crc import Crc8SaeJ1850

    cmd = cantools.database.load_file(str(ROOT / "dbc" / "bevhil.dbc"),
                                      strict=True).get_message_by_name("MotorCommand")

    def encode(torque: float, counter: int) -> bytes:
        data = bytearray(cmd.encode({"TorqueRequest": torque, "SpeedRequest": 0.0,
                                     "ControlMode": 1, "Enable": 1, "AliveCounter": counter,
                                     "Checksum": 0}))
        data[7] = Crc8SaeJ1850.calc(data[:7])
        return bytes(data)

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))

    def open_bus():
        # receive nothing: the ECU only sends (a filter nothing matches keeps the
        # socket's receive queue empty)
        return can.Bus(interface="socketcan", channel=args.channel,
                       can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF,
                                     "extended": True}])

    bus = open_bus()
    print("ready", flush=True)
    counter = args.counter_start % 16
    sent, last, reopens = 0, None, 0
    errors: dict[str, int] = {}
    t_end = None if args.duration is None else time.monotonic() + args.duration
    due = time.monotonic()
    while not stop and (t_end is None or time.monotonic() < t_end):
        if bus is None:
            try:
                bus = open_bus()
                reopens += 1
            except (OSError, can.CanError):
                bus = None
        if bus is not None:
            data = encode(args.torque, counter)
            try:
                bus.send(can.Message(arbitration_id=cmd.frame_id, data=data,
                                     is_extended_id=False), 0.0)
            except (OSError, can.CanError) as exc:
                code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
                name = errno.errorcode.get(code, "TX_BUFFER_FULL") if code else "TX_BUFFER_FULL"
                errors[name] = errors.get(name, 0) + 1
                if code in _LOST:
                    try:
                        bus.shutdown()
                    except Exception:
                        pass
                    bus = None
            else:
                sent += 1
                last = counter
                counter = (counter + 1) % 16
        due += args.period if bus is not None else max(args.period, 0.1)
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        else:
            due = now  # behind (a slow guest): no burst to catch up
    if bus is not None:
        bus.shutdown()
    print(json.dumps({"sent": sent, "last_counter": last, "errors": errors,
                      "reopens": reopens}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
