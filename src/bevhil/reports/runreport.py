"""``bevhil report RUN_DIR``: the timing-jitter report of a recorded HIL run.

Inputs (read through :mod:`bevhil.rundir`): ``timing.bin`` (one row per loop cycle), the
CAN log (any python-can format, MF4, or the spool of an unfinished MF4; read once),
``meta.json`` and the recording's losses (``recording`` in the report: state, and every
loss with its file, count and reason). Outputs ``report.json`` (schema
:data:`REPORT_SCHEMA`, id ``bevhil.report/2``), ``report.png`` and a self-contained
``report.html``.

Lateness is computed the way cyclictest reports latency: for every cycle, the wake time
minus the absolute deadline it slept for, truncated to whole microseconds; percentiles are
nearest-rank over those integers (cyclictest's histogram has 1 us bins). ``compute_us`` is
the time from wake to the end of the cycle's work. An *overrun* is a cycle whose work ran
past the next deadline; a *deadline miss* is a deadline that got no cycle of its own
(dropped by the "skip" policy, or run late back-to-back by "catch-up": a cycle woken
more than one period after its deadline).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np

from bevhil.canio.dbc import load_and_check
from bevhil.canio.dbcpath import resolve_dbc_path
from bevhil.errors import BevhilError
from bevhil.reports.capture import CaptureError, ChunkAnalysis
from bevhil.reports.html import render_html
from bevhil.reports.runfigures import plot_report
from bevhil.rt.timing import TC
from bevhil.rundir import Run, RunDirError, fsync_dir, open_run, write_atomic
from bevhil.rundir import records as rc
from bevhil.rundir.atomic import tmp_name
from bevhil.rundir.frames import FrameChunk

SCHEMA_ID = "bevhil.report/2"
MAX_EVENTS = 1000  # times listed per event kind (the counts are complete)
PCTS = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p99_9", 99.9))


class ReportError(BevhilError):
    """A run directory is missing a file or holds one that cannot be read."""


def _num(nullable: bool = False) -> dict:
    return {"type": ["number", "null"] if nullable else "number"}


def _obj(props: dict) -> dict:
    return {"type": "object", "required": list(props), "properties": props}


_DIST = _obj({k: _num(True) for k in ("count", "min", "avg", "max", "p50", "p90", "p99",
                                      "p99_9")})
REPORT_SCHEMA: dict[str, Any] = _obj({
    "schema": {"type": "string", "const": SCHEMA_ID},
    "run_dir": {"type": "string"},
    "run": {"type": "object"},
    "recording": _obj({"state": {"type": "string"}, "complete": {"type": "boolean"},
                       "loss": {"type": "boolean"}, "losses": {"type": "array"},
                       "files": {"type": "object"}}),
    "loop": _obj({
        "period_s": _num(), "cycles": _num(), "duration_s": _num(),
        "lateness_us": _DIST, "compute_us": _DIST,
        "overruns": _obj({"count": _num(), "times_s": {"type": "array"}}),
        "deadline_misses": _obj({"count": _num(), "fraction": _num(),
                                 "times_s": {"type": "array"}}),
        "frames_in": _num(), "frames_out": _num(),
    }),
    "messages": {"type": "array", "items": {"type": "object"}},
    "faults": {"type": "array", "items": _obj({
        "id": _num(), "kind": {"type": "string"}, "target": {"type": "string"},
        "params": {"type": "object"}, "applied_s": _num(True), "ended_s": _num(True),
        "end": {"type": ["string", "null"]}})},
    "command_latency": _obj({
        "commands": _num(), "echoed": _num(), "bound_s": _num(True),
        "latency_ms": _DIST, "within_bound": {"type": ["boolean", "null"]},
    }),
})


def _dist(values: np.ndarray) -> dict:
    """count/min/avg/max and nearest-rank percentiles of integer-valued samples."""
    n = int(values.size)
    if n == 0:
        return {"count": 0, "min": None, "avg": None, "max": None,
                **{k: None for k, _ in PCTS}}
    s = np.sort(values)
    out = {"count": n, "min": float(s[0]), "avg": float(s.mean()), "max": float(s[-1])}
    for key, q in PCTS:
        rank = max(1, math.ceil(q / 100.0 * n))
        out[key] = float(s[rank - 1])
    return out


def load_run(run_dir: Path) -> tuple[dict, dict, np.ndarray, Path | None]:
    """(meta, timing header, timing rows, CAN log path or None) of a run directory."""
    run = _open(run_dir)
    header, rows = _timing(run)
    return run.meta, header, rows, run.can_log_path()


def _open(run_dir: Path) -> Run:
    try:
        run = open_run(run_dir)
    except RunDirError as exc:
        raise ReportError(str(exc)) from None
    if run.meta_error:
        raise ReportError(run.meta_error)
    return run


def _timing(run: Run) -> tuple[dict, np.ndarray]:
    try:
        return run.timing()
    except RunDirError as exc:
        raise ReportError(str(exc)) from None


def _loop_section(header: dict, rows: np.ndarray) -> dict:
    period = float(header["period_s"])
    late_us = np.floor(rows[:, TC["late_s"]] * 1e6 + 1e-9)
    comp_us = np.floor(rows[:, TC["compute_s"]] * 1e6 + 1e-9)
    due = rows[:, TC["due_s"]]
    over = rows[:, TC["overrun"]] > 0.5
    skipped = rows[:, TC["skipped"]]
    late_misses = rows[:, TC["late_s"]] > period
    n_skipped = int(skipped.sum())
    miss_times = np.concatenate([due[skipped > 0], due[late_misses]])
    miss_times.sort()
    cycles = int(rows.shape[0])
    deadlines = cycles + n_skipped
    n_miss = n_skipped + int(late_misses.sum())
    return {
        "period_s": period,
        "cycles": cycles,
        "duration_s": float(due[-1] + period) if cycles else 0.0,
        "lateness_us": _dist(late_us),
        "compute_us": _dist(comp_us),
        "overruns": {"count": int(over.sum()),
                     "times_s": [float(t) for t in due[over][:MAX_EVENTS]]},
        "deadline_misses": {"count": n_miss,
                            "fraction": n_miss / deadlines if deadlines else 0.0,
                            "times_s": [float(t) for t in miss_times[:MAX_EVENTS]]},
        "frames_in": int(rows[:, TC["rx"]].sum()),
        "frames_out": int(rows[:, TC["tx"]].sum()),
    }


class _Field:
    """An integer signal of bevhil's DBC (little-endian, all of them; load_and_check checks
    the layout) read from a frame's bytes: raw bits, sign, ``raw * scale + offset``."""

    __slots__ = ("shift", "mask", "sign", "scale", "offset")

    def __init__(self, sig):
        self.shift, self.mask = sig.start, (1 << sig.length) - 1
        self.sign = 1 << (sig.length - 1) if sig.is_signed else 0
        self.scale, self.offset = sig.scale, sig.offset

    def value(self, data: bytes) -> int:
        r = (int.from_bytes(data, "little") >> self.shift) & self.mask
        if r & self.sign:
            r -= self.mask + 1
        return int(r * self.scale + self.offset)


