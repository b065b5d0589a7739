"""bevhil.node.e2e against independent oracles.

CRCs: crccheck (its catalogue classes and check values). AUTOSAR profiles 2 and 5:
cantools.autosar.end_to_end; profiles 1, 2 and 5: the autosar-e2e package (``e2e``, C
implementation of the AUTOSAR E2E Library). Byte sum with the frame id: the opendbc Tesla
formula written out here.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import cantools
import crccheck.crc as cc
import numpy as np
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc, compute_profile5_crc
from hypothesis import given, settings
from hypothesis import strategies as st

from bevhil.errors import ConfigError
from bevhil.node import e2e
from bevhil.node.bits import get_raw

CHECK = b"123456789"
PRESETS = {  # name: (crccheck class, width, catalogue check value)
    "crc8_sae_j1850": (cc.Crc8SaeJ1850, 8, 0x4B),
    "crc8_h2f": (cc.Crc8Autosar, 8, 0xDF),
    "crc16_ccitt_false": (cc.Crc16CcittFalse, 16, 0x29B1),
    "crc32": (cc.Crc32, 32, 0xCBF43926),
}


def e2e_lib(module: str):
    return pytest.importorskip(f"e2e.{module}", reason="autosar-e2e (pip install autosar-e2e) is the AUTOSAR oracle")


def arr(b) -> np.ndarray:
    return np.frombuffer(bytes(b), np.uint8).copy()


def crc_spec(cls) -> dict:
    return {"scheme": "crc", "width": cls._width, "poly": cls._poly, "init": cls._initvalue,
            "xorout": cls._xor_output, "refin": bool(cls._reflect_input), "refout": bool(cls._reflect_output)}


def crc_after(spec: dict, width: int, payload: bytes) -> int:
    """The checksum ``protect`` puts in a little-endian field after ``payload``."""
    length = len(payload) + (width + 7) // 8
    row = e2e.build(spec, length=length, frame_id=0x100, checksum_field=(8 * len(payload), width, False))
    frame = np.zeros(length, np.uint8)
    frame[:len(payload)] = arr(payload)
    assert e2e.protect(row, frame, length, 0x100, 0) == 0
    assert e2e.verify(row, frame, length, 0x100) == 0
    return int(get_raw(frame, 8 * len(payload), width, False))


# ---------------------------------------------------------------- CRCs vs crccheck


@pytest.mark.parametrize("name", PRESETS)
def test_preset_check_values(name):
    cls, width, check = PRESETS[name]
    assert cls._check_result == check  # the oracle agrees with the catalogue
    assert crc_after({"scheme": name}, width, CHECK) == check


#: the CRC8 (SAE J1850) test table of the AUTOSAR SWS CRC Library (R22-11), 7.2.1.1
AUTOSAR_J1850_VECTORS = [
    ("00000000", 0x59), ("F20183", 0x37), ("0FAA0055", 0x79), ("00FF5511", 0xB8),
    ("332255AABBCCDDEEFF", 0xCB), ("926B55", 0x8C), ("FFFFFFFF", 0x74),
]


@pytest.mark.parametrize("hexdata,crc", AUTOSAR_J1850_VECTORS)
def test_crc8_sae_j1850_autosar_vectors(hexdata, crc):
    data = bytes.fromhex(hexdata)
    assert crc_after({"scheme": "crc8_sae_j1850"}, 8, data) == crc == cc.Crc8SaeJ1850.calc(data)


_CATALOGUE = [c for c in cc.ALLCRCCLASSES if c._width <= 64]


@pytest.mark.parametrize("cls", _CATALOGUE, ids=[c.__name__ for c in _CATALOGUE])
def test_parametric_crc_catalogue(cls):
    """Every crccheck catalogue CRC of width <= 64 (widths 3..64, reflected or not, mixed)."""
    spec = crc_spec(cls)
    assert crc_after(spec, cls._width, CHECK) == cls._check_result
    rng = np.random.default_rng(cls._width * 1000 + cls._poly % 1000)
    for n in (1, 7, 30):
        payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc_after(spec, cls._width, payload) == cls.calc(payload)


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_crc_presets_random_layouts(data):
    """Random frame, checksum position and byte order, cover, id bytes: crccheck over the covered bytes."""
    name = data.draw(st.sampled_from(sorted(PRESETS)))
    cls, width, _ = PRESETS[name]
    nb = width // 8
    length = data.draw(st.integers(nb + 1, 64))
    at = data.draw(st.integers(0, length - nb))
    be = data.draw(st.booleans())
    cover = data.draw(st.sampled_from(["skip", "zero"]))
    ids = data.draw(st.sampled_from(["none", "before", "after"]))
    ext = data.draw(st.booleans())
    fid = data.draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    frame = arr(data.draw(st.binary(min_size=length, max_size=length)))
    field = (8 * at + 7, width, True) if be else (8 * at, width, False)
    row = e2e.build({"scheme": name, "cover": cover, "id_bytes": ids}, length=length, frame_id=fid,
                    is_extended=ext, checksum_field=field, where="t")
    e2e.protect(row, frame, length, fid, 0)

    body = bytearray(frame.tobytes())
    if cover == "zero":
        body[at:at + nb] = bytes(nb)
    else:
        del body[at:at + nb]
    idb = fid.to_bytes(4 if ext else 2, "little")
    covered = {"none": bytes(body), "before": idb + body, "after": bytes(body) + idb}[ids]
    assert int(get_raw(frame, *field)) == cls.calc(covered)
    want = cls.calc(covered).to_bytes(nb, "big" if be else "little")
    assert frame[at:at + nb].tobytes() == want
    assert e2e.verify(row, frame, length, fid) == 0
    if ids != "none":
        assert e2e.verify(row, frame, length, fid ^ 1) == 1


def test_byte_range():
    """first_byte/last_byte: the covered range, checksum in it or not."""
    frame = arr(bytes(range(1, 17)))
    row = e2e.build({"scheme": "crc8_sae_j1850", "first_byte": 2, "last_byte": 9}, length=16, frame_id=1,
                    checksum_field=(0, 8, False))
    e2e.protect(row, frame, 16, 1, 0)
    assert frame[0] == cc.Crc8SaeJ1850.calc(frame[2:10].tobytes())
    frame[12] ^= 0xFF  # outside the range
    assert e2e.verify(row, frame, 16, 1) == 0
    frame[9] ^= 1
    assert e2e.verify(row, frame, 16, 1) == 1


def test_nibble_crc_and_counter_share_a_byte():
    """CRC-4/ITU in the high nibble of byte 7, counter in its low nibble, cover = zero."""
    spec = {**crc_spec(cc.Crc4Itu), "cover": "zero"}
    row = e2e.build(spec, length=8, frame_id=0x1A0, checksum_field=(60, 4, False), counter_field=(56, 4, False))
    frame = arr(b"\x10\x32\x54\x76\x98\xba\xdc\xff")
    e2e.protect(row, frame, 8, 0x1A0, 0x1D)
    assert frame[7] & 0x0F == 0xD
    zeroed = bytearray(frame.tobytes())
    zeroed[7] &= 0x0F
    assert frame[7] >> 4 == cc.Crc4Itu.calc(bytes(zeroed))
    assert e2e.verify(row, frame, 8, 0x1A0) == 0


def test_motor_command_today():
    """bevhil's MotorCommand: CRC-8 SAE J1850 over bytes 0..6 into byte 7 (fields as cantools Signals)."""
    db = cantools.database.load_file(str(Path(__file__).parents[2] / "dbc" / "bevhil.dbc"))
    msg = db.get_message_by_name("MotorCommand")
    row = e2e.build({"scheme": "crc8_sae_j1850"}, length=msg.length, frame_id=msg.frame_id,
                    checksum_field=msg.get_signal_by_name("Checksum"),
                    counter_field=msg.get_signal_by_name("AliveCounter"), where="mapping: rx MotorCommand e2e")
    frame = arr(msg.encode({"TorqueRequest": 12.3, "SpeedRequest": -50, "ControlMode": 1, "Enable": 1,
                            "AliveCounter": 0, "Checksum": 0}))
    e2e.protect(row, frame, 8, msg.frame_id, 21)
    decoded = msg.decode(frame.tobytes())
    assert decoded["AliveCounter"] == 21 % 16
    assert decoded["Checksum"] == cc.Crc8SaeJ1850.calc(frame[:7].tobytes())
    assert e2e.read_counter(row, frame) == 5


