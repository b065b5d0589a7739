"""Timing-jitter analysis of a CAN capture file (``bevhil jitter``).

:func:`analyze_capture` streams any log python-can reads (candump ``-L`` ``.log``,
``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.db``, ``.mf4``, gzip-compressed
``.<fmt>.gz``) through :class:`bevhil.reports.periods.PeriodAnalyzer` in chunks,
so memory stays bounded however long the capture is.  candump ``.log`` files are
parsed by a compiled parser here (python-can's reader costs about 5 us a
frame); every other format goes through :func:`can.LogReader`.

Error frames and remote frames are counted, not analysed.  Frames are keyed by
(arbitration id, extended, direction); the direction is python-can's
``is_rx``, which formats without a direction field (``.csv``; candump lines
without a trailing ``R``/``T``) report as received.  The channel is not part of
the key.

The result is a JSON-ready dict described by :data:`RESULT_SCHEMA` (a JSON
Schema); :func:`format_table` renders it as text.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import cantools
import numpy as np

from bevhil._jit import njit
from bevhil.errors import BevhilError, ConfigError, DbcError
from bevhil.reports.periods import PeriodAnalyzer
from bevhil.rundir import records as rc
from bevhil.rundir.frames import FrameChunk

log = logging.getLogger(__name__)

__all__ = [
    "CaptureError",
    "SCHEMA_ID",
    "RESULT_SCHEMA",
    "SUFFIXES",
    "analyze_capture",
    "format_table",
    "load_dbc_timing",
]

SCHEMA_ID = "bevhil.jitter/2"
#: File suffixes read (each also gzip-compressed, e.g. ``.log.gz``).
SUFFIXES = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc")
CHUNK_FRAMES = 1 << 16
_BLOCK_BYTES = 1 << 22

_CAN_ERR_FLAG = 0x20000000
_CAN_ERR_BUSERROR = 0x00000080


class CaptureError(BevhilError):
    """A capture file cannot be read: missing, unknown format, or malformed content."""


# --------------------------------------------------------------------------- schema

_NUM = {"type": "number"}
_NUM_OR_NULL = {"type": ["number", "null"]}
_INT = {"type": "integer"}


def _obj(props: dict, nullable: bool = False) -> dict:
    return {
        "type": ["object", "null"] if nullable else "object",
        "required": list(props),
        "properties": props,
        "additionalProperties": False,
    }


#: JSON Schema (draft 2020-12 subset) of :func:`analyze_capture`'s result.
RESULT_SCHEMA: dict = _obj(
    {
        "schema": {"type": "string", "const": SCHEMA_ID},
        "capture": _obj(
            {
                "path": {"type": "string"},
                "format": {"type": "string"},
                "reader": {"type": "string",
                           "enum": ["bevhil-candump", "bevhil-mf4", "python-can"]},
                "dbc": {"type": ["string", "null"]},
                "start_timestamp": _NUM_OR_NULL,
                "error_frames": _INT,
                "remote_frames": _INT,
            }
        ),
        "frames": _INT,
        "duration_s": _NUM,
        "not_seen": {"type": "array", "items": {"type": "string"}},
        "messages": {
            "type": "array",
            "items": _obj(
                {
                    "id": _INT,
                    "id_hex": {"type": "string"},
                    "extended": {"type": "boolean"},
                    "name": {"type": ["string", "null"]},
                    "direction": {"type": "string", "enum": ["rx", "tx"]},
                    "count": _INT,
                    "first_s": _NUM,
                    "last_s": _NUM,
                    "nominal_period_s": _NUM_OR_NULL,
                    "nominal_source": {"type": ["string", "null"], "enum": ["dbc", "estimated", None]},
                    "period": _obj(
                        {"mean_s": _NUM, "std_s": _NUM, "min_s": _NUM, "max_s": _NUM},
                        nullable=True,
                    ),
                    "outside_10pct": {"type": ["integer", "null"]},
                    "gaps": _obj(
                        {"count": _INT, "max_s": _NUM_OR_NULL, "at_s": _NUM_OR_NULL},
                        nullable=True,
                    ),
                    "missed": _obj(
                        {
                            "count": _INT,
                            "fraction": _NUM,
                            "run_count": _INT,
                            "longest_run": _INT,
                            "resyncs": _INT,
                            "runs": {
                                "type": "array",
                                "items": _obj({"at_s": _NUM, "slots": _INT}),
                            },
                        },
                        nullable=True,
                    ),
                    "lateness_us": _obj(
                        {
                            "count": _INT,
                            "min": _NUM,
                            "avg": _NUM,
                            "max": _NUM,
                            "p50": _NUM,
                            "p90": _NUM,
                            "p99": _NUM,
                            "p99_9": _NUM,
                            "histogram": _obj(
                                {
                                    "us": {"type": "array", "items": _INT},
                                    "count": {"type": "array", "items": _INT},
                                }
                            ),
                        },
                        nullable=True,
                    ),
                    "out_of_order": _INT,
                }
            ),
        },
    }
)


# --------------------------------------------------------------------------- DBC


@dataclass
class DbcTiming:
    """What the analysis needs from a DBC: names and nominal periods per (id, extended)."""

    path: str
    names: dict[tuple[int, bool], str] = field(default_factory=dict)
    periods: dict[tuple[int, bool], float] = field(default_factory=dict)
    by_name: dict[str, tuple[int, bool]] = field(default_factory=dict)


def load_dbc_timing(dbc_path: str | os.PathLike) -> DbcTiming:
    """Message names and ``GenMsgCycleTime`` periods (s) of a DBC file.

    A cycle time of 0 or none means "not cyclic": the period is then estimated.
    """

    path = Path(dbc_path)
    if not path.is_file():
        raise DbcError(f"{path}: expected an existing DBC file, but got no such file")
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=False)
    except Exception as exc:  # cantools raises many kinds; all mean "not a usable DBC"
        raise DbcError(f"{path}: expected a valid DBC file, but got {_one_line(exc)}") from exc
    if not isinstance(db, cantools.database.can.Database):  # a DBC always loads as one
        raise DbcError(f"{path}: expected a CAN database, but got {type(db).__name__}")
    timing = DbcTiming(path=str(path))
    for msg in db.messages:
        key = (int(msg.frame_id), bool(msg.is_extended_frame))
        timing.names[key] = msg.name
        timing.by_name[msg.name] = key
        if msg.cycle_time:
            timing.periods[key] = msg.cycle_time / 1000.0
    return timing


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _resolve_ids(
    tokens: Iterable[str | int], dbc: DbcTiming | None
) -> tuple[set[int], set[tuple[int, bool]]]:
    """``--id`` values -> (numbers matching either id type, exact (id, extended) keys)."""
    numbers: set[int] = set()
    exact: set[tuple[int, bool]] = set()
    for tok in tokens:
        if isinstance(tok, (int, np.integer)) and not isinstance(tok, bool):
            value = int(tok)
        else:
            text = str(tok).strip()
            if dbc is not None and text in dbc.by_name:
                exact.add(dbc.by_name[text])
                continue
            if text.lower().startswith("0x"):
                try:
                    value = int(text, 16)
                except ValueError:
                    value = -1
            elif text.isdigit():
                value = int(text)
            else:
                where = f"in {dbc.path}" if dbc is not None else "(no DBC given)"
                raise ConfigError(
                    f"--id {text!r}: expected a message name {where} or a number "
                    f"such as 0x123 or 291, but got {text!r}"
                )
        if not 0 <= value <= 0x1FFFFFFF:
            raise ConfigError(
                f"--id {tok!r}: expected a CAN id from 0 to 0x1FFFFFFF, but got {tok!r}"
            )
        numbers.add(value)
    return numbers, exact


# --------------------------------------------------------------------------- readers


@dataclass
class _Frames:
    """One chunk of data frames; timestamps in seconds since the capture's first frame."""

    ids: np.ndarray  # int64
    ts: np.ndarray  # float64
    extended: np.ndarray  # bool
    tx: np.ndarray  # bool


