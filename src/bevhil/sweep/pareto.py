"""Sweep figures: range against acceleration time, the Pareto front labelled, cost shown.

One panel: every configuration a dot at (0-100 km/h time, range on the cycle), coloured by
pack size (cells, N_s x N_p: the battery's cost proxy) and sized by motor peak torque
k I_peak (the motor's); the Pareto front (configurations no other beats on both time and
range) is a red line whose points say what they are (gear ratio, pack, motor torque and
power, the other swept keys); the paper's car (Seaman & McPhee 2010, evaluated with the
same metric options) is a black star.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bevhil.sweep.results import Results, pareto_front

MAX_LABELS = 10  # front points labelled, spread evenly along the front


def accel_column(res: Results) -> str:
    """``t_0_100_s`` when any configuration reached 100 km/h, else ``t_0_50_s``."""
    if "t_0_100_s" in res.columns and np.isfinite(res["t_0_100_s"]).any():
        return "t_0_100_s"
    return "t_0_50_s"


#: short names of swept keys in point labels (others: the key itself)
SHORT = {"vehicle.gear_ratio": None, "battery.cells_series": None,
         "battery.cells_parallel": None, "vehicle.mass_kg": "{:.0f} kg",
         "motor.peak_current_a": "I_pk {:.0f} A", "motor.peak_power_w": "P_pk {:.0f} W"}


def point_label(res: Results, i: int) -> str:
    """What configuration ``i`` is: gear ratio, pack layout, motor peak torque and power,
    then the other swept keys."""
    parts = []
    if "gear_ratio" in res.columns:
        parts.append(f"{float(res['gear_ratio'][i]):.3g}:1")
    ns, npar = res.columns.get("battery.cells_series"), res.columns.get("battery.cells_parallel")
    if ns is not None and npar is not None:
        parts.append(f"{int(ns[i])}S{int(npar[i])}P")
    elif "pack_cells" in res.columns:
        lay = f" ({int(npar[i])}P)" if npar is not None else (
            f" ({int(ns[i])}S)" if ns is not None else "")
        parts.append(f"{int(res['pack_cells'][i])} cells{lay}")
    if "motor_peak_torque_nm" in res.columns:
        parts.append(f"{float(res['motor_peak_torque_nm'][i]):.0f} N*m")
    if "motor_peak_power_kw" in res.columns:
        parts.append(f"{float(res['motor_peak_power_kw'][i]):.0f} kW")
    for name in res.names:
        if "." not in name or SHORT.get(name, "") is None:
            continue
        if name in ("motor.peak_current_a", "motor.peak_power_w") and \
                "motor_peak_torque_nm" in res.columns:
            continue  # shown as torque and power
        fmt = SHORT.get(name) or (name.split(".", 1)[1] + " {:g}")
        parts.append(fmt.format(float(res[name][i])))
    return ", ".join(parts)


def _label_rows(front_idx: np.ndarray) -> np.ndarray:
    if front_idx.size <= MAX_LABELS:
        return front_idx
    pick = np.unique(np.round(np.linspace(0, front_idx.size - 1, MAX_LABELS)).astype(int))
    rows: np.ndarray = front_idx[pick]
    return rows


def plot_pareto(res: Results, path: str | os.PathLike, title: str = "",
                reference: dict | None = None,
                reference_label: str = "paper's car (Seaman & McPhee 2010)") -> Path:
    """Write the figure to ``path`` (PNG by suffix); ``reference`` is the metric dict of a
    car to mark (e.g. ``metrics_for(Config(), opt)``), drawn when its values are finite."""
    import matplotlib  # noqa: PLC0415  (costly; only the CLI's figure needs it)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    xcol = accel_column(res)
    x = np.asarray(res[xcol], dtype=float)
    y = np.asarray(res["range_km"], dtype=float)
    front = pareto_front(x, y)
    ok = np.isfinite(x) & np.isfinite(y)
    fig, ax = plt.subplots(figsize=(8.5, 5.5), dpi=120)
    cells = res.columns.get("pack_cells")
    kw = res.columns.get("motor_peak_torque_nm")
    if kw is not None and ok.any() and np.isfinite(kw[ok]).all() and np.ptp(kw[ok]) > 0:
        size = 12 + 60 * (kw - np.min(kw[ok])) / np.ptp(kw[ok])
    else:
        size = np.full(len(x), 18.0)
    if cells is not None and ok.any():
        sc = ax.scatter(x[ok], y[ok], s=size[ok], c=cells[ok], cmap="viridis", alpha=0.75,
                        edgecolors="none", label="configurations", zorder=2)
        cb = fig.colorbar(sc, ax=ax, pad=0.02)
        cb.set_label("pack cells (N_s x N_p): battery cost proxy")
    else:
        ax.scatter(x[ok], y[ok], s=size[ok], c="0.55", label="configurations", zorder=2)
    fidx = np.flatnonzero(front)
    fidx = fidx[np.argsort(x[fidx])]
    ax.plot(x[fidx], y[fidx], "-", c="C3", lw=1.5, zorder=3)
    ax.scatter(x[fidx], y[fidx], s=40, facecolors="none", edgecolors="C3", lw=1.5, zorder=4,
               label=f"Pareto front ({fidx.size})")
    for k, i in enumerate(_label_rows(fidx)):
        ax.annotate(point_label(res, i), (x[i], y[i]), xytext=(8, 6 if k % 2 else -12),
                    textcoords="offset points", fontsize=7, color="C3", zorder=5,
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8))
    if reference is not None:
        rx, ry = float(reference.get(xcol, np.nan)), float(reference.get("range_km", np.nan))
        if np.isfinite(rx) and np.isfinite(ry):
            ax.scatter([rx], [ry], marker="*", s=220, c="k", zorder=6, label=reference_label)
    label = xcol.replace("t_0_", "0-").replace("_s", " km/h time, s")
    ax.set_xlabel(label + "  (lower is better)")
    ax.set_ylabel("range on the cycle, km  (higher is better)")
    if kw is not None:
        ax.text(0.99, 0.01, "dot size: motor peak torque k I_pk (motor cost proxy)",
                transform=ax.transAxes,
                ha="right", va="bottom", fontsize=7, color="0.4")
    n_bad = int((~ok).sum())
    ax.set_title(title + (f"  ({n_bad} not shown: target speed not reached)" if n_bad else ""),
                 fontsize=9)
    ax.grid(True, alpha=0.3, zorder=0)
    ax.legend(loc="best", fontsize=8, framealpha=0.9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
