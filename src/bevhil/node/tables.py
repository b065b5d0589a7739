"""A checked :class:`~bevhil.node.mapping.Mapping` flattened into arrays for the compiled cycle.

Messages are rows of ``msg`` (int64, columns ``M_*``); the signals of message ``m`` are
the bindings ``msg[m, M_B0] .. msg[m, M_B0] + msg[m, M_NB] - 1``, rows of ``bind`` (int64,
``B_*``) and ``bindf`` (float64, ``F_*``). Enumerations are ``(canonical, raw)`` rows of
``enum``; multiplexer values cycled by a tx message are ``muxv``; the bits no signal
covers (must be 0 on receive) are ``reserved`` (``msg[m, M_RES]`` is the offset of its
``M_LEN`` bytes); the E2E parameter rows are ``e2e`` (:mod:`bevhil.node.e2e`). Row 0 of
``msg`` is the command message, row 1 the control message (or a row with role
``ROLE_NONE``), then the tx messages in the mapping's order.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bevhil.errors import ConfigError
from bevhil.node import e2e as e2e_mod
from bevhil.node import quantities as q
from bevhil.node.mapping import Binding, Mapping, MessageMap

__all__ = ["NodeTables", "build_tables"]

# frame flags (rx/tx frame records and msg[:, M_FLAGS])
FL_EXT = 1
FL_FD = 2
FL_BRS = 4
FL_RTR = 8
FL_ERR = 16

ROLE_COMMAND = 0
ROLE_CONTROL = 1
ROLE_TX = 2
ROLE_NONE = 3

# msg columns
M_ROLE, M_BUS, M_ID, M_FLAGS, M_LEN, M_EVERY, M_PHASE, M_B0, M_NB = range(9)
M_MUXB, M_MUX0, M_NMUX, M_E2E, M_CTRB, M_MAXDELTA, M_RES, M_FAULTS, M_CTRMOD = range(9, 18)
MC = 18

# bind columns
K_QTY, K_CONST, K_COUNTER, K_CHECKSUM, K_MUX = range(5)
B_KIND, B_START, B_LEN, B_BE, B_SIGNED, B_MUX, B_QTY, B_CONV = range(8)
B_ENUM0, B_NENUM, B_HASSNA, B_SNA, B_RAWMIN, B_RAWMAX = range(8, 14)
BC = 14
# bindf columns
F_SCALE, F_OFFSET, F_MIN, F_MAX, F_FACTOR, F_ADD, F_CONST = range(7)
FC = 7

MAX_DATA = 64

#: outputs whose reading consumes the latched fault flags of a PlantStatus window
_FAULT_OUTPUTS = {"command_timeout", "checksum_error", "counter_error", "out_of_range",
                  "overrun", "battery_limit", "faults"}


@dataclasses.dataclass
class NodeTables:
    mapping: Mapping
    period_s: float
    msg: np.ndarray
    bind: np.ndarray
    bindf: np.ndarray
    enum: np.ndarray
    muxv: np.ndarray
    reserved: np.ndarray
    e2e: np.ndarray
    names: tuple[str, ...]
    bus_names: tuple[str, ...]

    @property
    def n_messages(self) -> int:
        return int(self.msg.shape[0])

    def index(self, name: str) -> int:
        return self.names.index(name)

    def schedule(self) -> list[tuple[str, int, int, int]]:
        """(message, frame id, every cycles, phase) of every tx message."""
        return [(self.names[m], int(self.msg[m, M_ID]), int(self.msg[m, M_EVERY]), int(self.msg[m, M_PHASE]))
                for m in range(self.n_messages) if self.msg[m, M_ROLE] == ROLE_TX]

    def bus_has_fd(self, bus: str) -> bool:
        """Whether any mapped message on *bus* is a CAN FD frame."""
        b = self.bus_names.index(bus)
        return any(self.msg[m, M_BUS] == b and self.msg[m, M_FLAGS] & FL_FD
                   for m in range(self.n_messages) if self.names[m])

    def rx_filters(self, bus: str) -> list[dict]:
        """python-can ``can_filters`` for the messages received on *bus* (exact ids)."""
        b = self.bus_names.index(bus)
        out = []
        for m in range(self.n_messages):
            row = self.msg[m]
            if row[M_ROLE] in (ROLE_COMMAND, ROLE_CONTROL) and row[M_BUS] == b:
                ext = bool(row[M_FLAGS] & FL_EXT)
                out.append({"can_id": int(row[M_ID]), "can_mask": 0x1FFFFFFF if ext else 0x7FF, "extended": ext})
        return out


def _every(cycle_ms: float, period_s: float, name: str) -> int:
    ratio = cycle_ms / 1000.0 / period_s
    every = round(ratio)
    if every < 1 or abs(ratio - every) > 1e-6 * max(1.0, ratio):
        raise ConfigError(
            f"loop.rate_hz: expected a rate at which every DBC cycle time is a whole number "
            f"of loop periods, but got {1 / period_s:g} Hz ({name}: {cycle_ms:g} ms = "
            f"{ratio:g} periods)"
        )
    return int(every)


def _bind_row(b: Binding, enum_rows: list[tuple[int, int]]) -> tuple[list[int], list[float]]:
    f = b.field
    kind = {"quantity": K_QTY, "const": K_CONST, "counter": K_COUNTER, "checksum": K_CHECKSUM,
            "multiplexer": K_MUX}[b.kind]
    qty = -1
    if b.kind == "quantity":
        qty = q.output_index(b.quantity) if b.quantity in q.OUTPUTS else q.input_index(b.quantity)
    elif b.kind == "const" and b.quantity:  # a constant input of a command
        qty = q.input_index(b.quantity)
    e0 = len(enum_rows)
    enum_rows.extend(b.enum)
    row = [kind, f.start, f.length, int(f.big_endian), int(f.signed), f.mux, qty, b.conv, e0,
           len(b.enum), int(b.sna is not None), 0 if b.sna is None else int(b.sna), f.raw_min, f.raw_max]
    frow = [f.scale, f.offset, f.minimum, f.maximum, b.factor, b.add, b.const]
    return row, frow


def build_tables(mapping: Mapping, period_s: float) -> NodeTables:
    """Flatten *mapping* for a loop of *period_s* (tx cycle times must be whole periods)."""
    bus_names = mapping.bus_names()
    msgs: list[MessageMap | None] = [mapping.command, mapping.control, *mapping.tx]
    nmsg = len(msgs)
    msg = np.zeros((nmsg, MC), dtype=np.int64)
    binds: list[list[int]] = []
    bindfs: list[list[float]] = []
    enum_rows: list[tuple[int, int]] = []
    muxv: list[int] = []
    reserved = bytearray()
    e2e_rows: list[np.ndarray] = []
    names: list[str] = []
    tx_i = 0
    # tx phases: message i of those with the same period gets phase i % every, ordered by id
    tx_order = sorted(range(len(mapping.tx)), key=lambda i: (mapping.tx[i].frame_id, i))
    phase_of = {i: n for n, i in enumerate(tx_order)}
    for m, mm in enumerate(msgs):
        row = msg[m]
        if mm is None:
            row[M_ROLE] = ROLE_NONE
            row[M_E2E] = row[M_CTRB] = row[M_MUXB] = -1
            names.append("")
            continue
        names.append(mm.name)
        row[M_ROLE] = {"command": ROLE_COMMAND, "control": ROLE_CONTROL, "tx": ROLE_TX}[mm.role]
        row[M_BUS] = bus_names.index(mm.bus)
        row[M_ID] = mm.frame_id
        row[M_FLAGS] = (FL_EXT if mm.extended else 0) | (FL_FD if mm.fd else 0) | (FL_BRS if mm.brs else 0)
        row[M_LEN] = mm.length
        if mm.role == "tx":
            every = _every(mm.cycle_ms, period_s, mm.name)
            row[M_EVERY] = every
            row[M_PHASE] = phase_of[tx_i] % every
            tx_i += 1
        row[M_B0] = len(binds)
        row[M_MUXB] = -1
        row[M_CTRB] = -1
        for b in mm.bindings:
            if b.kind == "multiplexer":
                row[M_MUXB] = len(binds)
            if b.kind == "counter":
                row[M_CTRB] = len(binds)
            if b.kind == "quantity" and b.quantity in _FAULT_OUTPUTS:
                row[M_FAULTS] = 1
            r, fr = _bind_row(b, enum_rows)
            binds.append(r)
            bindfs.append(fr)
        row[M_NB] = len(binds) - row[M_B0]
        row[M_MUX0] = len(muxv)
        muxv.extend(mm.mux_values)
        row[M_NMUX] = len(mm.mux_values)
        row[M_MAXDELTA] = mm.max_counter_delta
        row[M_RES] = len(reserved)
        reserved.extend(mm.reserved_mask)
        if mm.counter is not None:  # the counter's modulus: the E2E profile's (P1: 15), else 2^bits
            mod = 1 << mm.counter.length
            if mm.e2e_row is not None and mm.e2e_row[e2e_mod.COL_CNT_LEN] > 0:
                mod = int(mm.e2e_row[e2e_mod.COL_CNT_MOD])
            row[M_CTRMOD] = mod
        if mm.e2e_row is not None:
            e2e_rows.append(mm.e2e_row)
            row[M_E2E] = len(e2e_rows) - 1
        else:
            row[M_E2E] = -1
    e2e = np.zeros((max(1, len(e2e_rows)), e2e_mod.E2E_NP), dtype=np.int64)
    for i, e2e_row in enumerate(e2e_rows):
        e2e[i] = e2e_row
    return NodeTables(
        mapping=mapping,
        period_s=float(period_s),
        msg=msg,
        bind=np.array(binds, dtype=np.int64).reshape(-1, BC),
        bindf=np.array(bindfs, dtype=np.float64).reshape(-1, FC),
        enum=np.array(enum_rows or [(0, 0)], dtype=np.int64).reshape(-1, 2),
        muxv=np.array(muxv or [0], dtype=np.int64),
        reserved=np.frombuffer(bytes(reserved) or b"\0", dtype=np.uint8).copy(),
        e2e=e2e,
        names=tuple(names),
        bus_names=bus_names,
    )


def describe(tables: NodeTables) -> str:  # pragma: no cover - debugging aid
    lines = []
    for m, name in enumerate(tables.names):
        row = tables.msg[m]
        lines.append(f"{m}: {name or '-'} role {row[M_ROLE]} id {row[M_ID]:#x} len {row[M_LEN]} every {row[M_EVERY]}")
    return "\n".join(lines)