@dataclass
class _ReadState:
    start_timestamp: float | None = None
    error_frames: int = 0
    remote_frames: int = 0
    frames: int = 0
    last_ts: float = 0.0


# Flags the candump parser writes per line.
_FL_EXT, _FL_TX, _FL_ERR, _FL_RTR = 1, 2, 4, 8


@njit
def _parse_candump(b, pos, ids, sec, nsec, flags):
    """Parse candump ``-L`` lines from ``b[pos:]`` (uint8) into the output arrays.

    Line: ``(SECONDS.FRACTION) CHANNEL ID#DATA [R|T]``; ``ID`` has 3 hex digits
    (standard) or 8 (extended); ``DATA`` may be ``#<flags><hex>`` (CAN FD) or
    ``R[dlc]`` (remote); data bytes are not checked.  Returns
    ``(frames written, position after them, error)``; with ``error == 1``
    the position is the start of the malformed line.
    """
    n = b.shape[0]
    cap = ids.shape[0]
    m = 0
    i = pos
    while i < n and m < cap:
        line = i
        while i < n and (b[i] == 32 or b[i] == 9 or b[i] == 13):
            i += 1
        if i >= n:
            break
        if b[i] == 10:
            i += 1
            continue
        if b[i] != 40:  # '('
            return m, line, 1
        i += 1
        s = 0
        nd = 0
        while i < n and 48 <= b[i] <= 57:
            s = s * 10 + (b[i] - 48)
            i += 1
            nd += 1
        f = 0
        fd = 0
        if i < n and b[i] == 46:  # '.'
            i += 1
            while i < n and 48 <= b[i] <= 57:
                if fd < 9:
                    f = f * 10 + (b[i] - 48)
                    fd += 1
                i += 1
        while fd < 9:
            f *= 10
            fd += 1
        if nd == 0 or i >= n or b[i] != 41:  # ')'
            return m, line, 1
        i += 1
        if i >= n or not (b[i] == 32 or b[i] == 9):
            return m, line, 1
        while i < n and (b[i] == 32 or b[i] == 9):
            i += 1
        c0 = i
        while i < n and not (b[i] == 32 or b[i] == 9 or b[i] == 10 or b[i] == 13):
            i += 1
        if i == c0:
            return m, line, 1
        while i < n and (b[i] == 32 or b[i] == 9):
            i += 1
        v = 0
        hd = 0
        while i < n:
            c = b[i]
            if 48 <= c <= 57:
                v = v * 16 + (c - 48)
            elif 65 <= c <= 70:
                v = v * 16 + (c - 55)
            elif 97 <= c <= 102:
                v = v * 16 + (c - 87)
            else:
                break
            hd += 1
            i += 1
        if hd == 0 or hd > 8 or i >= n or b[i] != 35:  # '#'
            return m, line, 1
        i += 1
        fl = _FL_EXT if hd > 3 else 0
        if i < n and (b[i] == 82 or b[i] == 114):  # 'R' remote
            fl |= _FL_RTR
        while i < n and not (b[i] == 32 or b[i] == 9 or b[i] == 10 or b[i] == 13):
            i += 1
        while i < n and (b[i] == 32 or b[i] == 9):
            i += 1
        if i < n and (b[i] == 84 or b[i] == 116):  # 'T'
            fl |= _FL_TX
            i += 1
        elif i < n and (b[i] == 82 or b[i] == 114):  # 'R'
            i += 1
        while i < n and (b[i] == 32 or b[i] == 9 or b[i] == 13):
            i += 1
        if i < n and b[i] != 10:
            return m, line, 1
        i += 1
        if (v & _CAN_ERR_FLAG) != 0 and (v & _CAN_ERR_BUSERROR) != 0:
            fl |= _FL_ERR
        ids[m] = v & 0x1FFFFFFF
        sec[m] = s
        nsec[m] = f
        flags[m] = fl
        m += 1
    return m, i, 0


