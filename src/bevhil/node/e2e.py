"""End-to-end protection of CAN frames: checksums and alive counters, one int64 row per message.

:func:`build` turns a user's spec (a TOML table, e.g. ``{"scheme": "crc8_sae_j1850"}``) into
a row of ``E2E_NP`` int64; rows of several messages stack into a 2-D table. The kernels
:func:`protect`, :func:`verify` and :func:`read_counter` read only the row and the frame:
no Python objects, no allocation. A CRC's 16-entry nibble table lives in the row itself
(``COL_TABLE``), so one row is all a kernel needs.

Schemes (``SCHEMES`` maps preset names to ``(scheme id, default params)``):

* ``CRC``: any Rocksoft-model CRC of width 1..64 (poly, init, xorout, refin, refout);
  presets after Greg Cook's "Catalogue of parametrised CRC algorithms" and AUTOSAR SWS CRC
  Library (R22-11): ``crc8_sae_j1850`` (CRC-8/SAE-J1850, 7.2.1.1, check 0x4B),
  ``crc8_h2f`` (CRC-8/AUTOSAR, 7.2.1.2, check 0xDF), ``crc16_ccitt_false``
  (CRC-16/IBM-3740, 7.2.2.1, check 0x29B1), ``crc32`` (CRC-32/ISO-HDLC, 7.2.3.1, check
  0xCBF43926); ``crc`` takes width/poly/init/xorout/refin/refout from the user.
* ``XOR`` (``xor8``): bytewise XOR; ``SUM`` (``sum8``): byte sum mod 2**width.
  Both: ``(init op bytes...) ^ xorout``.
* ``AUTOSAR_P1/P2/P5``: AUTOSAR SWS E2E Library (R22-11), "Specification of E2E Profile
  1 / 2 / 5"; the profile fixes layout, CRC and Data ID handling (see :func:`build`).
* ``NONE``: counter only, :func:`verify` always passes.

Covered bytes, in order: [P1 Data ID bytes] [frame id, ``id_bytes = "before"``] the frame
bytes ``first_byte..last_byte`` (default the whole frame) without the bytes the checksum
field touches (``cover = "skip"``, default) or with the checksum field's bits zeroed
(``cover = "zero"``) [frame id, ``"after"``] [P2 ``DataIDList[counter]`` / P5 Data ID low,
high]. The frame id goes low byte first: 2 bytes, 4 for a 29-bit id.

Row layout: the ``COL_*`` constants (field positions as in :mod:`bevhil.node.bits`, CRC
parameters, Data IDs, the 16-entry nibble table at ``COL_TABLE``); ``COL_LAST`` -1 means
"the frame's last byte", ``COL_CNT_LEN`` 0 "no counter".
"""

from __future__ import annotations

import builtins
from typing import Any

import numpy as np

from bevhil._jit import njit
from bevhil.config.fields import show
from bevhil.errors import ConfigError
from bevhil.node.bits import bit_positions, check_fits, field_bytes, field_mask, get_raw, set_raw

__all__ = ["E2E_NP", "NONE", "CRC", "AUTOSAR_P1", "AUTOSAR_P2", "AUTOSAR_P5", "XOR", "SUM",
           "SCHEMES", "build", "protect", "verify", "read_counter"]

# scheme ids
NONE, CRC, AUTOSAR_P1, AUTOSAR_P2, AUTOSAR_P5, XOR, SUM = range(7)
# AUTOSAR E2E_P01DataIDMode (values of the standard's enumeration)
P1_BOTH, P1_ALT, P1_LOW, P1_NIBBLE = range(4)
COVER_SKIP, COVER_ZERO = 0, 1
ID_NONE, ID_BEFORE, ID_AFTER = 0, 1, 2

