"""Sweep figures: acceleration time against range, the Pareto front marked."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bevhil.sweep.results import Results, pareto_front


def accel_column(res: Results) -> str:
    """``t_0_100_s`` when any configuration reached 100 km/h, else ``t_0_50_s``."""
    if "t_0_100_s" in res.columns and np.isfinite(res["t_0_100_s"]).any():
        return "t_0_100_s"
    return "t_0_50_s"


def plot_pareto(res: Results, path: str | os.PathLike, title: str = "") -> Path:
    """Scatter of acceleration time (x) against range (y); the front of configurations no
    other beats on both is drawn as a line and listed in the legend."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    xcol = accel_column(res)
    x = np.asarray(res[xcol], dtype=float)
    y = np.asarray(res["range_km"], dtype=float)
    front = pareto_front(x, y)
    ok = np.isfinite(x) & np.isfinite(y)
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    ax.scatter(x[ok & ~front], y[ok & ~front], s=12, c="0.6", label="configurations")
    order = np.argsort(x[front])
    ax.plot(x[front][order], y[front][order], "o-", c="C3", ms=5,
            label=f"Pareto front ({int(front.sum())})")
    label = xcol.replace("t_0_", "0-").replace("_s", " km/h time, s")
    ax.set_xlabel(label)
    ax.set_ylabel("range on the cycle, km")
    n_bad = int((~ok).sum())
    ax.set_title(title + (f"  ({n_bad} not shown: target speed not reached)" if n_bad else ""),
                 fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