def _candump_chunks(path: Path, state: _ReadState, chunk: int) -> Iterator[_Frames]:
    ids = np.empty(chunk, dtype=np.int64)
    sec = np.empty(chunk, dtype=np.int64)
    nsec = np.empty(chunk, dtype=np.int64)
    flags = np.empty(chunk, dtype=np.int8)
    sec0 = nsec0 = None
    lines_before = 0  # newlines in blocks already parsed
    carry = b""
    with open(path, "rb") as fh:
        while True:
            data = fh.read(_BLOCK_BYTES)
            eof = not data
            block = carry + data
            if not eof:
                cut = block.rfind(b"\n") + 1
                block, carry = block[:cut], block[cut:]
            else:
                carry = b""
            if not block:
                if eof:
                    break
                continue
            arr = np.frombuffer(block, dtype=np.uint8)
            pos = 0
            while pos < arr.shape[0]:
                m, pos, err = _parse_candump(arr, pos, ids, sec, nsec, flags)
                if m:
                    if sec0 is None:
                        sec0, nsec0 = int(sec[0]), int(nsec[0])
                        state.start_timestamp = sec0 + nsec0 * 1e-9
                    assert nsec0 is not None  # set with sec0
                    fl = flags[:m]
                    rel = ((sec[:m] - sec0) * 1_000_000_000 + (nsec[:m] - nsec0)) / 1e9
                    state.frames += m
                    state.last_ts = float(rel[-1])
                    bad = (fl & (_FL_ERR | _FL_RTR)) != 0
                    if bad.any():
                        state.error_frames += int(np.count_nonzero(fl & _FL_ERR))
                        state.remote_frames += int(
                            np.count_nonzero(((fl & _FL_RTR) != 0) & ((fl & _FL_ERR) == 0))
                        )
                        keep = ~bad
                        yield _Frames(
                            ids[:m][keep].copy(),
                            rel[keep],
                            (fl[keep] & _FL_EXT) != 0,
                            (fl[keep] & _FL_TX) != 0,
                        )
                    else:
                        yield _Frames(
                            ids[:m].copy(), rel, (fl & _FL_EXT) != 0, (fl & _FL_TX) != 0
                        )
                if err:
                    lineno = lines_before + block.count(b"\n", 0, pos) + 1
                    end = block.find(b"\n", pos)
                    text = block[pos : end if end >= 0 else len(block)].decode(
                        "utf-8", "replace"
                    ).strip()
                    if len(text) > 60:
                        text = text[:57] + "..."
                    raise CaptureError(
                        f"{path}:{lineno}: expected a candump -L line such as "
                        f"'(1700000000.000000) can0 123#0102', but got {text!r}"
                    )
            lines_before += block.count(b"\n")
            if eof:
                break