# ---------------------------------------------------------------- byte sum: opendbc Tesla


def test_tesla_di_torque_sum():
    """opendbc tesla: checksum = (sum(data except checksum byte) + (id & 0xFF) + (id >> 8)) & 0xFF."""
    fid = 0x108
    row = e2e.build({"scheme": "sum8", "id_bytes": "before"}, length=8, frame_id=fid,
                    checksum_field=(0, 8, False), counter_field=(8, 4, False))
    rng = np.random.default_rng(7)
    for counter in range(40):
        frame = rng.integers(0, 256, 8, dtype=np.uint8)
        e2e.protect(row, frame, 8, fid, counter)
        assert frame[1] & 0x0F == counter % 16
        want = (sum(int(b) for b in frame[1:]) + (fid & 0xFF) + (fid >> 8)) & 0xFF
        assert frame[0] == want
        assert e2e.verify(row, frame, 8, fid) == 0


def test_xor8():
    row = e2e.build({"scheme": "xor8"}, length=8, frame_id=5, checksum_field=(63, 8, True))
    frame = arr(b"\x01\x02\x04\x08\x10\x20\x40\x00")
    e2e.protect(row, frame, 8, 5, 0)
    assert frame[7] == 0x7F


# ---------------------------------------------------------------- AUTOSAR profiles


