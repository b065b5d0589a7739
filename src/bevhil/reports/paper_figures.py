"""Paper-style figures (Seaman & McPhee 2010, Figs. 4-7) from offline traces."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib  # noqa: PLC0415 (matplotlib costs ~0.5 s to import: only when a figure is drawn)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 (matplotlib costs ~0.5 s to import: only when a figure is drawn)

    return plt


def plot_traces(traces: Sequence, path: str | os.PathLike) -> Path:
    """Figs. 5-7 equivalents: speed vs desired (Fig. 5), SOC (Figs. 6-7), grade and
    elevation, pack voltage and current; every trace overlaid. A pulse-discharge trace
    gives the Fig. 4 cell-voltage plot instead."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cell_only = [tr for tr in traces if tr.scenario.name == "pulse-discharge"]
    vehicle = [tr for tr in traces if tr.scenario.name != "pulse-discharge"]
    if cell_only and not vehicle:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        lo, hi = 3.0, 4.2  # the paper's axis, widened so that no curve runs along the frame
        for tr in cell_only:
            v = np.asarray(tr["cell_voltage_v"])
            ax.plot(tr["t_s"], v, label="modelled cell")
            if v.size:
                lo, hi = min(lo, float(np.nanmin(v))), max(hi, float(np.nanmax(v)))
        cut = getattr(getattr(cell_only[0], "config", None), "battery", None)
        if cut is not None:
            ax.axhline(cut.cell_voltage_min_v, color="0.4", ls="--", lw=0.8,
                       label=f"cut-off {cut.cell_voltage_min_v:g} V")
            lo = min(lo, cut.cell_voltage_min_v)
        pad = 0.04 * (hi - lo)
        ax.set(xlabel="Time (s)", ylabel="Voltage (V)", ylim=(lo - pad, hi + pad),
               title="Pulsed constant-current discharge of one cell (cf. paper Fig. 4)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower left")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return path
    fig, axes = plt.subplots(3, 2, figsize=(12, 10), sharex=True)
    ax_v, ax_soc, ax_grade, ax_elev, ax_u, ax_i = axes.ravel()
    for tr in vehicle:
        lab = tr.scenario.name
        t = tr["t_s"]
        line, = ax_v.plot(t, tr["vehicle_speed_m_s"], label=f"{lab} actual")
        ax_v.plot(t, tr["desired_speed_m_s"], "--", color=line.get_color(), alpha=0.6,
                  label=f"{lab} desired")
        ax_soc.plot(t, 100.0 * tr["soc"], label=lab)
        ax_grade.plot(t, np.degrees(tr["grade_rad"]), label=lab)
        ax_elev.plot(t, tr["elevation_m"], label=lab)
        ax_u.plot(t, tr["pack_voltage_v"], label=lab)
        ax_i.plot(t, tr["pack_current_a"], label=lab)
    ax_v.set(ylabel="Velocity (m/s)", title="Drive cycle: speed vs time (cf. Fig. 5)")
    ax_soc.set(ylabel="State of charge (%)", title="State of charge (cf. Figs. 6-7)")
    ax_grade.set(ylabel="Grade (deg)", title="Terrain")
    ax_elev.set(ylabel="Elevation (m)", title="Elevation")
    ax_u.set(ylabel="Pack voltage (V)", xlabel="Time (s)", title="Pack terminal voltage")
    ax_i.set(ylabel="Pack current (A), + = discharge", xlabel="Time (s)", title="Pack current")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    # one legend for the figure, above the panels: per-panel legends covered the curves
    from matplotlib.lines import Line2D  # noqa: PLC0415 (matplotlib costs ~0.5 s to import: only when a figure is drawn)

    handles = [Line2D([], [], color=line.get_color(), label=line.get_label())
               for line in ax_soc.get_lines()]
    if any(tr["desired_speed_m_s"].size for tr in vehicle):
        handles += [Line2D([], [], color="0.3", label="speed: actual"),
                    Line2D([], [], color="0.3", ls="--", alpha=0.6, label="speed: desired")]
    fig.legend(handles=handles, loc="upper center", ncol=min(len(handles), 6), fontsize=9,
               frameon=False, bbox_to_anchor=(0.5, 1.0))
    nrows_legend = (len(handles) + 5) // 6
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.03 * nrows_legend))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