def _logreader_chunks(path: Path, state: _ReadState, chunk: int) -> Iterator[_Frames]:
    ids: list[int] = []
    ts: list[float] = []
    ext: list[bool] = []
    rx: list[bool] = []
    t0: float | None = None

    def flush() -> _Frames:
        assert t0 is not None  # set with the first frame
        out = _Frames(
            np.array(ids, dtype=np.int64),
            np.array(ts, dtype=np.float64) - t0,
            np.array(ext, dtype=bool),
            ~np.array(rx, dtype=bool),
        )
        ids.clear()
        ts.clear()
        ext.clear()
        rx.clear()
        return out

    try:
        with can.LogReader(path) as reader:
            for msg in reader:
                if t0 is None:
                    t0 = float(msg.timestamp)
                    state.start_timestamp = t0
                state.frames += 1
                state.last_ts = msg.timestamp - t0
                if msg.is_error_frame:
                    state.error_frames += 1
                    continue
                if msg.is_remote_frame:
                    state.remote_frames += 1
                    continue
                ids.append(msg.arbitration_id)
                ts.append(msg.timestamp)
                ext.append(msg.is_extended_id)
                rx.append(msg.is_rx)
                if len(ids) >= chunk:
                    yield flush()
    except BevhilError:
        raise
    except ImportError as exc:
        raise CaptureError(
            f"{path}: expected the reader for {''.join(path.suffixes[-2:])} files to be "
            f"installed, but got {_one_line(exc)}"
        ) from exc
    except Exception as exc:  # python-can readers raise ValueError, struct.error, ...
        raise CaptureError(
            f"{path}: expected a valid {_format_of(path)} CAN log, but got {_one_line(exc)}"
        ) from exc
    if ids:
        yield flush()


