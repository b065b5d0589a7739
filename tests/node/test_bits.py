"""bevhil.node.bits against cantools (the oracle for DBC bit numbering and byte order)."""

from __future__ import annotations

import cantools
import numpy as np
import pytest
from cantools.database.can import Message, Signal
from hypothesis import given, settings
from hypothesis import strategies as st

from bevhil.errors import ConfigError
from bevhil.node.bits import (
    bit_positions,
    check_fits,
    field_bytes,
    field_mask,
    from_signed,
    get_raw,
    set_raw,
    to_signed,
)


@st.composite
def fields(draw):
    """A frame length and a field inside it, placed by linear position (not via bits.py)."""
    nbytes = draw(st.integers(1, 64))
    length = draw(st.integers(1, min(64, 8 * nbytes)))
    big_endian = draw(st.booleans())
    pos = draw(st.integers(0, 8 * nbytes - length))
    if big_endian:  # pos = the MSB's index in the big-endian bit stream (bit 0 = MSB of byte 0)
        start = (pos // 8) * 8 + 7 - pos % 8
    else:
        start = pos
    return nbytes, start, length, big_endian, draw(st.booleans())


def cantools_message(nbytes, start, length, big_endian, signed):
    sig = Signal("S", start, length, byte_order="big_endian" if big_endian else "little_endian",
                 is_signed=signed)
    return Message(0x123, "M", nbytes, [sig], is_fd=nbytes > 8, strict=True)


def raw_values(length, signed):
    if signed:
        return st.integers(-(1 << (length - 1)), (1 << (length - 1)) - 1)
    return st.integers(0, (1 << length) - 1)


@settings(max_examples=400, deadline=None)
@given(data=st.data(), f=fields())
def test_against_cantools(data, f):
    nbytes, start, length, big_endian, signed = f
    msg = cantools_message(*f)
    value = data.draw(raw_values(length, signed))
    encoded = msg.encode({"S": value}, scaling=False, strict=False, padding=False)
    assert len(encoded) == nbytes

    frame = np.frombuffer(encoded, np.uint8).copy()
    raw = get_raw(frame, start, length, big_endian)
    assert int(raw) == (value & ((1 << length) - 1))
    if signed:
        assert int(to_signed(np.uint64(raw), length)) == value
        assert int(from_signed(value, length)) == int(raw)

    zero = np.zeros(nbytes, np.uint8)
    set_raw(zero, start, length, big_endian, np.uint64(raw))
    assert zero.tobytes() == encoded

    # random background: get_raw agrees with cantools' decode, set_raw touches only the field
    noise = bytes(data.draw(st.lists(st.integers(0, 255), min_size=nbytes, max_size=nbytes)))
    decoded = msg.decode(noise, scaling=False, decode_choices=False)["S"]
    background = np.frombuffer(noise, np.uint8).copy()
    got = get_raw(background, start, length, big_endian)
    assert (int(to_signed(np.uint64(got), length)) if signed else int(got)) == decoded
    set_raw(background, start, length, big_endian, np.uint64(raw))
    assert msg.decode(background.tobytes(), scaling=False, decode_choices=False)["S"] == value
    ones = msg.encode({"S": -1 if signed else (1 << length) - 1}, scaling=False, strict=False)
    for i in range(nbytes):
        assert (int(background[i]) ^ noise[i]) & ~ones[i] == 0
        assert field_mask(start, length, big_endian, i) == ones[i]
    assert field_bytes(start, length, big_endian) == tuple(i for i in range(nbytes) if ones[i])
    assert sorted(bit_positions(start, length, big_endian)) == [
        8 * i + b for i in range(nbytes) for b in range(8) if ones[i] >> b & 1]
    check_fits(start, length, big_endian, nbytes, "test")


DBC = """VERSION ""
BU_: ECU
BO_ 256 M3: 8 ECU
 SG_ Moto20 : 3|20@0+ (1,0) [0|0] "" ECU
BO_ 257 M64: 16 ECU
 SG_ Intel64 : 4|64@1- (1,0) [0|0] "" ECU
"""


def test_motorola_across_three_bytes():
    """start 3 (MSB = bit 3 of byte 0), 20 bits: byte 0 bits 3..0, byte 1, byte 2 bits 7..0."""
    frame = np.zeros(8, np.uint8)
    set_raw(frame, 3, 16, True, 0xABCD)
    assert frame.tobytes().hex() == "0abcd00000000000"
    assert get_raw(frame, 3, 16, True) == 0xABCD
    assert field_bytes(3, 16, True) == (0, 1, 2)
    db = cantools.database.load_string(DBC, database_format="dbc")
    msg = db.get_message_by_name("M3")
    assert (msg.signals[0].start, msg.signals[0].length) == (3, 20)
    frame = np.zeros(8, np.uint8)
    set_raw(frame, 3, 20, True, 0xABCDE)
    assert frame.tobytes() == msg.encode({"Moto20": 0xABCDE}, scaling=False)
    assert frame.tobytes().hex() == "0abcde0000000000"
    assert msg.decode(frame.tobytes(), scaling=False)["Moto20"] == get_raw(frame, 3, 20, True)


def test_64_bit_signals():
    v = 0x0123456789ABCDEF
    le = np.zeros(8, np.uint8)
    set_raw(le, 0, 64, False, v)
    assert le.tobytes().hex() == "efcdab8967452301"
    be = np.zeros(8, np.uint8)
    set_raw(be, 7, 64, True, v)
    assert be.tobytes().hex() == "0123456789abcdef"
    assert get_raw(le, 0, 64, False) == v and get_raw(be, 7, 64, True) == v
    # Intel, start 4: nine bytes; signed, -1 and the extremes
    db = cantools.database.load_string(DBC, database_format="dbc")
    msg = db.get_message_by_name("M64")
    for value in (-1, -(1 << 63), (1 << 63) - 1, 0x123456789ABCDEF0 - (1 << 63)):
        frame = np.zeros(16, np.uint8)
        set_raw(frame, 4, 64, False, np.uint64(from_signed(value, 64)))
        assert frame.tobytes() == msg.encode({"Intel64": value}, scaling=False)
        assert to_signed(np.uint64(get_raw(frame, 4, 64, False)), 64) == value
    assert field_bytes(4, 64, False) == tuple(range(9))


def test_signed_conversions():
    assert to_signed(np.uint64(0x80), 8) == -128
    assert to_signed(np.uint64(0x7F), 8) == 127
    assert to_signed(1, 1) == -1
    assert from_signed(-2, 4) == 0xE
    assert from_signed(-1, 64) == (1 << 64) - 1


@pytest.mark.parametrize("start,length,be,nbytes", [
    (60, 8, False, 8),   # runs into byte 8
    (7, 72, True, 16),   # longer than 64 bits
    (3, 12, True, 1),    # Motorola into byte 1
    (64, 1, False, 8),   # start bit outside
])
def test_check_fits_rejects(start, length, be, nbytes):
    with pytest.raises(ConfigError, match=r"^where: expected .*, but got .*") as exc:
        check_fits(start, length, be, nbytes, "where")
    assert "\n" not in str(exc.value)