P1_MODES = ["both", "alt", "low", "nibble"]


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_profile1_against_autosar_e2e(data):
    p01 = e2e_lib("p01")
    mode = data.draw(st.sampled_from(P1_MODES))
    length = data.draw(st.integers(2, 64))
    off = data.draw(st.integers(0, length - 2))
    data_id = data.draw(st.integers(0, 0x0FFF if mode == "nibble" else 0xFFFF))
    counter = data.draw(st.integers(0, 100))
    payload = data.draw(st.binary(min_size=length, max_size=length))
    spec = {"scheme": "autosar_p1", "data_id": data_id, "data_id_mode": mode, "crc_offset": 8 * off,
            "counter_offset": 8 * off + 8}
    if mode == "nibble":
        spec["data_id_nibble_offset"] = 8 * off + 12
    row = e2e.build(spec, length=length, frame_id=0x300, where="p1")
    ours = arr(payload)
    e2e.protect(row, ours, length, 0x300, counter)

    oracle = bytearray(payload)
    oracle[off + 1] = (oracle[off + 1] & 0xF0) | (counter % 15)
    p01.e2e_p01_protect(oracle, data_id, data_id_mode=P1_MODES.index(mode), offset=off, increment_counter=False)
    assert ours.tobytes() == bytes(oracle)
    assert e2e.read_counter(row, ours) == counter % 15
    assert e2e.verify(row, ours, length, 0x300) == 0
    # a corrupted frame: both agree
    corrupt = bytearray(oracle)
    corrupt[data.draw(st.integers(0, length - 1))] ^= data.draw(st.integers(1, 255))
    good = p01.e2e_p01_check(corrupt, data_id, data_id_mode=P1_MODES.index(mode), offset=off)
    assert e2e.verify(row, arr(corrupt), length, 0x300) == (0 if good else 1)


