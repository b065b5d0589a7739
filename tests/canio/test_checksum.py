"""CRC-8 SAE J1850 against published reference values.

Check value 0x4B: reveng catalogue, CRC-8/SAE-J1850. The other vectors are the CRC8 (SAE
J1850) test table of the AUTOSAR SWS CRC Library, section 7.2.1.1.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bevhil.canio.checksum import (CRC8_CHECK, crc8_j1850, crc8_j1850_bitwise,
                                   crc8_j1850_nb)

AUTOSAR_VECTORS = [
    ("00000000", 0x59),
    ("F20183", 0x37),
    ("0FAA0055", 0x79),
    ("00FF5511", 0xB8),
    ("332255AABBCCDDEEFF", 0xCB),
    ("926B55", 0x8C),
    ("FFFFFFFF", 0x74),
]


def test_check_value():
    assert CRC8_CHECK == 0x4B
    assert crc8_j1850(b"123456789") == 0x4B
    assert crc8_j1850_bitwise(b"123456789") == 0x4B


@pytest.mark.parametrize("hexdata,crc", AUTOSAR_VECTORS)
def test_autosar_vectors(hexdata, crc):
    data = bytes.fromhex(hexdata)
    assert crc8_j1850(data) == crc
    assert crc8_j1850_nb(np.frombuffer(data, dtype=np.uint8), len(data)) == crc


def test_empty_is_init_xor_xorout():
    assert crc8_j1850(b"") == 0x00


@given(st.binary(max_size=64))
def test_table_matches_bitwise_and_numba(data):
    expected = crc8_j1850_bitwise(data)
    assert crc8_j1850(data) == expected
    arr = np.frombuffer(data, dtype=np.uint8) if data else np.zeros(0, np.uint8)
    assert crc8_j1850_nb(arr, len(data)) == expected


def test_motor_command_worked_example():
    # docs/can-interface.md: TorqueRequest 150 N*m, SpeedRequest 3000 rpm, Torque, Enable 1,
    # AliveCounter 5 -> bytes 0..6 = DC 05 B8 0B 11 00 05, CRC 0x97.
    assert crc8_j1850(bytes.fromhex("DC05B80B110005")) == 0x97