# row layout: columns of the int64 row
COL_SCHEME = 0
COL_CK_START, COL_CK_LEN, COL_CK_BE, COL_CK_B0, COL_CK_B1 = 1, 2, 3, 4, 5  # checksum field, its bytes
COL_CNT_START, COL_CNT_LEN, COL_CNT_BE, COL_CNT_MOD = 6, 7, 8, 9  # counter (COL_CNT_LEN 0: none)
COL_COVER, COL_FIRST, COL_LAST = 10, 11, 12  # COL_LAST -1: the frame's last byte
COL_ID_MODE, COL_ID_NBYTES = 13, 14
COL_WIDTH, COL_POLY, COL_INIT, COL_XOROUT, COL_REFIN, COL_REFOUT = 15, 16, 17, 18, 19, 20
COL_DATA_ID, COL_DATA_ID_MODE, COL_NIBBLE = 21, 22, 23  # P1/P5 Data ID, P1 mode, P1 nibble bit
COL_MIN_LEN, COL_FRAME_ID, COL_EXTENDED, COL_LENGTH = 24, 25, 26, 27
COL_DATA_ID_LIST = 28  # 16 entries (P2)
COL_TABLE = 44  # 16 entries: CRC nibble table (uint64 bit patterns)
E2E_NP = 60

_CRC_KEYS = ("width", "poly", "init", "xorout", "refin", "refout")
_LAYOUT_KEYS = {"cover", "first_byte", "last_byte", "id_bytes"}
SCHEMES: dict[str, tuple[int, dict[str, Any]]] = {
    "none": (NONE, {}),
    "crc": (CRC, dict(init=0, xorout=0, refin=False, refout=False)),
    "crc8_sae_j1850": (CRC, dict(width=8, poly=0x1D, init=0xFF, xorout=0xFF, refin=False, refout=False)),
    "crc8_h2f": (CRC, dict(width=8, poly=0x2F, init=0xFF, xorout=0xFF, refin=False, refout=False)),
    "crc16_ccitt_false": (CRC, dict(width=16, poly=0x1021, init=0xFFFF, xorout=0, refin=False, refout=False)),
    "crc32": (CRC, dict(width=32, poly=0x04C11DB7, init=0xFFFFFFFF, xorout=0xFFFFFFFF, refin=True, refout=True)),
    "autosar_p1": (AUTOSAR_P1, dict(data_id_mode="both", crc_offset=0, counter_offset=8, data_id_nibble_offset=12)),
    "autosar_p2": (AUTOSAR_P2, {}),
    "autosar_p5": (AUTOSAR_P5, dict(offset=0)),
    "xor8": (XOR, dict(init=0, xorout=0)),
    "sum8": (SUM, dict(width=8, init=0, xorout=0)),
}
_USER_KEYS = {NONE: set(), CRC: set(_LAYOUT_KEYS), XOR: _LAYOUT_KEYS | {"init", "xorout"},
              SUM: _LAYOUT_KEYS | {"width", "init", "xorout"},
              AUTOSAR_P1: {"data_id", "data_id_mode", "crc_offset", "counter_offset", "data_id_nibble_offset"},
              AUTOSAR_P2: {"data_id_list"}, AUTOSAR_P5: {"data_id", "offset"}}
# the profiles' CRCs: P1 is Crc_CalculateCRC8 (SAE J1850) started with 0xFF in non-first-call
# mode and XORed with 0xFF at the end, i.e. register init 0, xorout 0 (CRC-8/GSM-A parameters)
_PROFILE_CRC = {AUTOSAR_P1: (8, 0x1D, 0x00, 0x00), AUTOSAR_P2: (8, 0x2F, 0xFF, 0xFF),
                AUTOSAR_P5: (16, 0x1021, 0xFFFF, 0x0000)}

_U0, _U1, _U4, _U15, _UFF = np.uint64(0), np.uint64(1), np.uint64(4), np.uint64(15), np.uint64(0xFF)


# ---------------------------------------------------------------- kernels


@njit
def _reflect(x, width):
    r = _U0
    for _ in range(width):
        r = (r << _U1) | (x & _U1)
        x >>= _U1
    return r