def test_profile1_crc_is_gsm_a_register():
    """P1's CRC (start 0xFF non-first call, final XOR 0xFF) is CRC-8/GSM-A over Data ID + data."""
    row = e2e.build({"scheme": "autosar_p1", "data_id": 0x1234}, length=8, frame_id=1)
    frame = arr(b"\x00\x00\x11\x22\x33\x44\x55\x66")
    e2e.protect(row, frame, 8, 1, 3)
    assert frame[0] == cc.Crc8GsmA.calc(b"\x34\x12" + frame[1:].tobytes())
    frame[1] |= 0x0F  # counter 15 is invalid in P1
    assert e2e.verify(row, frame, 8, 1) == 1


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_profile2_against_cantools_and_autosar_e2e(data):
    length = data.draw(st.integers(2, 64))
    ids = data.draw(st.lists(st.integers(0, 255), min_size=16, max_size=16))
    counter = data.draw(st.integers(0, 50))
    payload = data.draw(st.binary(min_size=length, max_size=length))
    row = e2e.build({"scheme": "autosar_p2", "data_id_list": ids}, length=length, frame_id=0x200,
                    checksum_field=(0, 8, False), counter_field=(8, 4, False))
    ours = arr(payload)
    e2e.protect(row, ours, length, 0x200, counter)
    assert ours[1] & 0x0F == counter % 16 and ours[1] >> 4 == payload[1] >> 4
    assert ours[0] == compute_profile2_crc(ours.tobytes(), ids[counter % 16])
    assert e2e.verify(row, ours, length, 0x200) == 0

    p02 = e2e_lib("p02")
    oracle = bytearray(payload)
    oracle[1] = (oracle[1] & 0xF0) | (counter % 16)
    p02.e2e_p02_protect(oracle, bytes(ids), increment_counter=False)
    assert ours.tobytes() == bytes(oracle)


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_profile5_against_cantools_and_autosar_e2e(data):
    length = data.draw(st.integers(3, 64))
    off = data.draw(st.integers(0, length - 3))
    data_id = data.draw(st.integers(0, 0xFFFF))
    counter = data.draw(st.integers(0, 1000))
    payload = data.draw(st.binary(min_size=length, max_size=length))
    row = e2e.build({"scheme": "autosar_p5", "data_id": data_id, "offset": 8 * off}, length=length, frame_id=0x200)
    ours = arr(payload)
    e2e.protect(row, ours, length, 0x200, counter)
    assert ours[off + 2] == counter % 256
    if off == 0 and length >= 4:  # cantools assumes offset 0, wants 4 bytes or more
        assert int(get_raw(ours, 0, 16, False)) == compute_profile5_crc(ours.tobytes(), data_id)
    assert e2e.verify(row, ours, length, 0x200) == 0

    p05 = e2e_lib("p05")
    oracle = bytearray(payload)
    oracle[off + 2] = counter % 256
    p05.e2e_p05_protect(oracle, data_id, offset=off, increment_counter=False)
    assert ours.tobytes() == bytes(oracle)
    assert p05.e2e_p05_check(bytes(ours), data_id, offset=off)


# ---------------------------------------------------------------- every scheme: round trip, bit flips

IDS = list(range(16, 32))
ROUND_TRIP = {  # name: (spec, length, checksum field, counter field, counter range)
    "none": ({"scheme": "none"}, 8, None, (48, 4, False), 16),
    "crc8_sae_j1850": ({"scheme": "crc8_sae_j1850"}, 8, (56, 8, False), (48, 4, False), 16),
    "crc8_h2f_be": ({"scheme": "crc8_h2f", "id_bytes": "after"}, 8, (7, 8, True), (15, 12, True), 4096),
    "crc16_ccitt_false": ({"scheme": "crc16_ccitt_false", "cover": "zero"}, 12, (23, 16, True), (0, 8, False), 256),
    "crc32_fd": ({"scheme": "crc32", "id_bytes": "before"}, 64, (480, 32, False), (8, 16, False), 65536),
    "crc64": ({**crc_spec(cc.Crc64Xz)}, 16, (0, 64, False), (64, 3, False), 8),
    "crc5_usb": ({**crc_spec(cc.Crc5Usb), "cover": "zero"}, 8, (3, 5, False), (0, 3, False), 8),
    "crc12_umts": ({**crc_spec(cc.Crc12Umts), "cover": "zero"}, 8, (48, 12, False), (0, 4, False), 16),
    "xor8": ({"scheme": "xor8"}, 8, (0, 8, False), (8, 4, False), 16),
    "sum8": ({"scheme": "sum8", "id_bytes": "before"}, 8, (0, 8, False), (8, 4, False), 16),
    "sum16": ({"scheme": "sum8", "width": 16, "init": 0x100, "xorout": 0xFFFF}, 20, (144, 16, False), None, 0),
    "p1_both": ({"scheme": "autosar_p1", "data_id": 0xBEEF}, 8, None, None, 15),
    "p1_alt": ({"scheme": "autosar_p1", "data_id": 0xBEEF, "data_id_mode": "alt", "crc_offset": 56,
                "counter_offset": 4}, 8, (56, 8, False), (4, 4, False), 15),
    "p1_low": ({"scheme": "autosar_p1", "data_id": 0xBEEF, "data_id_mode": "LOW"}, 8, None, None, 15),
    "p1_nibble": ({"scheme": "autosar_p1", "data_id": 0xABC, "data_id_mode": "nibble"}, 8, None, None, 15),
    "p2": ({"scheme": "autosar_p2", "data_id_list": IDS}, 8, None, None, 16),
    "p5": ({"scheme": "autosar_p5", "data_id": 0x1234, "offset": 16}, 16, (16, 16, False), (32, 8, False), 256),
}
CHECKED = [k for k in ROUND_TRIP if k != "none"]


