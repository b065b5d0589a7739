"""Fast CAN encode/decode through tables built once from the DBC.

cantools' ``encode_message`` costs 20-50 us a frame; the 1 kHz loop cannot afford that. At
start-up :class:`Codec` flattens every message of the (already checked) database into tuples
of ``(shift, mask, scale, offset, clamp interval)``; in the loop a frame is one Python
``int`` built with shifts and ORs, then ``int.to_bytes(dlc, "little")``.

Supported layout: little-endian (Intel) integer signals without multiplexing, which is what
``dbc/bevhil.dbc`` uses. Anything else raises :class:`~bevhil.errors.DbcError` when the
codec is built, never in the loop.

Encoding (physical -> raw), per signal, in the encoder's fixed signal order:

1. clamp to the signal's interval: the DBC ``[min|max]`` intersected with what the raw bits
   can carry (:func:`bevhil.canio.dbc.signal_range`);
2. ``+inf``/``-inf`` clamp to the upper/lower end, ``NaN`` is replaced by the value of the
   interval closest to 0; both count in ``nonfinite_count`` (and as clamped);
3. ``raw = round((value - offset) / scale)`` (Python ``round``: half to even, as cantools).

A signal that a message has but the encoder's order does not list is sent as its raw value
of physical 0 (clamped into its interval). A message with an 8-bit signal named
``Checksum`` on a byte boundary gets the CRC-8 SAE J1850 over all its other bytes in
ascending order (for MotorCommand: bytes 0..6, CRC in byte 7), see
:mod:`bevhil.canio.checksum`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence

import numpy as np

from bevhil.canio.checksum import CRC8_INIT, CRC8_TABLE, CRC8_XOROUT
from bevhil.canio.dbc import SIGNAL_MAP, cycle_times_ms, load_and_check, signal_range
from bevhil.errors import DbcError

__all__ = [
    "Reason",
    "COMMAND_MESSAGE",
    "COMMAND_SIGNALS",
    "CHECKSUM_SIGNAL",
    "MessageEncoder",
    "MessageDecoder",
    "Codec",
]

#: Name of the message the ECU commands the plant with.
COMMAND_MESSAGE = "MotorCommand"
#: Order of the values of :meth:`Codec.decode_command` and of the MotorCommand encoder.
COMMAND_SIGNALS = ("TorqueRequest", "SpeedRequest", "ControlMode", "Enable", "AliveCounter")
#: Name of the signal that carries the CRC of its message.
CHECKSUM_SIGNAL = "Checksum"


class Reason(enum.IntEnum):
    """Why a received MotorCommand frame was accepted or rejected (stable names and values).

    OK: accepted. WRONG_LENGTH: DLC is not the DBC length (8). BAD_CHECKSUM: CRC mismatch.
    COUNTER_REPEAT: same AliveCounter as the reference. COUNTER_JUMP: AliveCounter advanced
    by more than the tolerated step. OUT_OF_RANGE: request beyond the configured limits, or
    ControlMode not in the value table. NON_FINITE: a NaN/inf request (integer signals cannot
    carry one: no frame gives it). WRONG_ID: the frame is not a MotorCommand.
    """

    OK = 0
    WRONG_LENGTH = 1
    BAD_CHECKSUM = 2
    COUNTER_REPEAT = 3
    COUNTER_JUMP = 4
    OUT_OF_RANGE = 5
    NON_FINITE = 6
    WRONG_ID = 7


_OK = Reason.OK
_WRONG_LENGTH = Reason.WRONG_LENGTH
_BAD_CHECKSUM = Reason.BAD_CHECKSUM


class _Sig:
    """Flat description of one signal (build time only; the hot path uses tuples)."""

    __slots__ = ("name", "shift", "length", "mask", "signed", "scale", "offset", "lo", "hi",
                 "default", "raw_lo", "raw_hi", "choices", "is_int")

    def __init__(self, msg, sig, where: str):
        if sig.byte_order != "little_endian":
            raise DbcError(f"{where}: expected little_endian byte order, "
                           f"but got {sig.byte_order}")
        if sig.is_float:
            raise DbcError(f"{where}: expected an integer signal, but got an IEEE float signal")
        if sig.multiplexer_ids or sig.is_multiplexer:
            raise DbcError(f"{where}: expected a plain signal, but got a multiplexed one")
        if sig.scale == 0:
            raise DbcError(f"{where}: expected a non-zero scale, but got 0")
        self.name = sig.name
        self.shift = sig.start
        self.length = sig.length
        self.mask = (1 << sig.length) - 1
        self.signed = bool(sig.is_signed)
        self.scale: float = sig.scale
        self.offset: float = sig.offset
        if self.signed:
            self.raw_lo, self.raw_hi = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
        else:
            self.raw_lo, self.raw_hi = 0, self.mask
        lo, hi = signal_range(sig)
        if lo > hi:
            raise DbcError(f"{where}: expected [min|max] within the raw range, "
                           f"but got [{sig.minimum}|{sig.maximum}]")
        # Make sure the clamp interval ends round into the raw range (float error near
        # the ends, e.g. 42949672.95 / 0.01), so a clamped value can never wrap around.
        lo, hi = self._fit(lo, math.inf), self._fit(hi, -math.inf)
        self.lo, self.hi = float(lo), float(hi)
        self.default = min(max(0.0, self.lo), self.hi)
        self.choices = {int(k): str(v) for k, v in (sig.choices or {}).items()}
        self.is_int = (isinstance(sig.scale, int) and isinstance(sig.offset, int))

    def raw(self, value: float) -> int:
        return round((value - self.offset) / self.scale)

    def _fit(self, x: float, toward: float) -> float:
        for _ in range(64):
            if self.raw_lo <= self.raw(x) <= self.raw_hi:
                return x
            x = math.nextafter(x, toward)
        raise DbcError(f'signal "{self.name}": expected a clamp interval inside the raw range, '
                       f"but got {x}")  # pragma: no cover - needs absurd scaling

    def encode_table(self, bit: int):
        return (self.shift, self.mask, self.lo, self.hi, self.offset, self.scale,
                self.default, bit)

    def decode_table(self):
        sign = (1 << (self.length - 1)) if self.signed else 0
        full = (1 << self.length) if self.signed else 0
        return (self.shift, self.mask, sign, full, self.scale, self.offset)


def _signals_of(msg) -> dict[str, _Sig]:
    out = {}
    for sig in msg.signals:
        out[sig.name] = _Sig(msg, sig, f'signal "{sig.name}" in message "{msg.name}"')
    return out


class MessageEncoder:
    """Encoder of one message; values come in :attr:`signal_names` order.

    Attributes: ``name``, ``frame_id``, ``dlc``, ``is_extended_id``, ``signal_names``;
    after each :meth:`encode`, ``clamped`` is a bit mask of the values that were clamped or
    substituted (bit i = ``signal_names[i]``, 0 if none); ``clamp_count`` and
    ``nonfinite_count`` count values since construction.
    """

    __slots__ = ("name", "frame_id", "dlc", "is_extended_id", "signal_names", "_table",
                 "_const", "_crc_byte", "clamped", "clamp_count", "nonfinite_count", "_n",
                 "_sigs")

    def __init__(self, msg, signal_names: Sequence[str] | None = None):
        sigs = _signals_of(msg)
        crc = sigs.get(CHECKSUM_SIGNAL)
        self._crc_byte = -1
        if crc is not None:
            if crc.length != 8 or crc.shift % 8 or crc.signed:
                raise DbcError(f'signal "{CHECKSUM_SIGNAL}" in message "{msg.name}": expected '
                               f"an unsigned 8-bit signal on a byte boundary, but got "
                               f"{crc.length} bits at bit {crc.shift}")
            self._crc_byte = crc.shift // 8
        if signal_names is None:
            spec = SIGNAL_MAP.get(msg.name)
            order = [n for n in (spec.signals if spec else ()) if n in sigs]
            order += [n for n in sigs if n not in order]
            signal_names = [n for n in order if n != CHECKSUM_SIGNAL or crc is None]
        for n in signal_names:
            if n not in sigs:
                raise DbcError(f'message "{msg.name}": expected signal "{n}", '
                               f"but it is missing")
            if crc is not None and n == CHECKSUM_SIGNAL:
                raise DbcError(f'message "{msg.name}": expected signal "{n}" to be computed, '
                               f"but it was listed as an input")
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.dlc = msg.length
        self.is_extended_id = bool(msg.is_extended_frame)
        self.signal_names = tuple(signal_names)
        self._sigs = sigs
        self._n = len(self.signal_names)
        self._table = tuple(sigs[n].encode_table(1 << i) for i, n in enumerate(signal_names))
        const = 0
        for n, s in sigs.items():
            if n not in self.signal_names and n != CHECKSUM_SIGNAL:
                const |= (s.raw(s.default) & s.mask) << s.shift
        self._const = const
        self.clamped = 0
        self.clamp_count = 0
        self.nonfinite_count = 0

    def encode(self, values: Sequence[float]) -> bytes:
        """Encode physical ``values`` (in :attr:`signal_names` order) into ``dlc`` bytes.

        ``values`` may be a list, a tuple or a 1-D numpy array (converted with ``tolist``:
        Python floats compare and round several times faster than numpy scalars).
        """
        if type(values) is np.ndarray:
            values = values.tolist()
        if len(values) != self._n:
            raise ValueError(f'encoder "{self.name}": expected {self._n} values, '
                             f"but got {len(values)}")
        word = self._const
        clamped = 0
        for v, (shift, mask, lo, hi, off, sc, dflt, bit) in zip(values, self._table):
            if v > hi:
                if v == math.inf:
                    self.nonfinite_count += 1
                v = hi
                clamped |= bit
            elif v >= lo:
                pass
            elif v < lo:
                if v == -math.inf:
                    self.nonfinite_count += 1
                v = lo
                clamped |= bit
            else:  # NaN
                self.nonfinite_count += 1
                v = dflt
                clamped |= bit
            word |= (round((v - off) / sc) & mask) << shift
        if clamped:
            self.clamp_count += clamped.bit_count()
        self.clamped = clamped
        if self._crc_byte < 0:
            return word.to_bytes(self.dlc, "little")
        data = word.to_bytes(self.dlc, "little")
        table = CRC8_TABLE
        crc = CRC8_INIT
        k = self._crc_byte
        for b in data[:k]:
            crc = table[crc ^ b]
        for b in data[k + 1:]:
            crc = table[crc ^ b]
        return (word | ((crc ^ CRC8_XOROUT) << (8 * k))).to_bytes(self.dlc, "little")


class MessageDecoder:
    """Decoder of one message into physical values in :attr:`signal_names` order.

    Signals with an integer scale and offset (counters, flags, enums) decode to ``int``,
    others to ``float`` (``raw * scale + offset``, as cantools).
    """

    __slots__ = ("name", "frame_id", "dlc", "signal_names", "_table", "_crc_byte",
                 "choices", "_sigs")

    def __init__(self, msg, signal_names: Sequence[str] | None = None):
        sigs = _signals_of(msg)
        if signal_names is None:
            spec = SIGNAL_MAP.get(msg.name)
            order = [n for n in (spec.signals if spec else ()) if n in sigs]
            signal_names = order + [n for n in sigs if n not in order]
        for n in signal_names:
            if n not in sigs:
                raise DbcError(f'message "{msg.name}": expected signal "{n}", '
                               f"but it is missing")
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.dlc = msg.length
        self.signal_names = tuple(signal_names)
        self._sigs = sigs
        self._table = tuple(sigs[n].decode_table() for n in self.signal_names)
        crc = sigs.get(CHECKSUM_SIGNAL)
        self._crc_byte = crc.shift // 8 if crc is not None and crc.length == 8 else -1
        #: ``{signal name: {raw value: label}}`` for signals with a value table.
        self.choices = {n: s.choices for n, s in sigs.items() if s.choices}

    def decode(self, data: bytes | bytearray) -> tuple:
        """Physical values of ``data`` (missing bytes read as 0, extra bytes are ignored)."""
        word = int.from_bytes(data, "little")
        out = []
        for shift, mask, sign, full, sc, off in self._table:
            r = (word >> shift) & mask
            if r & sign:
                r -= full
            out.append(r * sc + off)
        return tuple(out)

    def decode_dict(self, data: bytes | bytearray) -> dict[str, float]:
        return dict(zip(self.signal_names, self.decode(data)))

    def checksum_ok(self, data: bytes | bytearray) -> bool:
        """True if the message has no Checksum signal, or its CRC matches ``data``."""
        k = self._crc_byte
        if k < 0:
            return True
        if len(data) != self.dlc:
            return False
        table = CRC8_TABLE
        crc = CRC8_INIT
        for b in data[:k]:
            crc = table[crc ^ b]
        for b in data[k + 1:]:
            crc = table[crc ^ b]
        return (crc ^ CRC8_XOROUT) == data[k]


class Codec:
    """All encoders and decoders of a database, built once at start-up.

    ``Codec(db)`` raises :class:`DbcError` if a message uses a layout the codec does not
    support (big-endian, float or multiplexed signals) or if MotorCommand lacks a signal of
    :data:`COMMAND_SIGNALS`.
    """

    def __init__(self, db):
        self.db = db
        #: ``{message name: cycle time in ms}`` of the cyclic messages, for the scheduler.
        self.cycle_times_ms = cycle_times_ms(db)
        self._msgs = {m.name: m for m in db.messages}
        self._decoders: dict[int, MessageDecoder] = {}
        for m in db.messages:
            self._decoders[m.frame_id] = MessageDecoder(m)
        cmd = self._msgs.get(COMMAND_MESSAGE)
        if cmd is None:
            raise DbcError(f'expected message "{COMMAND_MESSAGE}", but it is missing')
        self.command = MessageDecoder(cmd, COMMAND_SIGNALS)
        if self.command._crc_byte < 0:
            raise DbcError(f'message "{COMMAND_MESSAGE}": expected an 8-bit signal '
                           f'"{CHECKSUM_SIGNAL}", but it is missing')
        #: Frame id and DLC of MotorCommand.
        self.command_frame_id = cmd.frame_id
        self.command_dlc = cmd.length
        #: Raw values of ControlMode that have a name in the value table.
        self.control_modes = frozenset(self.command.choices.get("ControlMode", {}))
        sig = {s.name: s for s in cmd.signals}
        #: Physical interval each command signal can carry, ``{name: (lo, hi)}``.
        self.command_ranges = {n: signal_range(sig[n]) for n in COMMAND_SIGNALS}

    @classmethod
    def from_file(cls, path) -> Codec:
        """Load ``path`` strictly, check it against SIGNAL_MAP, and build the codec."""
        db, _ = load_and_check(path)
        return cls(db)

    @property
    def message_names(self) -> tuple[str, ...]:
        return tuple(self._msgs)

    def encoder(self, message_name: str,
                signal_names: Sequence[str] | None = None) -> MessageEncoder:
        """A new encoder for ``message_name``; ``signal_names`` defaults to the order of
        :data:`bevhil.canio.dbc.SIGNAL_MAP` (then any other DBC signal), without Checksum."""
        msg = self._msgs.get(message_name)
        if msg is None:
            raise DbcError(f'expected message "{message_name}", but it is missing')
        return MessageEncoder(msg, signal_names)

    def decoder(self, message_name: str,
                signal_names: Sequence[str] | None = None) -> MessageDecoder:
        msg = self._msgs.get(message_name)
        if msg is None:
            raise DbcError(f'expected message "{message_name}", but it is missing')
        return MessageDecoder(msg, signal_names)

    def decode_command(self, data: bytes | bytearray) -> tuple[Reason, tuple | None]:
        """Frame-level check and decode of a MotorCommand payload.

        Returns ``(Reason.WRONG_LENGTH, None)`` if ``len(data)`` is not the DBC length,
        ``(Reason.BAD_CHECKSUM, None)`` on a CRC mismatch, else ``(Reason.OK, values)`` with
        values in :data:`COMMAND_SIGNALS` order: ``(torque N*m, speed rpm, mode, enable,
        counter)``. Counter and range checks are the node's (:mod:`bevhil.node.kernel`).
        """
        dec = self.command
        if len(data) != dec.dlc:
            return _WRONG_LENGTH, None
        if not dec.checksum_ok(data):
            return _BAD_CHECKSUM, None
        return _OK, dec.decode(data)

    def decode(self, frame_id: int, data: bytes | bytearray) -> dict[str, float]:
        """``{signal: physical value}`` for any message of the database (tools and tests)."""
        dec = self._decoders.get(frame_id)
        if dec is None:
            raise KeyError(f"frame id 0x{frame_id:X}: expected a frame id of the DBC, "
                           f"but got an unknown one")
        return dec.decode_dict(data)