class _Latency:
    """AliveCounter of each received MotorCommand to its first CommandCounterEcho, fed
    with the run's frame chunks."""

    def __init__(self, dbc_path: str | None):
        self.ok = dbc_path is not None
        self.pending: dict[int, float] = {}
        self.lat: list[float] = []
        self.commands = 0
        if dbc_path is None:
            return

        db, cycles = load_and_check(dbc_path)
        cmd, st = db.get_message_by_name("MotorCommand"), db.get_message_by_name("MotorStatus")
        self.cmd_id, self.st_id = cmd.frame_id, st.frame_id
        self.f_counter = _Field(cmd.get_signal_by_name("AliveCounter"))
        self.f_echo = _Field(st.get_signal_by_name("CommandCounterEcho"))
        self.st_period = cycles.get("MotorStatus", 10) / 1000.0

    def add(self, fr: FrameChunk) -> None:
        if not self.ok or not len(fr):
            return

        plain = (fr.flags & (rc.F_ERROR | rc.F_REMOTE)) == 0
        sel = np.nonzero(plain & (fr.length == 8) & ((fr.ids == self.cmd_id)
                                                     | (fr.ids == self.st_id)))[0]
        for i in sel.tolist():
            data = fr.data[i, :8].tobytes()
            t = float(fr.ts[i])
            if fr.ids[i] == self.cmd_id:
                counter = self.f_counter.value(data)
                self.commands += 1
                self.pending.setdefault(counter, t)
            else:
                echo = self.f_echo.value(data)
                t0 = self.pending.pop(echo, None)
                if t0 is not None:
                    self.lat.append(t - t0)
                    # older commands with other counters can no longer be echoed first
                    self.pending = {c: tc for c, tc in self.pending.items() if tc > t0}

    def result(self, period_s: float) -> dict:
        if not self.ok:
            return {"commands": 0, "echoed": 0, "bound_s": None,
                    "latency_ms": _dist(np.zeros(0)), "within_bound": None}
        lat_ms = np.floor(np.asarray(self.lat) * 1e6 + 1e-9) / 1000.0
        bound = 2 * period_s + self.st_period
        d = _dist(lat_ms)
        return {"commands": self.commands, "echoed": len(self.lat), "bound_s": bound,
                "latency_ms": d,
                "within_bound": None if d["p99"] is None else bool(d["p99"] <= bound * 1e3)}