def _mf4_chunks(path: Path, state: _ReadState, chunk: int) -> Iterator[_Frames]:
    """An MF4 bus log through bevhil's column reader (asammdf), not frame by frame."""
    try:
        from bevhil.rundir.mf4 import chunks_from_mf4  # noqa: PLC0415 (MDF4 only: can.io.mf4 loads asammdf (the optional mf4 extra))

        source = chunks_from_mf4(path, chunk)
        yield from _frames_of_chunks(source, state)
    except BevhilError:
        raise
    except ImportError as exc:
        raise CaptureError(
            f"{path}: expected asammdf to be installed to read .mf4 files, but got "
            f"{_one_line(exc)}"
        ) from exc
    except Exception as exc:  # asammdf raises many kinds on a broken file
        raise CaptureError(
            f"{path}: expected a valid .mf4 CAN log, but got {_one_line(exc)}"
        ) from exc


def _frames_of_chunks(chunks: Iterable[FrameChunk], state: _ReadState) -> Iterator[_Frames]:
    """bevhil.rundir FrameChunks -> the analysis's data-frame chunks (error and remote
    frames counted, not analysed; times relative to the first frame)."""

    for fr in chunks:
        n = len(fr)
        if not n:
            continue
        if state.start_timestamp is None:
            state.start_timestamp = float(fr.ts[0])
        t0 = state.start_timestamp
        state.frames += n
        state.last_ts = float(fr.ts[-1]) - t0
        err = (fr.flags & rc.F_ERROR) != 0
        rtr = ((fr.flags & rc.F_REMOTE) != 0) & ~err
        state.error_frames += int(err.sum())
        state.remote_frames += int(rtr.sum())
        keep = ~(err | rtr)
        yield _Frames(fr.ids[keep].astype(np.int64), fr.ts[keep] - t0,
                      (fr.flags[keep] & rc.F_EXTENDED) != 0, (fr.flags[keep] & rc.F_RX) == 0)


class ChunkAnalysis:
    """The period analysis of :func:`analyze_capture` fed with bevhil.rundir FrameChunks
    (``bevhil report`` reads a run's CAN log once and feeds it here and elsewhere)."""

    def __init__(self, dbc_path: str | os.PathLike | None = None):
        self.dbc = load_dbc_timing(dbc_path) if dbc_path is not None else None
        self.analyzer = PeriodAnalyzer(self.dbc.periods if self.dbc else None, origin=0.0)
        self.state = _ReadState()

    def add(self, chunk: FrameChunk) -> None:
        for fr in _frames_of_chunks([chunk], self.state):
            self.analyzer.add_chunk(fr.ids, fr.ts, extended=fr.extended, tx=fr.tx)

    def messages(self) -> list[dict]:
        return _message_rows(self.analyzer, self.dbc)


def _message_rows(analyzer: PeriodAnalyzer, dbc: DbcTiming | None) -> list[dict]:
    messages = []
    for row in analyzer.result():
        key = (row["id"], row["extended"])
        out = {
            "id": row["id"],
            "id_hex": _id_hex(*key),
            "extended": row["extended"],
            "name": dbc.names.get(key) if dbc else None,
        }
        out.update((k, v) for k, v in row.items() if k not in out)
        messages.append(out)
    return messages


def _format_of(path: Path) -> str:
    suffixes = [s.lower() for s in path.suffixes]
    if len(suffixes) >= 2 and suffixes[-1] == ".gz":
        return suffixes[-2] + ".gz"
    return suffixes[-1] if suffixes else ""


def _check_file(path: Path) -> str:
    fmt = _format_of(path)
    if fmt.removesuffix(".gz") not in SUFFIXES:
        raise CaptureError(
            f"{path}: expected a CAN log ending in {', '.join(SUFFIXES)} (or those + .gz), "
            f"but got {fmt or 'no suffix'!r}"
        )
    if not path.exists():
        raise CaptureError(f"{path}: expected an existing CAN log file, but got no such file")
    if not path.is_file():
        raise CaptureError(f"{path}: expected a CAN log file, but got a directory")
    if not os.access(path, os.R_OK):
        raise CaptureError(f"{path}: expected a readable CAN log file, but got permission denied")
    return fmt


