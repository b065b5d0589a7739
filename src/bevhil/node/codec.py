"""``TableCodec``: encode and decode a mapping's messages by name, through the node's tables.

The same compiled encoder and checker the plant node runs (:func:`bevhil.node.kernel.encode_message`,
:func:`bevhil.node.kernel.check_frame`), with dictionaries of SI quantities on the Python side,
for whatever plays the other end: the reference ECU, the pytest harness, tests. Inputs and
outputs are named as in :mod:`bevhil.node.quantities`; enumerations by member name.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping as MappingABC

import numpy as np

from bevhil.errors import ConfigError
from bevhil.node import kernel as kn
from bevhil.node import quantities as q
from bevhil.node.mapping import Mapping
from bevhil.node.tables import FL_EXT, FL_FD, M_FLAGS, M_ID, M_LEN, MAX_DATA, NodeTables, build_tables

__all__ = ["TableCodec"]


class TableCodec:
    """Encode/decode for the messages of *tables* (or of *mapping* at *period_s*).

    Thread-safe: encode and check share scratch arrays, so they hold a lock (the harness
    encodes commands on the test's thread while its listener decodes statuses)."""

    def __init__(self, tables: NodeTables | Mapping, period_s: float = 1e-3):
        if isinstance(tables, Mapping):
            tables = build_tables(tables, period_s)
        self.tables = tables
        self._ms = np.zeros((tables.n_messages, kn.MSC), dtype=np.int64)
        self._vals = np.zeros(max(len(q.OUTPUTS), len(q.INPUTS)))
        self._data = np.zeros(MAX_DATA, dtype=np.uint8)
        self._lock = threading.Lock()
        self._by_key = {}
        for m in range(tables.n_messages):
            if tables.names[m]:
                row = tables.msg[m]
                self._by_key[(int(row[M_ID]), bool(row[M_FLAGS] & FL_EXT))] = m

    def index(self, name: str) -> int:
        try:
            return self.tables.names.index(name)
        except ValueError:
            raise ConfigError(f"message: expected one of {', '.join(n for n in self.tables.names if n)}, "
                              f"but got {name!r}") from None

    def frame_id(self, name: str) -> int:
        return int(self.tables.msg[self.index(name), M_ID])

    def is_extended(self, name: str) -> bool:
        return bool(self.tables.msg[self.index(name), M_FLAGS] & FL_EXT)

    def is_fd(self, name: str) -> bool:
        return bool(self.tables.msg[self.index(name), M_FLAGS] & FL_FD)

    def length(self, name: str) -> int:
        return int(self.tables.msg[self.index(name), M_LEN])

    def _vector(self, names: dict, values: MappingABC[str, float | str]) -> np.ndarray:
        v = self._vals
        v[:] = math.nan
        for key, value in values.items():
            if key not in names:
                raise ConfigError(f"value: expected one of {', '.join(names)}, but got {key!r}")
            family = names[key][0]
            if family.startswith("enum:") and isinstance(value, str):
                value = q.ENUMS[family[5:]].index(value)
            v[list(names).index(key)] = float(value)
        return v

    def encode(self, name: str, values: MappingABC[str, float | str], counter: int | None = None) -> bytes:
        """The frame of message *name* carrying *values* (SI, by quantity name).

        For a message the plant receives the names are inputs (torque_request, mode, ...),
        for one it sends, outputs. Counter and checksum are filled in (*counter*, else
        the codec's own, advancing per call)."""
        m = self.index(name)
        rx = self.tables.msg[m, 0] in (0, 1)
        t = self.tables
        with self._lock:
            vec = self._vector(q.INPUTS if rx else q.OUTPUTS, values)
            if counter is not None:
                self._ms[m, kn.MS_COUNTER] = int(counter)
            data = self._data
            kn.encode_message(t.msg, t.bind, t.bindf, t.enum, t.muxv, t.e2e, self._ms, m, vec,
                              data)
            return data[: t.msg[m, M_LEN]].tobytes()

    def check(self, frame_id: int, data: bytes | bytearray, *, extended: bool = False, fd: bool = False,
              rtr: bool = False) -> tuple[str, str, dict[str, float]]:
        """(message name, reason name, decoded SI values) of a received frame, as the node
        checks it (counter not checked: no reference). Unknown frames give ("", "WRONG_ID", {})."""
        m = self._by_key.get((int(frame_id), bool(extended)))
        if m is None:
            return "", "WRONG_ID", {}
        t = self.tables
        rx = t.msg[m, 0] in (0, 1)
        names = list(q.INPUTS if rx else q.OUTPUTS)
        n = min(len(data), MAX_DATA)
        flags = (FL_FD if fd else 0) | (kn.FL_RTR if rtr else 0) | (FL_EXT if extended else 0)
        with self._lock:
            buf = self._data
            buf[:n] = np.frombuffer(bytes(data[:n]), dtype=np.uint8)
            vals = self._vals
            vals[:] = math.nan
            reason, _ = kn.check_frame(t.msg, t.bind, t.bindf, t.enum, t.reserved, t.e2e, m, flags,
                                       n, buf, vals, -1)
            out = {names[i]: float(vals[i]) for i in range(len(names)) if not math.isnan(vals[i])}
        return t.names[m], kn.REASON_NAMES[reason], out

    def decode(self, frame_id: int, data: bytes, *, extended: bool = False) -> dict[str, float]:
        """The SI values of a frame (whatever its checks say; invalid signals are left out)."""
        m = self._by_key.get((int(frame_id), bool(extended)))
        fd = m is not None and bool(self.tables.msg[m, M_FLAGS] & FL_FD)
        return self.check(frame_id, data, extended=extended, fd=fd)[2]