@njit
def _start(p, s):
    if s == XOR or s == SUM:
        return np.uint64(p[COL_INIT])
    w = p[COL_WIDTH]
    if p[COL_REFIN]:
        return _reflect(np.uint64(p[COL_INIT]), w)  # right-aligned, reflected register
    return np.uint64(p[COL_INIT]) << np.uint64(64 - w)  # left-aligned register


@njit
def _feed(p, s, acc, b):
    """Shift one byte ``b`` (uint64 0..255) into the accumulator, nibble-wise for a CRC."""
    if s == XOR:
        return acc ^ b
    if s == SUM:
        return acc + b
    if p[COL_REFIN]:
        acc ^= b
        acc = (acc >> _U4) ^ np.uint64(p[COL_TABLE + np.int64(acc & _U15)])
        return (acc >> _U4) ^ np.uint64(p[COL_TABLE + np.int64(acc & _U15)])
    acc ^= b << np.uint64(56)
    acc = (acc << _U4) ^ np.uint64(p[COL_TABLE + np.int64(acc >> np.uint64(60))])
    return (acc << _U4) ^ np.uint64(p[COL_TABLE + np.int64(acc >> np.uint64(60))])


@njit
def _final(p, s, acc):
    w = p[COL_WIDTH]
    m = np.uint64(0xFFFFFFFFFFFFFFFF) if w >= 64 else (_U1 << np.uint64(w)) - _U1
    if s == CRC or s == AUTOSAR_P1 or s == AUTOSAR_P2 or s == AUTOSAR_P5:
        if p[COL_REFIN]:
            acc = acc if p[COL_REFOUT] else _reflect(acc, w)
        else:
            acc = acc >> np.uint64(64 - w)
            acc = _reflect(acc, w) if p[COL_REFOUT] else acc
    return (acc ^ np.uint64(p[COL_XOROUT])) & m


@njit
def _digest(p, data, n, frame_id, counter):
    """The checksum of the covered bytes (see the module docstring for their order)."""
    s = p[COL_SCHEME]
    acc = _start(p, s)
    did = np.uint64(p[COL_DATA_ID])
    lo, hi = did & _UFF, (did >> np.uint64(8)) & _UFF
    if s == AUTOSAR_P1:
        mode = p[COL_DATA_ID_MODE]
        if mode == P1_ALT:
            acc = _feed(p, s, acc, lo if counter % 2 == 0 else hi)
        else:
            acc = _feed(p, s, acc, lo)
            if mode == P1_BOTH:
                acc = _feed(p, s, acc, hi)
            elif mode == P1_NIBBLE:
                acc = _feed(p, s, acc, _U0)
    fid = np.uint64(frame_id)
    if p[COL_ID_MODE] == ID_BEFORE:
        for k in range(p[COL_ID_NBYTES]):
            acc = _feed(p, s, acc, (fid >> np.uint64(8 * k)) & _UFF)
    last = n - 1 if p[COL_LAST] < 0 else min(p[COL_LAST], n - 1)
    b0, b1 = p[COL_CK_B0], p[COL_CK_B1]
    for i in range(p[COL_FIRST], last + 1):
        v = np.uint64(data[i])
        if b0 <= i <= b1:
            if p[COL_COVER] == COVER_SKIP:
                continue
            v &= ~np.uint64(field_mask(p[COL_CK_START], p[COL_CK_LEN], p[COL_CK_BE] != 0, i)) & _UFF
        acc = _feed(p, s, acc, v)
    if p[COL_ID_MODE] == ID_AFTER:
        for k in range(p[COL_ID_NBYTES]):
            acc = _feed(p, s, acc, (fid >> np.uint64(8 * k)) & _UFF)
    if s == AUTOSAR_P2:
        acc = _feed(p, s, acc, np.uint64(p[COL_DATA_ID_LIST + (counter & 15)]) & _UFF)
    elif s == AUTOSAR_P5:
        acc = _feed(p, s, acc, lo)
        acc = _feed(p, s, acc, hi)
    return _final(p, s, acc)