# --------------------------------------------------------------------------- analysis


def _id_hex(arb: int, extended: bool) -> str:
    return f"0x{arb:08X}" if extended else f"0x{arb:03X}"


def analyze_capture(
    path: str | os.PathLike,
    dbc_path: str | os.PathLike | None = None,
    ids: Sequence[str | int] | None = None,
    *,
    reader: str = "auto",
    chunk_frames: int = CHUNK_FRAMES,
) -> dict:
    """Per-message period, gap and lateness statistics of one capture file.

    :param path: capture file; its suffix selects the format (:data:`SUFFIXES`).
    :param dbc_path: optional DBC giving message names and nominal periods
        (``GenMsgCycleTime``); messages it does not know get an estimated period.
    :param ids: analyse only these messages: DBC message names, or numbers
        (``"0x123"`` hex, ``"291"`` decimal, or ints; a number matches standard
        and extended frames).
    :param reader: ``"auto"`` (own parser for ``.log``, bevhil's column reader through
        asammdf for ``.mf4``, python-can otherwise) or
        ``"python-can"`` (always :func:`can.LogReader`).
    :returns: a dict following :data:`RESULT_SCHEMA`; times are seconds since the
        capture's first frame, lateness is in microseconds.
    :raises CaptureError: unreadable file, unknown suffix, malformed content.
    :raises DbcError: the DBC cannot be read.
    :raises ConfigError: an ``ids`` entry is neither a DBC name nor a CAN id.
    """
    path = Path(path)
    if reader not in ("auto", "python-can"):
        raise ConfigError(f"reader: expected 'auto' or 'python-can', but got {reader!r}")
    fmt = _check_file(path)
    dbc = load_dbc_timing(dbc_path) if dbc_path is not None else None
    numbers, exact = _resolve_ids(ids or (), dbc)
    filtering = bool(numbers or exact)
    any_ids = np.array(sorted(numbers), dtype=np.int64)
    exact_keys = np.array(sorted(a | (int(e) << 29) for a, e in exact), dtype=np.int64)

    analyzer = PeriodAnalyzer(dbc.periods if dbc else None, origin=0.0)
    state = _ReadState()
    fast = reader == "auto" and fmt == ".log"
    columns = reader == "auto" and fmt == ".mf4"
    read = _candump_chunks if fast else _mf4_chunks if columns else _logreader_chunks
    chunks = read(path, state, int(chunk_frames))
    for fr in chunks:
        if filtering:
            mask = np.isin(fr.ids, any_ids) | np.isin(
                fr.ids | (fr.extended.astype(np.int64) << 29), exact_keys
            )
            fr = _Frames(fr.ids[mask], fr.ts[mask], fr.extended[mask], fr.tx[mask])
        analyzer.add_chunk(fr.ids, fr.ts, extended=fr.extended, tx=fr.tx)
    log.debug("%s: %d frames read", path, state.frames)

    messages = _message_rows(analyzer, dbc)
    seen_numbers = {m["id"] for m in messages}
    seen_exact = {(m["id"], m["extended"]) for m in messages}
    not_seen = [str(t) for t in (ids or ()) if not _token_seen(t, dbc, seen_numbers, seen_exact)]
    for tok in not_seen:
        log.warning("%s: no frames of --id %s", path, tok)
    return {
        "schema": SCHEMA_ID,
        "capture": {
            "path": str(path),
            "format": fmt,
            "reader": "bevhil-candump" if fast else "bevhil-mf4" if columns else "python-can",
            "dbc": str(dbc_path) if dbc_path is not None else None,
            "start_timestamp": state.start_timestamp,
            "error_frames": state.error_frames,
            "remote_frames": state.remote_frames,
        },
        "frames": state.frames,
        "duration_s": float(state.last_ts) if state.frames else 0.0,
        "not_seen": not_seen,
        "messages": messages,
    }


def _token_seen(tok: int | str, dbc: DbcTiming | None, seen_numbers: set[int],
                seen_exact: set[tuple[int, bool]]) -> bool:
    text = str(tok).strip()
    if dbc is not None and not isinstance(tok, int) and text in dbc.by_name:
        return dbc.by_name[text] in seen_exact
    value = int(text, 16) if text.lower().startswith("0x") else int(text)
    return value in seen_numbers


