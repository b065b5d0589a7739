"""The loop's side of the replay record, at start (before the first deadline).

:func:`write_start` is called by :meth:`bevhil.rt.loop.HilLoop.prepare` once the recorder's
writer has opened the files: it copies the effective configuration, its source file, the
mapping and the DBC into ``RUN_DIR/replay/`` with their SHA-256, saves the node's and the
plant's arrays as they enter the first cycle (``initial.npz``) and writes ``record.json``.
Nothing here runs on a deadline; the per-cycle part is :mod:`bevhil.rt.recorder`
(``replay_cycle``, ``replay_ring``).
"""

from __future__ import annotations

import json
import math
import shutil
from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bevhil.config.load import to_dict
from bevhil.node import kernel as kn
from bevhil.replay import record as rr
from bevhil.rundir.atomic import write_atomic, write_json_atomic
from bevhil.sim.trace import TRACE_COLUMNS

if TYPE_CHECKING:  # annotations only: the loop imports this module
    from bevhil.config import Config
    from bevhil.rt.loop import HilLoop

__all__ = ["write_start", "config_toml", "bevhil_version"]


def bevhil_version() -> str:
    try:

        return version("bevhil")
    except Exception:  # pragma: no cover
        return "unknown"


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest text that round-trips the float64
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string is JSON's string syntax
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"config value: expected a TOML scalar, list or table, but got {type(v).__name__}")


def config_toml(cfg: Config) -> str:
    """Every key of *cfg* as TOML that loads back to the same Config (floats exact)."""

    lines = [f"# the effective configuration of this run (from {cfg.source}), written by bevhil"]
    for sec, table in to_dict(cfg).items():
        lines.append(f"\n[{sec}]")
        for k, v in table.items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def write_start(loop: HilLoop) -> None:
    """The copies, ``initial.npz`` and ``record.json`` of *loop*'s run (see the module)."""
    rec = loop.recorder
    assert rec is not None  # the loop calls this only when it records
    d = Path(rec.dir) / rr.REPLAY_DIR
    d.mkdir(exist_ok=True)
    cfg = loop.cfg
    files: dict = {}
    write_atomic(d / "config.toml", config_toml(cfg).encode("utf-8"))
    files["config"] = {"file": "config.toml", "sha256": rr.sha256_file(d / "config.toml"),
                       "source": str(cfg.source)}
    src = Path(str(cfg.source))
    if not str(cfg.source).startswith("<") and src.is_file():
        shutil.copyfile(src, d / "config.source.toml")
        files["config_source"] = {"file": "config.source.toml", "source": str(src.resolve()),
                                  "sha256": rr.sha256_file(d / "config.source.toml")}
    mp = loop.mapping
    shutil.copyfile(mp.source, d / "mapping.toml")
    files["mapping"] = {"file": "mapping.toml", "source": str(Path(mp.source).resolve()),
                        "sha256": rr.sha256_file(d / "mapping.toml")}
    dbc = Path(mp.dbc_path)
    (d / "dbc").mkdir(exist_ok=True)
    shutil.copyfile(dbc, d / "dbc" / dbc.name)
    files["dbc"] = {"file": f"dbc/{dbc.name}", "source": str(dbc.resolve()),
                    "sha256": rr.sha256_file(d / "dbc" / dbc.name)}
    node, plant, t = loop.node, loop.plant, loop.tables
    external = bool(loop.external)
    # Any: mypy would match **arrays against savez's allow_pickle: bool as well
    arrays: dict[str, Any] = {"s": node.s, "n": node.n, "ms": node.ms, "ring": node.ring, "par": node.par,
              "init": node.init, "flt": node.flt, "dq_meta": node.dq_meta,
              "dq_data": node.dq_data, "msg": t.msg, "bind": t.bind, "bindf": t.bindf,
              "enum": t.enum, "muxv": t.muxv, "reserved": t.reserved, "e2e": t.e2e}
    terrain = getattr(plant, "terrain", None)
    if not external:
        assert terrain is not None  # a plant stepped by the kernels has its terrain
        arrays["buf"] = plant.buf
        arrays["grade_x"] = np.asarray(terrain.grade_x, dtype=np.float64)
        arrays["grade_rad"] = np.asarray(terrain.grade_rad, dtype=np.float64)
    with open(d / "initial.npz.tmp", "wb") as fh:
        np.savez(fh, **arrays)
    (d / "initial.npz.tmp").replace(d / "initial.npz")
    record = {
        "format": "bevhil-replay-record", "version": rr.RECORD_VERSION,
        "bevhil_version": bevhil_version(),
        "replayable": not external,
        "why_not": ("the plant is an FMU stepped from Python (plant.fmu): the replay "
                    "re-simulates the built-in plant only") if external else None,
        "loop": {"rate_hz": loop.rate_hz, "period_s": loop.period,
                 "overrun_policy": loop.sched.policy, "max_catchup_steps": int(node.par[kn.P_MAX_CATCHUP]),
                 "status_window_cycles": int(node.ring.shape[0]), "max_rx": int(node.max_rx),
                 "trace_every_cycles": int(loop.trace_every), "raw_path": bool(loop.raw)},
        "buses": list(t.bus_names),
        "trace_columns": list(TRACE_COLUMNS),
        "terrain": None if terrain is None else {
            "name": terrain.name, "grade_by_distance": bool(terrain.grade_by_distance)},
        "files": files,
        "streams": {"cycles": rr.CYCLES_FILE, "frames": rr.FRAMES_FILE,
                    "trace": rr.TRACE_BIN_FILE, "initial": rr.INITIAL_FILE},
    }
    write_json_atomic(d / "record.json", record)