@njit
def read_counter(p, data):
    """The alive counter's raw value, -1 when the row has none (or ``data`` is too short)."""
    if p[COL_CNT_LEN] == 0 or len(data) < p[COL_MIN_LEN]:
        return np.int64(-1)
    return np.int64(get_raw(data, p[COL_CNT_START], p[COL_CNT_LEN], p[COL_CNT_BE] != 0))


@njit
def protect(p, data, n, frame_id, counter):
    """Write ``counter`` (mod the counter's range: 2**bits, 15 for P1) and then the checksum.

    ``n``: the frame's length in bytes (``data`` may be longer); ``frame_id``: its id (used
    when the row covers id bytes). Returns 0, or 1 (nothing written) when the frame is
    shorter than the fields need.
    """
    n = min(n, len(data))
    if n < p[COL_MIN_LEN]:
        return np.int64(1)
    c = np.int64(0)
    if p[COL_CNT_LEN] > 0:
        c = np.int64(counter) % p[COL_CNT_MOD]
        set_raw(data, p[COL_CNT_START], p[COL_CNT_LEN], p[COL_CNT_BE] != 0, c)
    s = p[COL_SCHEME]
    if s == NONE:
        return np.int64(0)
    if s == AUTOSAR_P1 and p[COL_DATA_ID_MODE] == P1_NIBBLE:
        set_raw(data, p[COL_NIBBLE], 4, False, (p[COL_DATA_ID] >> 8) & 15)
    v = _digest(p, data, n, frame_id, c)
    set_raw(data, p[COL_CK_START], p[COL_CK_LEN], p[COL_CK_BE] != 0, v)
    return np.int64(0)


@njit
def verify(p, data, n, frame_id):
    """0 when the frame's checksum (and, for P1, counter range and Data ID nibble) is right, else 1."""
    n = min(n, len(data))
    if n < p[COL_MIN_LEN]:
        return np.int64(1)
    s = p[COL_SCHEME]
    if s == NONE:
        return np.int64(0)
    c = read_counter(p, data) if p[COL_CNT_LEN] > 0 else np.int64(0)
    if s == AUTOSAR_P1:
        if c > 14:
            return np.int64(1)
        if p[COL_DATA_ID_MODE] == P1_NIBBLE and np.int64(get_raw(data, p[COL_NIBBLE], 4, False)) != (
                (p[COL_DATA_ID] >> 8) & 15):
            return np.int64(1)
    v = _digest(p, data, n, frame_id, c)
    return np.int64(0) if v == get_raw(data, p[COL_CK_START], p[COL_CK_LEN], p[COL_CK_BE] != 0) else np.int64(1)


# ---------------------------------------------------------------- building a row

_REQUIRED = object()


def _i64(x: int) -> int:
    """A uint64 bit pattern as the int64 the row stores."""
    return x - (1 << 64) if x >= 1 << 63 else x


def _nibble_table(width: int, poly: int, refin: bool) -> list[int]:
    """``T[i]``: the register change of shifting the nibble ``i`` through the polynomial."""
    m64, out = (1 << 64) - 1, []
    if refin:  # right-aligned, reflected polynomial, LSB first
        rp = int(format(poly, f"0{width}b")[::-1], 2)
        for i in range(16):
            r = i
            for _ in range(4):
                r = (r >> 1) ^ rp if r & 1 else r >> 1
            out.append(r)
    else:  # left-aligned in 64 bits, MSB first
        pa = poly << (64 - width)
        for i in range(16):
            r = i << 60
            for _ in range(4):
                r = ((r << 1) ^ pa) & m64 if r >> 63 else (r << 1) & m64
            out.append(r)
    return out


def _show_field(f: tuple[int, int, bool]) -> str:
    return f"{f[1]} bits {'big' if f[2] else 'little'}-endian at start bit {f[0]}"


