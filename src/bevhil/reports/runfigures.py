"""report.png: loop lateness histogram (log count) and timeline, per-message periods."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np


def _periods_by_message(log_path: Path | None, names: dict[int, str], limit: int = 12):
    """Frame periods (s) per arbitration id and direction, from the CAN log."""
    if log_path is None:
        return {}
    last: dict[tuple[int, bool], float] = {}
    per: dict[tuple[int, bool], list[float]] = {}
    with can.LogReader(str(log_path)) as reader:
        for msg in reader:
            if msg.is_error_frame:
                continue
            key = (msg.arbitration_id, bool(msg.is_rx))
            t0 = last.get(key)
            if t0 is not None:
                per.setdefault(key, []).append(msg.timestamp - t0)
            last[key] = msg.timestamp
    keys = sorted(per, key=lambda k: (k[0] not in names, k))[:limit]
    return {k: np.asarray(per[k]) for k in keys}


def plot_report(report: dict, rows: np.ndarray, log_path: Path | None, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bevhil.rt.timing import TC

    names = {m["id"]: m["name"] for m in report["messages"] if m.get("name")}
    nominal = {m["id"]: m.get("nominal_period_s") for m in report["messages"]}
    periods = _periods_by_message(log_path, names)
    ncols = 3
    nper = max(1, len(periods))
    nrows = 1 + (nper + ncols - 1) // ncols
    fig = plt.figure(figsize=(13, 3.6 * nrows))
    gs = fig.add_gridspec(nrows, ncols)
    late_us = rows[:, TC["late_s"]] * 1e6
    comp_us = rows[:, TC["compute_s"]] * 1e6
    ax = fig.add_subplot(gs[0, 0])
    if late_us.size:
        hi = max(10.0, float(late_us.max()))
        bins = np.arange(0.0, hi + 2.0, max(1.0, hi / 200.0))
        ax.hist(late_us, bins=bins, log=True, color="tab:blue", label="wake lateness")
        ax.hist(comp_us, bins=bins, log=True, color="tab:orange", alpha=0.5,
                label="compute")
    ax.set(xlabel="µs", ylabel="cycles (log)", title="Loop lateness histogram")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(gs[0, 1:])
    due = rows[:, TC["due_s"]]
    ax.plot(due, late_us, ".", ms=2, color="tab:blue", label="wake lateness")
    over = rows[:, TC["overrun"]] > 0.5
    if over.any():
        ax.plot(due[over], late_us[over], "rx", ms=4, label="overrun")
    ax.set(xlabel="time since start (s)", ylabel="lateness (µs)", title="Lateness timeline")
    ax.legend(fontsize=8, loc="upper right")
    for i, (key, per) in enumerate(periods.items()):
        ax = fig.add_subplot(gs[1 + i // ncols, i % ncols])
        arb, rx = key
        ax.hist(per * 1e3, bins=60, log=True, color="tab:green")
        nom = nominal.get(arb)
        if nom:
            for f in (0.9, 1.0, 1.1):
                ax.axvline(nom * 1e3 * f, color="k", ls="--" if f != 1.0 else "-", lw=0.8)
        label = names.get(arb, f"0x{arb:X}")
        ax.set(xlabel="period (ms)", ylabel="frames (log)",
               title=f"{label} ({'rx' if rx else 'tx'})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
