"""The benchmarks' own side of the bus, independent of the bevhil under test.

Several benchmarks run an older tree of bevhil by ``PYTHONPATH`` beside this one, in the
same session; what plays the ECU must then be the same code in both runs. So nothing here
imports bevhil: frames are built with cantools from the DBC (``dbc/bevhil.dbc`` of this
checkout unless given), the CRC-8 SAE J1850 by crccheck (as the tests build them), and
:class:`MemoryBus` is this checkout's ``bevhil/testing/membus.py`` loaded by its file path
(python-can only), whatever ``bevhil`` the path resolves to.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cantools
from crccheck.crc import Crc8SaeJ1850

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "bevhil.dbc"


def _load_membus():
    spec = importlib.util.spec_from_file_location(
        "bench_membus", ROOT / "src" / "bevhil" / "testing" / "membus.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MemoryBus = _load_membus().MemoryBus


def _db(dbc):
    return cantools.database.load_file(str(dbc or DBC), strict=True)


def motor_commands(torque_nm: float = 20.0, dbc=None) -> tuple[int, list[bytes]]:
    """MotorCommand's frame id and its 16 frames (AliveCounter 0..15): *torque_nm* N*m, no
    speed request, torque mode, enabled, the checksum in byte 7."""
    msg = _db(dbc).get_message_by_name("MotorCommand")
    frames = []
    for counter in range(16):
        vals = {s.name: 0 for s in msg.signals}
        vals.update(TorqueRequest=torque_nm, SpeedRequest=0.0, ControlMode=1, Enable=1,
                    AliveCounter=counter)
        data = bytearray(msg.encode(vals, strict=False))
        data[7] = Crc8SaeJ1850.calc(data[:7])
        frames.append(bytes(data))
    return msg.frame_id, frames


def signal_reader(message: str, signal: str, dbc=None):
    """``(frame id, read(data) -> raw value)`` of an unsigned little-endian signal (a shift
    and a mask: cheap enough for an ECU thread beside the loop)."""
    msg = _db(dbc).get_message_by_name(message)
    sig = msg.get_signal_by_name(signal)
    if sig.byte_order != "little_endian" or sig.is_signed:
        raise ValueError(f"{message}.{signal}: expected an unsigned little-endian signal")
    shift, mask = sig.start, (1 << sig.length) - 1

    def read(data) -> int:
        return (int.from_bytes(data, "little") >> shift) & mask

    return msg.frame_id, read
