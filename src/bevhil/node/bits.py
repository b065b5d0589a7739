"""DBC bit fields: read and write a signal's raw value in a CAN / CAN FD frame.

Conventions are the DBC ones (Vector "DBC File Format Documentation" 1.0.1, ``SG_`` line;
the same as cantools' ``Signal.start``): bit ``p`` of a frame is bit ``p % 8`` (0 = LSB) of
byte ``p // 8``.

* little-endian (Intel, ``@1``): the start bit is the signal's LSB; the signal runs up
  through bit 7 of a byte into bit 0 of the next byte.
* big-endian (Motorola, ``@0``): the start bit is the signal's MSB ("sawtooth" numbering);
  the signal runs down to bit 0 of a byte and continues at bit 7 of the NEXT byte.

The kernels work byte-wise: a field of ``length`` bits spans ``nb`` bytes, walked from the
byte holding its LSB (``k = 0``) to the byte holding its MSB (``k = nb - 1``); byte ``k``
holds raw bits ``8k - rs .. 8k - rs + 7`` where ``rs`` is the LSB's bit in the first byte.
Frames are ``uint8`` arrays of up to 64 bytes; fields are 1..64 bits. No allocation.
From Python, pass a raw value >= 2**63 as ``np.uint64`` (numba's dispatcher takes a Python
int for an int64 and raises OverflowError).
"""

from __future__ import annotations

import numpy as np

from bevhil._jit import njit
from bevhil.errors import ConfigError

__all__ = ["get_raw", "set_raw", "to_signed", "from_signed", "field_mask", "field_bytes",
           "bit_positions", "check_fits"]

_U0 = np.uint64(0)
_U1 = np.uint64(1)
_UFF = np.uint64(0xFF)
_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)


@njit
def _mask(length):
    """The low ``length`` (1..64) bits set, as uint64."""
    if length >= 64:
        return _ALL
    return (_U1 << np.uint64(length)) - _U1


@njit
def _span(start_bit, length, big_endian):
    """(byte of the LSB, step to the next more significant byte, byte count, LSB's bit)."""
    if big_endian:
        q = (start_bit // 8) * 8 + 7 - start_bit % 8  # MSB in big-endian stream numbering
        e = q + length - 1  # LSB in the same numbering
        return e // 8, -1, e // 8 - start_bit // 8 + 1, 7 - e % 8
    rs = start_bit % 8
    return start_bit // 8, 1, (rs + length + 7) // 8, rs


@njit
def get_raw(data, start_bit, length, big_endian):
    """The unsigned raw value (uint64) of the field; ``data[i]`` must exist for its bytes."""
    b, step, nb, rs = _span(start_bit, length, big_endian)
    raw = np.uint64(data[b]) >> np.uint64(rs)
    for k in range(1, nb):
        sh = 8 * k - rs
        if sh < 64:
            raw |= np.uint64(data[b + step * k]) << np.uint64(sh)
    return raw & _mask(length)


@njit
def set_raw(data, start_bit, length, big_endian, raw):
    """Write the low ``length`` bits of ``raw`` into the field; other bits stay unchanged."""
    m = _mask(length)
    v = np.uint64(raw) & m
    b, step, nb, rs = _span(start_bit, length, big_endian)
    for k in range(nb):
        if k == 0:
            bm = (m << np.uint64(rs)) & _UFF
            bv = (v << np.uint64(rs)) & _UFF
        else:
            sh = np.uint64(8 * k - rs)
            bm = (m >> sh) & _UFF
            bv = (v >> sh) & _UFF
        i = b + step * k
        data[i] = np.uint8((np.uint64(data[i]) & ~bm & _UFF) | bv)


@njit
def field_mask(start_bit, length, big_endian, index):
    """The bits (uint8 mask) the field occupies in byte ``index`` (0 when none)."""
    b, step, nb, rs = _span(start_bit, length, big_endian)
    k = (index - b) * step
    if k < 0 or k >= nb:
        return np.uint8(0)
    m = _mask(length)
    if k == 0:
        return np.uint8((m << np.uint64(rs)) & _UFF)
    return np.uint8((m >> np.uint64(8 * k - rs)) & _UFF)


@njit
def to_signed(raw, length):
    """Two's complement value (int64) of a ``length``-bit raw value."""
    m = _mask(length)
    r = np.uint64(raw) & m
    if length < 64 and r & (_U1 << np.uint64(length - 1)):
        r |= ~m
    return np.int64(r)


@njit
def from_signed(value, length):
    """The ``length``-bit two's complement raw value (uint64) of a signed value."""
    return np.uint64(np.int64(value)) & _mask(length)


# ---------------------------------------------------------------- Python side


def bit_positions(start_bit: int, length: int, big_endian: bool) -> list[int]:
    """Frame bit numbers (byte * 8 + bit) of the field, from its LSB to its MSB."""
    if not big_endian:
        return [start_bit + i for i in range(length)]
    out, pos = [], start_bit
    for _ in range(length):  # MSB first
        out.append(pos)
        pos = pos - 1 if pos % 8 else pos + 15
    return out[::-1]


def field_bytes(start_bit: int, length: int, big_endian: bool) -> tuple[int, ...]:
    """Indices of the bytes the field touches, ascending."""
    if big_endian:
        q = (start_bit // 8) * 8 + 7 - start_bit % 8
        first, last = start_bit // 8, (q + length - 1) // 8
    else:
        first, last = start_bit // 8, (start_bit + length - 1) // 8
    return tuple(range(first, last + 1))


def check_fits(start_bit: int, length: int, big_endian: bool, nbytes: int, where: str) -> None:
    """Raise ConfigError unless a ``length``-bit field at ``start_bit`` lies in ``nbytes`` bytes."""
    order = "big-endian" if big_endian else "little-endian"
    for name, value, lo, hi in (("length", length, 1, 64), ("start bit", start_bit, 0, 8 * nbytes - 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
            raise ConfigError(f"{where}: expected a {name} in {lo}..{hi}, but got {value!r}")
    used = field_bytes(start_bit, length, big_endian)
    if used[-1] >= nbytes:
        raise ConfigError(f"{where}: expected a field inside the {nbytes}-byte frame (bytes 0..{nbytes - 1}), "
                          f"but got bytes {used[0]}..{used[-1]} ({length} bits {order} at start bit {start_bit})")