# --------------------------------------------------------------------------- text


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e3:.3f}"


def _us(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}"


#: Runs of missed frames listed per message by :func:`format_table`.
TABLE_MISSED_RUNS = 5


def _missed_line(m: dict) -> str:
    mi = m["missed"]
    period = m["nominal_period_s"]
    runs = ", ".join(
        f"{r['at_s']:.3f} s" + (f" ({r['slots']} in a row)" if r["slots"] > 1 else "")
        for r in mi["runs"][:TABLE_MISSED_RUNS]
    )
    more = mi["run_count"] - min(len(mi["runs"]), TABLE_MISSED_RUNS)
    if more > 0:
        runs += f", and {more} more run{'s' if more > 1 else ''}"
    plural = "s" if mi["run_count"] != 1 else ""
    return (
        f"  {m['id_hex']} {m['name'] or '-'} {m['direction']}: {mi['count']} missed "
        f"({100 * mi['fraction']:.3g} % of {mi['count'] + m['count']} slots of "
        f"{period * 1e3:g} ms) in {mi['run_count']} run{plural}, longest {mi['longest_run']}; "
        f"at {runs}"
    )


def format_table(result: dict) -> str:
    """A fixed-width text table of :func:`analyze_capture`'s result, then the missed frames."""
    cap = result["capture"]
    head = (
        f"{cap['path']}: {result['frames']} frames in {result['duration_s']:.3f} s"
        f" ({cap['format']}, {cap['error_frames']} error, {cap['remote_frames']} remote)"
    )
    cols = [
        ("id", "<"), ("name", "<"), ("dir", "<"), ("count", ">"), ("missed", ">"),
        ("nominal ms", ">"), ("mean ms", ">"), ("std ms", ">"), ("min ms", ">"),
        ("max ms", ">"), ("out10%", ">"), ("gaps", ">"), ("max gap ms", ">"),
        ("lat p50", ">"), ("p99", ">"), ("p99.9", ">"), ("max us", ">"),
    ]  # fmt: skip
    rows = []
    for m in result["messages"]:
        per, gaps, lat = m["period"] or {}, m["gaps"], m["lateness_us"] or {}
        missed = m["missed"]
        nominal = _ms(m["nominal_period_s"])
        if m["nominal_source"] == "estimated":
            nominal += "~"
        rows.append([
            m["id_hex"], m["name"] or "-", m["direction"], str(m["count"]),
            "-" if missed is None else str(missed["count"]), nominal,
            _ms(per.get("mean_s")), _ms(per.get("std_s")), _ms(per.get("min_s")),
            _ms(per.get("max_s")),
            "-" if m["outside_10pct"] is None else str(m["outside_10pct"]),
            "-" if gaps is None else str(gaps["count"]),
            "-" if gaps is None else _ms(gaps["max_s"]),
            _us(lat.get("p50")), _us(lat.get("p99")), _us(lat.get("p99_9")), _us(lat.get("max")),
        ])  # fmt: skip
    widths = [max(len(c[0]), *(len(r[j]) for r in rows)) if rows else len(c[0])
              for j, c in enumerate(cols)]  # fmt: skip
    def line(cells: list[str]) -> str:
        return "  ".join(
            f"{c:{a}{w}}" for c, (_, a), w in zip(cells, cols, widths, strict=True)
        ).rstrip()

    out = [head, "", line([c[0] for c in cols]), line(["-" * w for w in widths])]
    out += [line(r) for r in rows]
    if not rows:
        out.append("(no frames)")
    out.append("")
    out.append("~ nominal period estimated (median of the first periods)")
    out.append("missed: grid slots without a frame; lateness (us): against each frame's own slot")
    lost = [m for m in result["messages"] if m["missed"] and m["missed"]["count"]]
    if lost:
        out.append("")
        out.append("missed frames (time of the first slot of each run, since the first frame):")
        out += [_missed_line(m) for m in lost]
    if result.get("not_seen"):
        out.append(f"not seen: {', '.join(result['not_seen'])}")
    return "\n".join(out) + "\n"
