"""CRC-8 SAE J1850 as used by the MotorCommand end-to-end protection.

Parameters (Rocksoft/reveng notation): width 8, poly 0x1D, init 0xFF, refin false,
refout false, xorout 0xFF, check 0x4B (CRC of the ASCII bytes ``123456789``).
This is AUTOSAR ``Crc_CalculateCRC8`` with ``Crc_StartValue8 = 0xFF`` on a first call.

A 256-entry table of the parameters (the reference codec that ran on it is gone; only
tests/canio/test_checksum.py still uses it); the plant node computes every checksum scheme
in :mod:`bevhil.node.e2e`. Tests check both against ``crccheck`` (installed with cantools)
as the independent oracle.

Reference: SAE J1850 (2006) section 5.4.1; AUTOSAR SWS CRC Library (R22-11) section 7.2.1.1;
catalogue entry CRC-8/SAE-J1850 in Greg Cook's "Catalogue of parametrised CRC algorithms".
"""

from __future__ import annotations

__all__ = [
    "CRC8_POLY",
    "CRC8_INIT",
    "CRC8_XOROUT",
    "CRC8_CHECK",
    "CRC8_TABLE",
]

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
#: CRC of b"123456789" (the standard check value of the catalogue).
CRC8_CHECK = 0x4B


def _make_table(poly: int) -> bytes:
    table = bytearray(256)
    for i in range(256):
        crc = i
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[i] = crc
    return bytes(table)


#: ``CRC8_TABLE[i]`` is the CRC register after shifting the byte ``i`` through the polynomial.
CRC8_TABLE: bytes = _make_table(CRC8_POLY)
