"""report.html: one self-contained page (figure inline as base64, no external resources)."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path


def _fmt(v: object) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def _dist_row(name: str, d: dict, unit: str) -> str:
    cells = "".join(f"<td>{_fmt(d.get(k))}</td>" for k in
                    ("count", "min", "avg", "p50", "p90", "p99", "p99_9", "max"))
    return f"<tr><th>{html.escape(name)} ({unit})</th>{cells}</tr>"


#: Runs of missed frames listed per message (the counts are complete).
HTML_MISSED_RUNS = 50


def _ms_or_none(v):
    return None if v is None else v * 1e3


def _missed_section(messages: list[dict]) -> str:
    lost = [m for m in messages if m.get("missed") and m["missed"]["count"]]
    if not lost:
        return ("<p>No missed frames: every grid slot between a message's first and last "
                "frame has its frame.</p>")
    out = ["<p>A missed frame is a slot of the message's grid (its nominal period) with no "
           "frame; times are the slot's, in seconds since the capture's first frame.</p>",
           "<table><tr><th>name</th><th>id</th><th>dir</th><th>missed</th><th>of slots</th>"
           "<th>fraction</th><th>runs</th><th>longest run</th><th>runs: first slot (s) × slots"
           "</th></tr>"]
    for m in lost:
        mi = m["missed"]
        runs = ", ".join(f"{r['at_s']:.3f}" + (f" ×{r['slots']}" if r["slots"] > 1 else "")
                         for r in mi["runs"][:HTML_MISSED_RUNS])
        more = mi["run_count"] - min(len(mi["runs"]), HTML_MISSED_RUNS)
        if more > 0:
            runs += f", … and {more} more"
        cells = (m.get("name") or "", m.get("id_hex"), m.get("direction"), mi["count"],
                 mi["count"] + m["count"], f"{100 * mi['fraction']:.3g} %", mi["run_count"],
                 mi["longest_run"])
        out.append("<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in cells)
                   + f'<td style="text-align:left">{html.escape(runs)}</td></tr>')
    out.append("</table>")
    return "\n".join(out)


def _faults_section(faults: list[dict]) -> str:
    """The injected faults (docs/faults.md): what, on what, from when to when."""
    if not faults:
        return ""
    rows = "".join(
        f"<tr><td>{f['id']}</td><td>{html.escape(f['kind'])}</td>"
        f"<td>{html.escape(f['target'])}</td>"
        f"<td>{html.escape(', '.join(f'{k}={v}' for k, v in f['params'].items()))}</td>"
        f"<td>{_fmt(f['applied_s'])}</td><td>{_fmt(f['ended_s'])}</td>"
        f"<td>{html.escape(f['end'] or 'active at the end')}</td></tr>" for f in faults)
    return ("<h2>Injected faults</h2><table><tr><th>id</th><th>kind</th><th>target</th>"
            "<th>parameters</th><th>applied (s)</th><th>ended (s)</th><th>end</th></tr>"
            f"{rows}</table>")


def _recording_html(rec: dict) -> str:
    """The recording's state and losses: a red box at the top when anything was lost."""
    if not rec:
        return ""
    losses = rec.get("losses") or []
    rows = "".join(
        f"<tr><td>{_fmt(e.get('file') or 'run')}</td><td>{_fmt(e.get('stream'))}</td>"
        f"<td>{_fmt(e.get('count') if e.get('count') is not None else 'unknown')}</td>"
        f"<td style=\"text-align:left\">{_fmt(e.get('reason'))}</td></tr>" for e in losses)
    table = ("<table><tr><th>file</th><th>stream</th><th>lost</th><th>why</th></tr>"
             f"{rows}</table>") if losses else ""
    if rec.get("loss"):
        return ('<div class="loss" id="recording-loss"><h2>Recording incomplete</h2>'
                f"<p>State: <b>{_fmt(rec.get('state'))}</b>. This run's files do not hold "
                f"everything the loop recorded:</p>{table}</div>")
    if losses:
        return f"<p>Recording: {_fmt(rec.get('state'))}.</p>{table}"
    return f"<p>Recording: {_fmt(rec.get('state'))}, nothing lost.</p>"


