"""report.png: the loop's lateness (histogram, timeline with overruns and deadline misses),
the missed CAN frames of every cyclic message over time, and each message's lateness
histogram (cyclictest style, against the frame's own grid slot).

Everything drawn comes from the report dict (``report.json``) and the timing rows.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bevhil.rt.timing import TC

if TYPE_CHECKING:  # annotations only: matplotlib is imported when a figure is drawn
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.gridspec import GridSpec

#: Per-message lateness histograms drawn (messages the DBC names first).
MAX_MESSAGE_PANELS = 12
_MISS_COLOR = "tab:red"
_FAULT_COLOR = "tab:orange"


def _label(m: dict) -> str:
    name = m.get("name") or m["id_hex"]
    return f"{name} ({m['direction']})"


def _title(report: dict) -> str:
    run = report.get("run") or {}
    started = (run.get("bevhil") or {}).get("started_utc")
    parts = [f"bevhil run {Path(report['run_dir']).name}"]
    src = run.get("config_source")
    if src:
        parts.append("config " + ("built-in defaults (the paper's car)" if src.startswith("<")
                                  else Path(src).name))
    if started:
        parts.append(f"started {started.replace('T', ' ')}")
    loop = report["loop"]
    parts.append(f"{loop['cycles']} cycles of {loop['period_s'] * 1e3:g} ms "
                 f"({loop['duration_s']:.1f} s)")
    return " · ".join(parts)


def _cyclic(report: dict) -> list[dict]:
    """Messages with a nominal period and at least two frames, named ones first."""
    msgs = [m for m in report["messages"] if m.get("missed") is not None]
    return sorted(msgs, key=lambda m: (m.get("name") is None, m["id"], m["direction"]))


def _keep_off_the_frame(ax: Axes, hi: float) -> None:
    """x from a little below 0 to a little past ``hi``: the bars at 0 µs and at the maximum
    stand clear of the axes' frame instead of merging into it; five ticks at most, so the
    labels of wide ranges (µs up to 10^5) do not run into each other."""
    from matplotlib.ticker import MaxNLocator  # noqa: PLC0415 (matplotlib costs ~0.5 s to import: only when a figure is drawn)

    ax.set_xlim(-0.03 * hi, 1.03 * hi)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=5, min_n_ticks=3))


def _loop_panels(fig: Figure, gs: GridSpec, rows: np.ndarray, loop: dict) -> None:
    late_us = rows[:, TC["late_s"]] * 1e6
    comp_us = rows[:, TC["compute_s"]] * 1e6
    ax = fig.add_subplot(gs[0, 0])
    if late_us.size:
        hi = max(10.0, float(late_us.max()), float(comp_us.max()))
        bins = np.linspace(0.0, hi * 1.02, 101)
        ax.hist(late_us, bins=bins.tolist(), log=True, color="tab:blue", label="wake lateness")
        ax.hist(comp_us, bins=bins.tolist(), log=True, color="tab:orange", alpha=0.5, label="compute")
        ax.legend(fontsize=8)
        _keep_off_the_frame(ax, bins[-1])
    ax.set(xlabel="µs", ylabel="cycles (log)", title="Loop: lateness and compute time")
    ax = fig.add_subplot(gs[0, 1:])
    due = rows[:, TC["due_s"]]
    ax.plot(due, late_us, ".", ms=2, color="tab:blue", label="wake lateness")
    # events as ticks along the top edge: an overrun's wake may well have been on time
    trans = ax.get_xaxis_transform()
    over = rows[:, TC["overrun"]] > 0.5
    if over.any():
        ax.plot(due[over], np.full(int(over.sum()), 0.96), "|", ms=8, mew=1.0,
                color=_MISS_COLOR, transform=trans,
                label=f"overrun ({loop['overruns']['count']})")
    misses = np.asarray(loop["deadline_misses"]["times_s"], dtype=float)
    if misses.size:
        ax.plot(misses, np.full(misses.size, 0.90), "|", ms=8, mew=1.0, color="black",
                transform=trans, label=f"deadline miss ({loop['deadline_misses']['count']})")
    if due.size:
        top = max(10.0, float(late_us.max())) * 1.3  # the event ticks above the data
        ax.set_ylim(-0.03 * top, top)  # cycles on time stand clear of the bottom frame
    ax.set(xlabel="time since start (s)", ylabel="lateness (µs)")
    ax.set_title("Loop: wake lateness per cycle", loc="left")
    # above the axes, right of the title: nothing of the data is covered
    ax.legend(fontsize=8, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3,
              frameon=False, borderaxespad=0.2)


def _missed_panel(ax: Axes, msgs: list[dict], duration_s: float) -> None:
    """One row per message; a red bar over every run of missed slots."""
    total = sum(m["missed"]["count"] for m in msgs)
    labels = []
    for y, m in enumerate(msgs):
        mi = m["missed"]
        T = m["nominal_period_s"]
        labels.append(f"{_label(m)}  {mi['count']} of {mi['count'] + m['count']}")
        if mi["runs"]:
            starts = np.array([r["at_s"] for r in mi["runs"]]) - 0.5 * T
            widths = np.array([r["slots"] for r in mi["runs"]]) * T
            # a run is drawn at least 0.2 % of the time axis wide, so one slot shows
            widths = np.maximum(widths, 0.002 * max(duration_s, T))
            ax.broken_barh(list(zip(starts, widths, strict=True)), (y - 0.35, 0.7),
                           color=_MISS_COLOR)
        if mi["run_count"] > len(mi["runs"]):
            ax.text(1.0, y, f" +{mi['run_count'] - len(mi['runs'])} runs", va="center",
                    fontsize=7, transform=ax.get_yaxis_transform())
    ax.set_yticks(range(len(msgs)), labels, fontsize=8)
    ax.set_ylim(len(msgs) - 0.5, -0.5)
    ax.set_xlim(0.0, max(duration_s, 1e-3))
    ax.grid(True, axis="x", alpha=0.3)
    ax.set(xlabel="time since the first frame (s)")
    ax.set_title(f"Missed CAN frames (grid slots without a frame): {total} in total"
                 if msgs else "Missed CAN frames: no cyclic messages")
    if msgs and not total:
        ax.text(0.5, 0.5, "no missed frames", ha="center", va="center",
                transform=ax.transAxes, color="0.4")


def _faults_panel(ax: Axes, faults: list[dict], duration_s: float) -> None:
    """One row per fault, under the missed frames on the same time axis: a bar from its
    start to its end (to the run's end while it was still active), labelled with what it
    changed."""
    for y, f in enumerate(faults):
        t0 = f["applied_s"]
        if t0 is None:
            continue
        t1 = f["ended_s"] if f["ended_s"] is not None else duration_s
        w = max(t1 - t0, 0.002 * max(duration_s, 1e-3))
        ax.broken_barh([(t0, w)], (y - 0.35, 0.7), color=_FAULT_COLOR)
    ax.set_yticks(range(len(faults)),
                  [f"{f['id']} {f['kind']} {f['target']}" for f in faults], fontsize=8)
    ax.set_ylim(len(faults) - 0.5, -0.5)
    ax.grid(True, axis="x", alpha=0.3)
    ax.set(xlabel="time since the loop's start (s)")
    ax.set_title(f"Injected faults: {len(faults)}", loc="left")


def _message_panel(ax: Axes, m: dict) -> None:
    lat = m.get("lateness_us")
    mi = m["missed"]
    T = m["nominal_period_s"]
    ax.set_title(f"{_label(m)}, {T * 1e3:g} ms: {m['count']} frames, "
                 f"{mi['count']} missed", fontsize=9,
                 color=_MISS_COLOR if mi["count"] else "black")
    ax.set(xlabel="lateness against own slot (µs)", ylabel="frames (log)")
    if not lat:
        ax.text(0.5, 0.5, "no lateness samples", ha="center", va="center",
                transform=ax.transAxes, color="0.4")
        return
    us = np.asarray(lat["histogram"]["us"], dtype=float)
    cnt = np.asarray(lat["histogram"]["count"], dtype=float)
    hi = max(float(lat["max"]), 1.0)
    nbins = int(min(80, math.ceil(hi) + 1))
    edges = np.linspace(0.0, math.ceil(hi) + 1.0, nbins + 1)
    ax.hist(us, bins=edges.tolist(), weights=cnt, log=True, color="tab:green")
    ax.axvline(lat["p99"], color="k", ls="--", lw=0.8)
    right = lat["p99"] > 0.75 * edges[-1]
    ax.text(lat["p99"], 0.97, f" p99 {lat['p99']:.0f} " if right else f" p99 {lat['p99']:.0f}",
            transform=ax.get_xaxis_transform(), va="top", ha="right" if right else "left",
            fontsize=7)
    _keep_off_the_frame(ax, edges[-1])


def plot_report(report: dict, rows: np.ndarray, log_path: Path | None, path: Path) -> Path:
    """Draw report.png from ``report`` and the timing ``rows``; ``log_path`` is not read
    (the per-message figures come from the report) and is kept for callers."""
    import matplotlib  # noqa: PLC0415 (matplotlib costs ~0.5 s to import: only when a figure is drawn)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 (matplotlib costs ~0.5 s to import: only when a figure is drawn)

    msgs = _cyclic(report)
    panels = msgs[:MAX_MESSAGE_PANELS]
    ncols = 3
    nmsg_rows = (len(panels) + ncols - 1) // ncols
    miss_h = 0.6 + 0.28 * max(1, len(msgs))
    faults = report.get("faults") or []
    heights = [3.4, miss_h] + ([0.8 + 0.28 * len(faults)] if faults else []) + [3.0] * nmsg_rows
    fig = plt.figure(figsize=(14, sum(heights) + 0.8))
    gs = fig.add_gridspec(len(heights), ncols, height_ratios=heights)
    _loop_panels(fig, gs, rows, report["loop"])
    duration = max((m["last_s"] for m in report["messages"]), default=0.0)
    ax_miss = fig.add_subplot(gs[1, :])
    _missed_panel(ax_miss, msgs, duration)
    top = 2
    if faults:
        _faults_panel(fig.add_subplot(gs[2, :], sharex=ax_miss), faults, duration)
        top = 3
    for i, m in enumerate(panels):
        _message_panel(fig.add_subplot(gs[top + i // ncols, i % ncols]), m)
    fig.suptitle(_title(report), fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
