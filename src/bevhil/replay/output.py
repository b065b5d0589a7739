"""A replay's files: ``trace.csv`` (the run's format), ``trace.bin`` (float64, exact),
the CAN log of what the plant sent, ``replay.json`` (the comparison, the speed) and, for
a what-if, ``fig.png`` (recorded against replayed)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import can
import numpy as np

from bevhil.node.tables import FL_BRS, FL_EXT, FL_FD
from bevhil.replay import record as rr
from bevhil.replay.figure import what_if_figure
from bevhil.rundir import check_can_log, claim_run_dir
from bevhil.rundir.atomic import write_atomic, write_json_atomic
from bevhil.sim.trace import TRACE_COLUMNS

if TYPE_CHECKING:  # annotations only: the engine imports this module
    from bevhil.replay.compare import Comparison
    from bevhil.replay.engine import Replay, ReplayResult

__all__ = ["write_outputs", "write_can_log"]


def write_can_log(path: Path, rp: Replay, res: ReplayResult) -> int:
    """The frames the plant sent (not those whose send failed on the bench), python-can's
    writer for the suffix; timestamps = the cycle's deadline (s since the first).
    Returns the frames written."""


    period = rp.record.period_s
    names = rp.tables.bus_names
    n = 0
    with can.Logger(str(path)) as log:
        for j in range(res.tx.shape[0]):
            k, bus, fid, flags, ln, _m, failed = (int(v) for v in res.tx[j])
            if failed:
                continue
            log.on_message_received(can.Message(
                timestamp=k * period, arbitration_id=fid, is_extended_id=bool(flags & FL_EXT),
                is_fd=bool(flags & FL_FD), bitrate_switch=bool(flags & FL_BRS), is_rx=False,
                dlc=ln, data=bytes(res.tx_data[j, :ln]), channel=names[bus], check=False))
            n += 1
    return n


def write_outputs(out: Path, rp: Replay, res: ReplayResult, cmp: Comparison,
                  can_log: str = "can.blf") -> dict:
    """Write the replay's files into *out* (new or empty); returns the summary written as
    ``replay.json``."""

    check_can_log(can_log, "--can-log")
    claim_run_dir(out, what="--out")
    lines = [",".join(TRACE_COLUMNS)]
    lines += [",".join(f"{v:.10g}" for v in row) for row in res.trace]
    write_atomic(out / "trace.csv", ("\n".join(lines) + "\n").encode("ascii"))
    body = np.ascontiguousarray(res.trace, dtype="<f8").tobytes()
    write_atomic(out / "trace.bin", rr.binary_header(rr.FORMATS[rr.TRACE_BIN_FILE], ()) + body)
    frames = write_can_log(out / can_log, rp, res)
    summary = {"run": str(rp.record.path), "config": str(rp.cfg.source),
               "what_if": rp.what_if, "cycles": res.cycles, "run_s": res.run_s,
               "wall_s": res.wall_s, "times_real_time": res.speed,
               "frames_sent": frames, "can_log": can_log,
               "events": res.events, "comparison": cmp.to_dict()}
    if rp.what_if:

        what_if_figure(out / "fig.png", rp, res)
        summary["figure"] = "fig.png"
    write_json_atomic(out / "replay.json", json.loads(json.dumps(summary, default=str)))
    return summary