def render_html(rep: dict, png: Path) -> str:
    loop = rep["loop"]
    img = base64.b64encode(Path(png).read_bytes()).decode("ascii")
    head = ("<tr><th></th><th>count</th><th>min</th><th>avg</th><th>p50</th><th>p90</th>"
            "<th>p99</th><th>p99.9</th><th>max</th></tr>")
    msg_rows = []
    for m in rep["messages"]:
        per = m.get("period") or {}
        lat = m.get("lateness_us") or {}
        missed = m.get("missed")
        msg_rows.append(
            "<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in (
                m.get("name") or "", m.get("id_hex"), m.get("direction"), m.get("count"),
                None if missed is None else missed["count"],
                _ms_or_none(m.get("nominal_period_s")), _ms_or_none(per.get("mean_s")),
                _ms_or_none(per.get("std_s")), _ms_or_none(per.get("min_s")),
                _ms_or_none(per.get("max_s")), m.get("outside_10pct"), lat.get("p50"),
                lat.get("p99"), lat.get("max"))) + "</tr>")
    cl = rep["command_latency"]
    run = rep.get("run") or {}
    settings = json.dumps({k: run[k] for k in run if k not in ("config",)}, indent=2,
                          default=str)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>bevhil run report</title>
<style>
body {{ font-family: sans-serif; margin: 2em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
td, th {{ border: 1px solid #bbb; padding: 3px 8px; text-align: right; }}
th {{ background: #eee; }} pre {{ background: #f6f6f6; padding: 1em; overflow-x: auto; }}
img {{ max-width: 100%; }}
.loss {{ border: 3px solid #c00; background: #fee; padding: 0 1em; }}
.loss h2 {{ color: #c00; }}
</style></head><body>
<h1>bevhil run report</h1>
{_recording_html(rep.get("recording") or {})}
<p>Run directory: <code>{html.escape(rep["run_dir"])}</code>. Loop period
{loop["period_s"] * 1e3:.3g} ms, {loop["cycles"]} cycles, {loop["duration_s"]:.3f} s.</p>
<h2>Loop timing</h2>
<p>Lateness is wake time minus deadline, truncated to µs, as cyclictest reports it.</p>
<table>{head}{_dist_row("wake lateness", loop["lateness_us"], "µs")}
{_dist_row("compute", loop["compute_us"], "µs")}</table>
<p>Overruns: {loop["overruns"]["count"]}. Deadline misses: {loop["deadline_misses"]["count"]}
({100 * loop["deadline_misses"]["fraction"]:.4f} % of deadlines).
Frames in: {loop["frames_in"]}, out: {loop["frames_out"]}.</p>
<h2>Command to response</h2>
<p>{cl["commands"]} commands, {cl["echoed"]} echoed in CommandCounterEcho; bound
{_fmt(None if cl["bound_s"] is None else cl["bound_s"] * 1e3)} ms (2 loop periods + the
MotorStatus period); within bound at p99: {_fmt(cl["within_bound"])}.</p>
<table>{head}{_dist_row("latency", cl["latency_ms"], "ms")}</table>
<h2>Messages</h2>
<p>Lateness is each frame's time minus the time of its own slot on the message's grid
(cyclictest style); a lost frame is a missed slot, not lateness.</p>
<table><tr><th>name</th><th>id</th><th>dir</th><th>frames</th><th>missed</th>
<th>nominal (ms)</th><th>mean (ms)</th><th>std (ms)</th><th>min (ms)</th><th>max (ms)</th>
<th>outside ±10%</th><th>lateness p50 (µs)</th><th>lateness p99 (µs)</th>
<th>lateness max (µs)</th></tr>
{"".join(msg_rows)}</table>
<h2>Missed frames</h2>
{_missed_section(rep["messages"])}
{_faults_section(rep.get("faults") or [])}
<h2>Figures</h2>
<img alt="loop lateness histogram and timeline, missed frames over time, lateness histogram \
of every message" src="data:image/png;base64,{img}">
<h2>Run settings</h2>
<pre>{html.escape(settings)}</pre>
</body></html>
"""
