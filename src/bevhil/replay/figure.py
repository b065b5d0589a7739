"""The what-if figure: the recorded run against its replay with another config (same
commands at the same cycles), six panels over plant time."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bevhil.reports.paper_figures import _pyplot
from bevhil.sim.trace import TRACE_COLUMNS

if TYPE_CHECKING:  # annotations only: the engine imports this module
    from bevhil.replay.engine import Replay, ReplayResult

__all__ = ["what_if_figure"]

_PANELS = (("vehicle_speed_m_s", "Vehicle speed (m/s)", 1.0),
           ("soc", "State of charge (%)", 100.0),
           ("pack_voltage_v", "Pack voltage (V)", 1.0),
           ("pack_current_a", "Pack current (A), + = discharge", 1.0),
           ("motor_torque_nm", "Motor torque (N*m)", 1.0),
           ("motor_speed_rad_s", "Motor speed (rad/s)", 1.0))


def what_if_figure(path: Path, rp: Replay, res: ReplayResult) -> Path:
    """Write *path* (PNG): each panel the recorded trace and the replayed one."""

    plt = _pyplot()
    rec = rp.record
    rc = {c: rec.trace[:, i] for i, c in enumerate(rec.trace_columns)}
    rp_cols = {c: res.trace[:, i] for i, c in enumerate(TRACE_COLUMNS)}
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    rec_label = f"recorded ({Path(str(rec.record['files']['config'].get('source', 'run'))).name})"
    rep_label = f"replayed with {Path(str(rp.cfg.source)).name}"
    for ax, (col, label, scale) in zip(axes.ravel(), _PANELS):
        if col in rc:
            ax.plot(rc["t_s"], scale * np.asarray(rc[col]), label=rec_label, lw=1.2)
        if col in rp_cols:
            ax.plot(rp_cols["t_s"], scale * np.asarray(rp_cols[col]), "--", label=rep_label,
                    lw=1.2)
        ax.set(ylabel=label)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set(xlabel="Plant time (s)")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"What-if replay of {rec.path.name}: the recorded commands against "
                 f"{Path(str(rp.cfg.source)).name}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