def _row(key, fid=0x123):
    spec, length, ck, cnt, _ = ROUND_TRIP[key]
    return e2e.build(spec, length=length, frame_id=fid, checksum_field=ck, counter_field=cnt, where=key), length


@pytest.mark.parametrize("key", ROUND_TRIP)
def test_round_trip(key):
    row, length = _row(key)
    assert row.shape == (e2e.E2E_NP,) and row.dtype == np.int64
    modulus = ROUND_TRIP[key][4]
    rng = np.random.default_rng(1)
    for counter in list(range(40)) + [65535, 65536, 123457]:
        frame = rng.integers(0, 256, length, dtype=np.uint8)
        assert e2e.protect(row, frame, length, 0x123, counter) == 0
        assert e2e.verify(row, frame, length, 0x123) == 0
        assert e2e.read_counter(row, frame) == (counter % modulus if modulus else -1)


@pytest.mark.parametrize("key", CHECKED)
def test_every_single_bit_flip_is_detected(key):
    row, length = _row(key)
    rng = np.random.default_rng(2)
    for counter in (0, 1, 7):
        frame = rng.integers(0, 256, length, dtype=np.uint8)
        e2e.protect(row, frame, length, 0x123, counter)
        for bit in range(8 * length):
            bad = frame.copy()
            bad[bit // 8] ^= 1 << (bit % 8)
            assert e2e.verify(row, bad, length, 0x123) == 1, f"{key}: flip of bit {bit} not detected"


def test_skip_leaves_the_rest_of_the_checksum_bytes_uncovered():
    """cover = "skip" drops whole bytes: bits 60..63 (byte 7, beside a 12-bit CRC) are not covered."""
    row = e2e.build(crc_spec(cc.Crc12Umts), length=8, frame_id=1, checksum_field=(48, 12, False))
    frame = arr(bytes(range(8)))
    e2e.protect(row, frame, 8, 1, 0)
    assert get_raw(frame, 48, 12, False) == cc.Crc12Umts.calc(frame[:6].tobytes())
    frame[7] ^= 0xF0
    assert e2e.verify(row, frame, 8, 1) == 0


def test_short_frames_and_longer_buffers():
    row, _ = _row("crc8_sae_j1850")
    buf = np.zeros(64, np.uint8)
    assert e2e.protect(row, buf, 7, 0x123, 1) == 1 and not buf.any()  # checksum in byte 7
    assert e2e.verify(row, buf, 7, 0x123) == 1
    assert e2e.protect(row, buf, 8, 0x123, 1) == 0  # a 64-byte buffer holding an 8-byte frame
    assert buf[7] == cc.Crc8SaeJ1850.calc(buf[:7].tobytes()) and not buf[8:].any()
    assert e2e.verify(row, buf[:8], 8, 0x123) == 0


def test_rows_stack_into_a_table():
    table = np.stack([_row(k)[0] for k in CHECKED])
    frame = np.zeros(64, np.uint8)
    for i, k in enumerate(CHECKED):
        frame[:] = 0
        length = ROUND_TRIP[k][1]
        e2e.protect(table[i], frame, length, 0x123, 3)
        assert e2e.verify(table[i], frame, length, 0x123) == 0


_NO_ALLOC = r"""
import re, numpy as np
from bevhil._jit import njit
from bevhil.node import e2e
ALLOC = re.compile(r"NRT_(MemInfo_alloc|MemInfo_new|Allocate|MemInfo_varsize)")

@njit(cache=False)
def allocates(n):  # positive control: the pattern sees an allocation
    return np.zeros(n, np.uint8)

allocates(3)
assert all(ALLOC.search(ir) for ir in allocates.inspect_llvm().values())
frame = np.zeros(16, np.uint8)
for spec, ck, cnt in [({"scheme": "crc32", "cover": "zero", "id_bytes": "before"}, (7, 32, True), (40, 4, False)),
                      ({"scheme": "autosar_p1", "data_id": 0xABC, "data_id_mode": "nibble"}, None, None),
                      ({"scheme": "autosar_p2", "data_id_list": list(range(16))}, None, None),
                      ({"scheme": "sum8", "id_bytes": "after"}, (0, 8, False), None)]:
    row = e2e.build(spec, length=16, frame_id=0x10, checksum_field=ck, counter_field=cnt)
    e2e.protect(row, frame, 16, 0x10, 1)
    e2e.verify(row, frame, 16, 0x10)
    e2e.read_counter(row, frame)
for kernel in (e2e.protect, e2e.verify, e2e.read_counter):
    for sig, ir in kernel.inspect_llvm().items():
        assert "define" in ir and not ALLOC.search(ir), (kernel, sig)
print("no allocation")
"""


def test_kernels_do_not_allocate(tmp_path):
    """No NRT allocation in the kernels' LLVM IR (fresh cache dir: cached code cannot be inspected)."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", _NO_ALLOC], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0 and "no allocation" in out.stdout, out.stderr[-3000:]


# ---------------------------------------------------------------- configuration errors

W = "mapping: rx M e2e"
BAD = [
    ({"scheme": "crc9"}, {}, r"\.scheme: expected one of none, crc, .*but got \"crc9\""),
    ({}, {}, r"\.scheme: expected one of .*but got <none>"),
    ({"scheme": "crc8_sae_j1850", "poly": 7}, {}, r"\.poly: expected one of the keys of scheme crc8_sae_j1850"),
    ({"scheme": "crc", "width": 70, "poly": 7}, {}, r"\.width: expected an integer in 1\.\.64, but got 70"),
    ({"scheme": "crc", "width": 8, "poly": 0}, {}, r"\.poly: expected an integer in 1\.\.255, but got 0"),
    ({"scheme": "crc", "width": 8, "poly": 7, "refin": 1}, {}, r"\.refin: expected true or false, but got 1"),
    ({"scheme": "crc16_ccitt_false"}, {}, r"checksum field: expected 16 bits \(the width of crc16_ccitt_false\), but got 8"),
    ({"scheme": "crc8_h2f"}, {"checksum_field": (60, 8, False)}, r"checksum field: expected a field inside the 8-byte"),
    ({"scheme": "crc8_h2f"}, {"checksum_field": None}, r": expected a checksum field .*but got none"),
    ({"scheme": "crc8_h2f"}, {"counter_field": (4, 8, False)}, r"counter field: expected bits apart from the checksum"),
    ({"scheme": "crc8_h2f"}, {"counter_field": (8, 17, False)}, r"counter field: expected 1\.\.16 bits, but got 17"),
    ({"scheme": "sum8", "width": 4}, {"checksum_field": (56, 4, False), "counter_field": (60, 4, False)},
     r"counter field: expected it outside the checksum's bytes"),
    ({"scheme": "sum8", "cover": "all"}, {}, r"\.cover: expected one of \"skip\", \"zero\", but got \"all\""),
    ({"scheme": "sum8", "first_byte": 7}, {"checksum_field": (56, 8, False)}, r": expected at least one byte covered"),
    ({"scheme": "sum8", "first_byte": 5, "last_byte": 2}, {}, r"\.last_byte: expected an integer in 5\.\.7"),
    ({"scheme": "xor8", "id_bytes": "both"}, {}, r"\.id_bytes: expected one of \"none\", \"before\", \"after\""),
    ({"scheme": "autosar_p1"}, {}, r"\.data_id: expected an integer in 0\.\.0xffff, but got <none>"),
    ({"scheme": "autosar_p1", "data_id": 0x1234, "data_id_mode": "nibble"}, {}, r"\.data_id: expected a Data ID in 0\.\.0xfff"),
    ({"scheme": "autosar_p1", "data_id": 1, "data_id_nibble_offset": 12}, {}, r"\.data_id_nibble_offset: expected no"),
    ({"scheme": "autosar_p1", "data_id": 1, "counter_offset": 6}, {"checksum_field": None}, r"\.counter_offset: expected .*multiple of 4"),
    ({"scheme": "autosar_p1", "data_id": 1, "counter_offset": 4}, {"checksum_field": None}, r"counter field: expected bits apart"),
    ({"scheme": "autosar_p2", "data_id_list": [1, 2, 3]}, {}, r"\.data_id_list: expected a list of 16 Data IDs 0\.\.255, but got \[1, 2, 3\]"),
    ({"scheme": "autosar_p2", "data_id_list": IDS}, {"checksum_field": (63, 8, True)},
     r"checksum field: expected the autosar_p2 layout \(8 bits little-endian at start bit 0\), but got 8 bits big-endian at start bit 63"),
    ({"scheme": "autosar_p5", "data_id": 1, "offset": 4}, {}, r"\.offset: expected an integer in 0\.\.40, a multiple of 8, but got 4"),
    ({"scheme": "autosar_p5", "data_id": 1, "offset": 8}, {"counter_field": (48, 4, False)}, r"counter field: expected the autosar_p5 layout"),
    ({"scheme": "sum8"}, {"frame_id": 0x800}, r": expected a frame id in 0\.\.0x7ff, but got 2048"),
    ({"scheme": "sum8"}, {"length": 65}, r": expected a frame length of 1\.\.64 bytes, but got 65"),
    ("crc8", {}, r': expected a table with a scheme, but got "crc8"'),
]


@pytest.mark.parametrize("spec,kwargs,pattern", BAD)
def test_config_errors(spec, kwargs, pattern):
    args = dict(length=8, frame_id=0x123, is_extended=False, checksum_field=(0, 8, False), counter_field=None, where=W)
    args.update(kwargs)
    if isinstance(spec, dict) and str(spec.get("scheme", "")).startswith("autosar") and "checksum_field" not in kwargs:
        args["checksum_field"] = None
    with pytest.raises(ConfigError) as exc:
        e2e.build(spec, **args)
    msg = str(exc.value)
    assert msg.startswith(W) and "\n" not in msg and ": expected " in msg and ", but got " in msg, msg
    assert re.search(pattern, msg), msg


def test_autosar_fields_may_be_given_when_they_agree():
    row = e2e.build({"scheme": "autosar_p2", "data_id_list": IDS}, length=8, frame_id=1,
                    checksum_field=(7, 8, True), counter_field=(8, 4, False))  # byte 0 either way
    assert row[e2e.COL_SCHEME] == e2e.AUTOSAR_P2


def test_schemes_registry():
    assert {"crc8_sae_j1850", "crc8_h2f", "crc16_ccitt_false", "crc32", "autosar_p1", "autosar_p2",
            "autosar_p5", "xor8", "sum8", "crc", "none"} <= set(e2e.SCHEMES)
    assert len({e2e.NONE, e2e.CRC, e2e.AUTOSAR_P1, e2e.AUTOSAR_P2, e2e.AUTOSAR_P5, e2e.XOR, e2e.SUM}) == 7
    for sid, params in e2e.SCHEMES.values():
        assert isinstance(sid, int) and isinstance(params, dict)