class _Spec:
    """The user's keys (over the preset's defaults), checked one at a time."""

    def __init__(self, params: dict, where: str) -> None:
        self.params, self.where = params, where

    def err(self, key: str, expected: str, got: Any) -> ConfigError:
        shown = got if isinstance(got, str) and got.startswith("<") else show(got)
        return ConfigError(f"{self.where}.{key}: expected {expected}, but got {shown}")

    def get(self, key: str, expected: str, default: Any = _REQUIRED) -> Any:
        value = self.params.get(key, default)
        if value is _REQUIRED:
            raise self.err(key, expected, "<none>")
        return value

    def int(self, key: str, lo: int, hi: int, default: Any = _REQUIRED, multiple: int = 1) -> int:
        fmt = (lambda v: f"{v:#x}" if v else "0") if hi > 255 else str
        what = f"an integer in {fmt(lo)}..{fmt(hi)}" + (f", a multiple of {multiple}" if multiple > 1 else "")
        v = self.get(key, what, default)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi or v % multiple:
            raise self.err(key, what, v)
        return int(v)

    def bool(self, key: str) -> bool:
        v = self.get(key, "true or false")
        if not isinstance(v, bool):
            raise self.err(key, "true or false", v)
        return v

    # builtins.int: the method int above shadows the type in this class body
    def choice(self, key: str, choices: tuple[str, ...], default: Any = _REQUIRED) -> builtins.int:
        what = "one of " + ", ".join(f'"{c}"' for c in choices)
        v = self.get(key, what, default)
        if not isinstance(v, str) or v.lower() not in choices:
            raise self.err(key, what, v)
        return choices.index(v.lower())


def _as_field(x: Any, what: str, length: int) -> tuple[int, int, bool] | None:
    """(start_bit, length, big_endian) of a 3-tuple, a bevhil Field or a cantools Signal."""
    if x is None:
        return None
    if isinstance(x, (tuple, list)) and len(x) == 3:
        start, ln, be = x
    elif hasattr(x, "start") and hasattr(x, "length"):
        start, ln = x.start, x.length
        be = x.big_endian if hasattr(x, "big_endian") else getattr(x, "byte_order", "") == "big_endian"
    else:
        raise ConfigError(f"{what}: expected (start_bit, length, big_endian) or a signal, but got {x!r}")
    check_fits(start, ln, bool(be), length, what)
    return int(start), int(ln), bool(be)