def build_report(run_dir: str | os.PathLike, dbc_path: str | None = None) -> dict:
    """The report of ``run_dir`` as a JSON-ready dict (:data:`REPORT_SCHEMA`)."""
    return _build(Path(run_dir), dbc_path)[0]


def _build(run_dir: Path, dbc_path: str | None) -> tuple[dict, np.ndarray]:
    """(report, timing rows): the CAN log is read once."""

    run = _open(run_dir)
    meta = run.meta
    header, rows = _timing(run)
    dbc = dbc_path or meta.get("dbc")
    if not dbc or not Path(dbc).exists():

        try:  # the run's config names it relative to itself, cwd or the package
            dbc = str(resolve_dbc_path((meta.get("config") or {}).get("bus", {}).get(
                "dbc", "dbc/bevhil.dbc"), meta.get("config_source") or "<defaults>"))
        except Exception:  # a report without message names is still a report
            dbc = None
    loop = _loop_section(header, rows)
    log_path = run.can_log_path()
    analysis = ChunkAnalysis(dbc)
    latency = _Latency(dbc)
    errors: list = []
    n = 0
    if log_path is not None:
        try:
            for fr in run.frame_chunks(errors=errors):
                n += len(fr)
                analysis.add(fr)
                latency.add(fr)
        except ImportError as exc:
            raise ReportError(f"{log_path}: expected the reader for it to be installed, "
                              f"but got {exc}") from None
        except CaptureError:
            raise
        except Exception as exc:  # asammdf on a broken MF4, a broken spool
            errors.append(f"{type(exc).__name__}: {exc}")
    messages = analysis.messages() if log_path is not None else []
    rep = {
        "schema": SCHEMA_ID,
        "run_dir": str(run_dir),
        "run": meta,
        "recording": run.summary(n if log_path is not None else None, errors),
        "loop": loop,
        "can_log": str(log_path) if log_path else None,
        "messages": messages,
        "faults": faults_from_events(run.events()),
        "command_latency": latency.result(loop["period_s"]),
    }
    return rep, rows


def faults_from_events(events: list[dict]) -> list[dict]:
    """Every fault of the run from its start and end events (``"fault"`` entries of
    events.jsonl, bevhil.faults.engine): one entry per fault id, times in s since the
    loop's start; a fault still active when the run ended has ``ended_s`` None."""
    out: dict[int, dict] = {}
    for e in events:
        f = e.get("fault")
        if not isinstance(f, dict) or "id" not in f:
            continue
        d = out.setdefault(int(f["id"]), {"id": int(f["id"]), "kind": str(f.get("kind")),
                                          "target": str(f.get("target")),
                                          "params": dict(f.get("params") or {}),
                                          "applied_s": None, "ended_s": None, "end": None})
        if f.get("event") == "applied":
            d["applied_s"] = f.get("t_s")
        else:
            d["ended_s"] = f.get("t_s")
            d["end"] = f.get("event")
    return [out[k] for k in sorted(out)]


def validate(report: dict, schema: dict = REPORT_SCHEMA, path: str = "report") -> None:
    """Check *report* against :data:`REPORT_SCHEMA` (JSON Schema, checked by
    ``jsonschema``); the first error as one line ``report.a.b: expected ..., but ...``
    (raises ReportError)."""
    errors = sorted(jsonschema.Draft202012Validator(schema).iter_errors(report),
                    key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if not errors:
        return
    e = errors[0]
    where = ".".join([path, *map(str, e.absolute_path)])
    if e.validator == "required":
        missing = e.message.split("'")[1] if "'" in e.message else e.message
        raise ReportError(f"{where}.{missing}: expected a value, but it is missing")
    if e.validator == "const":
        raise ReportError(f"{where}: expected {e.validator_value!r}, but got {e.instance!r}")
    if e.validator == "type":
        want = e.validator_value if isinstance(e.validator_value, list) else [e.validator_value]
        raise ReportError(f"{where}: expected {' or '.join(want)}, but got "
                          f"{type(e.instance).__name__}")
    raise ReportError(f"{where}: {e.message}")


def write_report(run_dir: str | os.PathLike, dbc_path: str | None = None) -> dict[str, Path]:
    """Write report.json, report.png and report.html into ``run_dir`` (each atomically:
    temporary file, fsync, rename); returns the paths."""

    run_dir = Path(run_dir)
    rep, rows = _build(run_dir, dbc_path)
    validate(rep)
    out = {"json": run_dir / "report.json", "png": run_dir / "report.png",
           "html": run_dir / "report.html"}
    write_atomic(out["json"], json.dumps(rep, indent=2, default=float) + "\n")
    tmp = tmp_name(out["png"])
    try:
        plot_report(rep, rows, None, tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, out["png"])
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(run_dir)
    write_atomic(out["html"], render_html(rep, out["png"]))
    return out
