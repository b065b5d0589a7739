"""CRC-8 SAE J1850 as used by the MotorCommand end-to-end protection.

Parameters (Rocksoft/reveng notation): width 8, poly 0x1D, init 0xFF, refin false,
refout false, xorout 0xFF, check 0x4B (CRC of the ASCII bytes ``123456789``).
This is AUTOSAR ``Crc_CalculateCRC8`` with ``Crc_StartValue8 = 0xFF`` on a first call.

Two implementations share one 256-entry table:

* :func:`crc8_j1850` -- pure Python over any bytes-like object (about 0.5 us for 7 bytes);
* :func:`crc8_j1850_nb` -- ``bevhil._jit.njit`` over a ``uint8`` array, for kernels
  that already hold frames as arrays.

Reference: SAE J1850 (2006) section 5.4.1; AUTOSAR SWS CRC Library (R22-11) section 7.2.1.1;
catalogue entry CRC-8/SAE-J1850 in Greg Cook's "Catalogue of parametrised CRC algorithms".
"""

from __future__ import annotations

from bevhil._jit import njit
import numpy as np

__all__ = [
    "CRC8_POLY",
    "CRC8_INIT",
    "CRC8_XOROUT",
    "CRC8_CHECK",
    "CRC8_TABLE",
    "crc8_j1850",
    "crc8_j1850_bitwise",
    "crc8_j1850_nb",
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
_TABLE_NP = np.frombuffer(CRC8_TABLE, dtype=np.uint8).copy()


def crc8_j1850(data: bytes | bytearray | memoryview, init: int = CRC8_INIT,
               xorout: int = CRC8_XOROUT) -> int:
    """Return the CRC-8 SAE J1850 of ``data`` (bytes in the order given).

    ``init`` and ``xorout`` default to 0xFF (the J1850 / AUTOSAR values); other values exist
    only to test variants.
    """
    table = CRC8_TABLE
    crc = init
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xorout


def crc8_j1850_bitwise(data: bytes | bytearray | memoryview) -> int:
    """Bit-at-a-time reference implementation (slow; for tests of the table)."""
    crc = CRC8_INIT
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ CRC8_XOROUT


@njit
def crc8_j1850_nb(data, n):  # pragma: no cover - compiled
    """CRC-8 SAE J1850 of ``data[0:n]`` (``data`` a uint8 array); returns an int in 0..255."""
    crc = 0xFF
    for i in range(n):
        crc = _TABLE_NP[(crc ^ data[i]) & 0xFF]
    return crc ^ 0xFF