def build(spec: dict, *, length: int, frame_id: int, is_extended: bool = False, checksum_field: Any = None,
          counter_field: Any = None, where: str = "e2e") -> np.ndarray:
    """The int64 row (``E2E_NP`` long) that protects one message; ConfigError if anything is off.

    ``checksum_field`` / ``counter_field``: (start_bit, length, big_endian) as in
    :mod:`bevhil.node.bits`, or an object with ``start``, ``length`` and ``big_endian`` /
    ``byte_order`` (a mapping Field, a cantools Signal); None when the DBC has none.
    CRC/XOR/SUM need a checksum field as wide as the scheme; the counter is optional (1..16
    bits). The AUTOSAR profiles fix both (offsets in bits, given fields must agree):

    * ``autosar_p1``: CRC byte at ``crc_offset`` (multiple of 8, default 0), counter nibble
      (0..14) at ``counter_offset`` (multiple of 4, default 8), ``data_id`` (16 bits),
      ``data_id_mode`` both/alt/low/nibble (nibble: Data ID bits 8..11 sent at
      ``data_id_nibble_offset``, default 12).
    * ``autosar_p2``: CRC in byte 0, counter in the low nibble of byte 1, ``data_id_list``
      (16 bytes; the counter picks the Data ID).
    * ``autosar_p5``: CRC 16 bits little-endian at ``offset`` (multiple of 8, default 0),
      counter the next byte, ``data_id`` (16 bits).
    """
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: expected a table with a scheme, but got {show(spec)}")
    name = spec.get("scheme")
    if not isinstance(name, str) or name not in SCHEMES:
        raise ConfigError(f"{where}.scheme: expected one of {', '.join(SCHEMES)}, "
                          f"but got {'<none>' if name is None else show(name)}")
    sid, defaults = SCHEMES[name]
    allowed = _USER_KEYS[sid] | (set(_CRC_KEYS) if name == "crc" else set())
    for key in spec:
        if key != "scheme" and key not in allowed:
            keys = ", ".join(sorted(allowed)) or "none"
            raise ConfigError(f"{where}.{key}: expected one of the keys of scheme {name} ({keys}), "
                              f"but got the unknown key {key!r}")
    if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or not 1 <= length <= 64:
        raise ConfigError(f"{where}: expected a frame length of 1..64 bytes, but got {length!r}")
    id_max = 0x1FFFFFFF if is_extended else 0x7FF
    if isinstance(frame_id, bool) or not isinstance(frame_id, (int, np.integer)) or not 0 <= frame_id <= id_max:
        raise ConfigError(f"{where}: expected a frame id in 0..{id_max:#x}, but got {frame_id!r}")
    sp = _Spec({**defaults, **spec}, where)
    ck = _as_field(checksum_field, f"{where} checksum field", length)
    cnt = _as_field(counter_field, f"{where} counter field", length)
    row = np.zeros(E2E_NP, np.int64)
    cover, first, last, id_mode, mod, extra = COVER_SKIP, 0, -1, ID_NONE, 0, []
    w = poly = init = xorout = 0
    refin = refout = False
    if sid in _PROFILE_CRC:
        w, poly, init, xorout = _PROFILE_CRC[sid]
        if sid == AUTOSAR_P1:
            data_id = sp.int("data_id", 0, 0xFFFF)
            mode = sp.choice("data_id_mode", ("both", "alt", "low", "nibble"))
            off = sp.int("crc_offset", 0, 8 * length - 8, multiple=8)
            fixed = (off, 8, False), (sp.int("counter_offset", 0, 8 * length - 4, multiple=4), 4, False)
            mod = 15
            if mode == P1_NIBBLE:
                if data_id > 0x0FFF:
                    raise sp.err("data_id", "a Data ID in 0..0xfff (data_id_mode nibble)", data_id)
                row[COL_NIBBLE] = sp.int("data_id_nibble_offset", 0, 8 * length - 4, multiple=4)
                extra.append(("Data ID nibble", (int(row[COL_NIBBLE]), 4, False)))
            elif "data_id_nibble_offset" in spec:
                raise sp.err("data_id_nibble_offset", "no data_id_nibble_offset unless data_id_mode is nibble",
                             spec["data_id_nibble_offset"])
            row[COL_DATA_ID], row[COL_DATA_ID_MODE] = data_id, mode
        elif sid == AUTOSAR_P2:
            ids = sp.get("data_id_list", "a list of 16 Data IDs 0..255")
            if isinstance(ids, (bytes, bytearray)):
                ids = list(ids)
            if (not isinstance(ids, (list, tuple)) or len(ids) != 16
                    or not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 255 for v in ids)):
                raise sp.err("data_id_list", "a list of 16 Data IDs 0..255",
                             list(ids) if isinstance(ids, tuple) else ids)
            if length < 2:
                raise ConfigError(f"{where}: expected a frame of at least 2 bytes for {name}, but got {length}")
            row[COL_DATA_ID_LIST:COL_DATA_ID_LIST + 16] = ids
            fixed, mod = ((0, 8, False), (8, 4, False)), 16
        else:
            if length < 3:
                raise ConfigError(f"{where}: expected a frame of at least 3 bytes for {name}, but got {length}")
            row[COL_DATA_ID] = sp.int("data_id", 0, 0xFFFF)
            off = sp.int("offset", 0, 8 * length - 24, multiple=8)
            fixed, mod = ((off, 16, False), (off + 16, 8, False)), 256
        for given, want, what in ((ck, fixed[0], "checksum field"), (cnt, fixed[1], "counter field")):
            if given is not None and bit_positions(*given) != bit_positions(*want):
                raise ConfigError(f"{where} {what}: expected the {name} layout ({_show_field(want)}), "
                                  f"but got {_show_field(given)}")
        ck, cnt = fixed
    elif sid != NONE:
        if ck is None:
            raise ConfigError(f"{where}: expected a checksum field (the checksum signal) for scheme {name}, "
                              "but got none")
        w = 8 if sid == XOR else sp.int("width", 1, 64)
        top = (1 << w) - 1
        if sid == CRC:
            poly = sp.int("poly", 1, top)
            refin, refout = sp.bool("refin"), sp.bool("refout")
        init, xorout = sp.int("init", 0, top), sp.int("xorout", 0, top)
        if ck[1] != w:
            raise ConfigError(f"{where} checksum field: expected {w} bits (the width of {name}), but got {ck[1]} bits")
        cover = sp.choice("cover", ("skip", "zero"), "skip")
        first = sp.int("first_byte", 0, length - 1, 0)
        last = sp.int("last_byte", first, length - 1) if "last_byte" in spec else -1
        id_mode = sp.choice("id_bytes", ("none", "before", "after"), "none")
        skipped = set(field_bytes(*ck)) if cover == COVER_SKIP else set()
        if not set(range(first, (length - 1 if last < 0 else last) + 1)) - skipped:
            raise ConfigError(f"{where}: expected at least one byte covered by the checksum, but got none "
                              f"(bytes {first}..{length - 1 if last < 0 else last} less the checksum's)")
    if cnt is not None and sid not in _PROFILE_CRC:
        if cnt[1] > 16:
            raise ConfigError(f"{where} counter field: expected 1..16 bits, but got {cnt[1]} bits")
        mod = 1 << cnt[1]
    fields = [(n, f) for n, f in (("checksum field", ck if sid != NONE else None), ("counter field", cnt))
              if f is not None] + extra
    for i, (na, fa) in enumerate(fields):
        for nb, fb in fields[i + 1:]:
            if set(bit_positions(*fa)) & set(bit_positions(*fb)):
                raise ConfigError(f"{where} {nb}: expected bits apart from the {na} ({_show_field(fa)}), "
                                  f"but got {_show_field(fb)}")
    if (sid != NONE and ck is not None and cnt is not None and cover == COVER_SKIP
            and set(field_bytes(*cnt)) & set(field_bytes(*ck))):
        raise ConfigError(f"{where} counter field: expected it outside the checksum's bytes {field_bytes(*ck)} "
                          f'(or cover = "zero"), but got {_show_field(cnt)}')
    need = max((field_bytes(*f)[-1] for _, f in fields), default=-1) + 1
    row[COL_SCHEME], row[COL_COVER], row[COL_FIRST], row[COL_LAST] = sid, cover, first, last
    row[COL_MIN_LEN] = max(need, last + 1)
    row[COL_ID_MODE], row[COL_ID_NBYTES] = id_mode, 4 if is_extended else 2
    row[COL_FRAME_ID], row[COL_EXTENDED], row[COL_LENGTH] = frame_id, bool(is_extended), length
    if sid != NONE:
        assert ck is not None  # the profiles fix it; the other schemes raised above without one
        row[COL_CK_START], row[COL_CK_LEN], row[COL_CK_BE] = ck
        row[COL_CK_B0], row[COL_CK_B1] = field_bytes(*ck)[0], field_bytes(*ck)[-1]
        row[COL_WIDTH], row[COL_POLY], row[COL_INIT], row[COL_XOROUT] = w, _i64(poly), _i64(init), _i64(xorout)
        row[COL_REFIN], row[COL_REFOUT] = refin, refout
        if sid not in (XOR, SUM):
            row[COL_TABLE:COL_TABLE + 16] = [_i64(t) for t in _nibble_table(w, poly, refin)]
    else:
        row[COL_CK_B0], row[COL_CK_B1] = -1, -2
    if cnt is not None:
        row[COL_CNT_START], row[COL_CNT_LEN], row[COL_CNT_BE], row[COL_CNT_MOD] = cnt[0], cnt[1], cnt[2], mod
    return row
