"""``bevhil report RUN_DIR``: the timing-jitter report of a recorded HIL run.

Inputs (written by :mod:`bevhil.rt.recorder`): ``timing.bin`` (one row per loop cycle),
the CAN log (any python-can format), ``meta.json``. Outputs ``report.json`` (schema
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

import can
import numpy as np

from bevhil.errors import BevhilError
from bevhil.reports.capture import analyze_capture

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
    "loop": _obj({
        "period_s": _num(), "cycles": _num(), "duration_s": _num(),
        "lateness_us": _DIST, "compute_us": _DIST,
        "overruns": _obj({"count": _num(), "times_s": {"type": "array"}}),
        "deadline_misses": _obj({"count": _num(), "fraction": _num(),
                                 "times_s": {"type": "array"}}),
        "frames_in": _num(), "frames_out": _num(),
    }),
    "messages": {"type": "array", "items": {"type": "object"}},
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
    from bevhil.rt.timing import read_timing

    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: expected a run directory, but it does not exist")
    meta_path = run_dir / "meta.json"
    meta = {}
    if meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:
            raise ReportError(f"{meta_path}: expected JSON, but got {exc}") from None
    tpath = run_dir / "timing.bin"
    if not tpath.exists():
        raise ReportError(f"{run_dir}: expected timing.bin in the run directory, "
                          f"but it is missing")
    try:
        header, rows = read_timing(tpath)
    except (OSError, ValueError) as exc:
        raise ReportError(f"{tpath}: {exc}") from None
    log_name = (meta.get("recording") or {}).get("can_log")
    log_path = run_dir / log_name if log_name else None
    if log_path is None or not log_path.exists():
        cands = [p for p in sorted(run_dir.iterdir())
                 if p.stem == "can" and p.suffix in (".asc", ".blf", ".log", ".csv", ".trc")]
        log_path = cands[0] if cands else None
    return meta, header, rows, log_path


def _loop_section(header: dict, rows: np.ndarray) -> dict:
    from bevhil.rt.timing import TC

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


def _command_latency(log_path: Path | None, dbc_path: str | None, period_s: float) -> dict:
    """AliveCounter of each received MotorCommand to its first CommandCounterEcho."""
    empty = {"commands": 0, "echoed": 0, "bound_s": None, "latency_ms": _dist(np.zeros(0)),
             "within_bound": None}
    if log_path is None or dbc_path is None:
        return empty
    from bevhil.canio.codec import Codec

    codec = Codec.from_file(dbc_path)
    cmd = codec.encoder("MotorCommand")
    st = codec.encoder("MotorStatus")
    dec_cmd = codec.decoder("MotorCommand")
    dec_st = codec.decoder("MotorStatus")
    i_counter = list(dec_cmd.signal_names).index("AliveCounter")
    i_echo = list(dec_st.signal_names).index("CommandCounterEcho")
    st_period = codec.cycle_times_ms.get("MotorStatus", 10) / 1000.0
    pending: dict[int, float] = {}
    lat = []
    commands = 0
    with can.LogReader(str(log_path)) as reader:
        for msg in reader:
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            if msg.arbitration_id == cmd.frame_id and len(msg.data) == 8:
                try:
                    counter = int(dec_cmd.decode(bytes(msg.data))[i_counter])
                except Exception:  # malformed frames are the plant's to count, not ours
                    continue
                commands += 1
                pending.setdefault(counter, msg.timestamp)
            elif msg.arbitration_id == st.frame_id and len(msg.data) == 8:
                echo = int(dec_st.decode(bytes(msg.data))[i_echo])
                t0 = pending.pop(echo, None)
                if t0 is not None:
                    lat.append(msg.timestamp - t0)
                    # older commands with other counters can no longer be echoed first
                    pending = {c: t for c, t in pending.items() if t > t0}
    lat_ms = np.floor(np.asarray(lat) * 1e6 + 1e-9) / 1000.0
    bound = 2 * period_s + st_period
    d = _dist(lat_ms)
    return {"commands": commands, "echoed": len(lat), "bound_s": bound, "latency_ms": d,
            "within_bound": None if d["p99"] is None else bool(d["p99"] <= bound * 1e3)}


def build_report(run_dir: str | os.PathLike, dbc_path: str | None = None) -> dict:
    """The report of ``run_dir`` as a JSON-ready dict (:data:`REPORT_SCHEMA`)."""
    run_dir = Path(run_dir)
    meta, header, rows, log_path = load_run(run_dir)
    dbc = dbc_path or meta.get("dbc")
    if not dbc or not Path(dbc).exists():
        from bevhil.canio.dbcpath import resolve_dbc_path

        try:  # the run's config names it relative to itself, cwd or the package
            dbc = str(resolve_dbc_path((meta.get("config") or {}).get("bus", {}).get(
                "dbc", "dbc/bevhil.dbc"), meta.get("config_source") or "<defaults>"))
        except Exception:  # a report without message names is still a report
            dbc = None
    loop = _loop_section(header, rows)
    messages = []
    if log_path is not None:
        messages = analyze_capture(log_path, dbc_path=dbc)["messages"]
    return {
        "schema": SCHEMA_ID,
        "run_dir": str(run_dir),
        "run": meta,
        "loop": loop,
        "can_log": str(log_path) if log_path else None,
        "messages": messages,
        "command_latency": _command_latency(log_path, dbc, loop["period_s"]),
    }


def validate(report: dict, schema: dict = REPORT_SCHEMA, path: str = "report") -> None:
    """Structural check against :data:`REPORT_SCHEMA` (raises ReportError)."""
    types = schema.get("type")
    if types is not None:
        allowed = types if isinstance(types, list) else [types]
        pytypes = {"object": dict, "array": list, "string": str, "number": (int, float),
                   "null": type(None), "boolean": bool}
        if not any(isinstance(report, pytypes[t]) and not (t == "number" and
                                                          isinstance(report, bool))
                   for t in allowed):
            raise ReportError(f"{path}: expected {' or '.join(allowed)}, "
                              f"but got {type(report).__name__}")
    if "const" in schema and report != schema["const"]:
        raise ReportError(f"{path}: expected {schema['const']!r}, but got {report!r}")
    for key in schema.get("required", []):
        if key not in report:
            raise ReportError(f"{path}.{key}: expected a value, but it is missing")
    for key, sub in schema.get("properties", {}).items():
        if key in report:
            validate(report[key], sub, f"{path}.{key}")


def write_report(run_dir: str | os.PathLike, dbc_path: str | None = None) -> dict[str, Path]:
    """Write report.json, report.png and report.html into ``run_dir``; returns the paths."""
    from bevhil.reports.html import render_html
    from bevhil.reports.runfigures import plot_report

    run_dir = Path(run_dir)
    rep = build_report(run_dir, dbc_path)
    validate(rep)
    out = {"json": run_dir / "report.json", "png": run_dir / "report.png",
           "html": run_dir / "report.html"}
    out["json"].write_text(json.dumps(rep, indent=2, default=float) + "\n")
    _, header, rows, log_path = load_run(run_dir)
    plot_report(rep, rows, log_path, out["png"])
    out["html"].write_text(render_html(rep, out["png"]))
    return out
