"""CRC-8 SAE J1850 (bevhil.canio.checksum's table) against published
reference values and against crccheck's ``Crc8SaeJ1850`` as the independent oracle.

Check value 0x4B: reveng catalogue, CRC-8/SAE-J1850. The other vectors are the CRC8 (SAE
J1850) test table of the AUTOSAR SWS CRC Library, section 7.2.1.1.
"""

from __future__ import annotations

import pytest
from crccheck.crc import Crc8SaeJ1850
from hypothesis import given
from hypothesis import strategies as st

from bevhil.canio.checksum import CRC8_CHECK, CRC8_INIT, CRC8_TABLE, CRC8_XOROUT

AUTOSAR_VECTORS = [
    ("00000000", 0x59),
    ("F20183", 0x37),
    ("0FAA0055", 0x79),
    ("00FF5511", 0xB8),
    ("332255AABBCCDDEEFF", 0xCB),
    ("926B55", 0x8C),
    ("FFFFFFFF", 0x74),
]


def table_crc(data: bytes) -> int:
    """The CRC by CRC8_TABLE, a byte at a time."""
    crc = CRC8_INIT
    for b in data:
        crc = CRC8_TABLE[crc ^ b]
    return crc ^ CRC8_XOROUT


def test_check_value():
    assert CRC8_CHECK == 0x4B == table_crc(b"123456789") == Crc8SaeJ1850.calc(b"123456789")


@pytest.mark.parametrize("hexdata,crc", AUTOSAR_VECTORS)
def test_autosar_vectors(hexdata, crc):
    data = bytes.fromhex(hexdata)
    assert table_crc(data) == crc == Crc8SaeJ1850.calc(data)


@given(st.binary(max_size=64))
def test_table_matches_crccheck(data):
    assert table_crc(data) == Crc8SaeJ1850.calc(data)


def test_motor_command_worked_example():
    # docs/can-interface.md: TorqueRequest 150 N*m, SpeedRequest 3000 rpm, Torque, Enable 1,
    # AliveCounter 5 -> bytes 0..6 = DC 05 B8 0B 11 00 05, CRC 0x97.
    assert Crc8SaeJ1850.calc(bytes.fromhex("DC05B80B110005")) == 0x97
