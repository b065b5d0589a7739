"""Issue 22, parts 3 and 4 in bevhil's own commands: --json (file or '-'), what simulate
prints, python-can's short flags on demo, and figures that do not hide their curves."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bevhil.cli import main

REPO = Path(__file__).resolve().parents[2]


def run(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "bevhil", *map(str, argv)],
                          capture_output=True, text=True, timeout=300, cwd=cwd)


def test_simulate_prints_where_the_default_trace_went_and_the_battery_balance(tmp_path):
    r = run("simulate", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert f"rows -> {tmp_path / 'trace.csv'}\n" in r.stdout  # absolute: says where it is
    assert (tmp_path / "trace.csv").exists()
    wall = [x for x in r.stdout.splitlines() if x.startswith("  wall ")]
    assert len(wall) == 1 and "x real time" in wall[0]
    r = run("simulate", "--scenario", "pulse-discharge", "--out", tmp_path / "p.csv",
            "--json", "-")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)  # nothing but the JSON on stdout
    (s,) = doc["scenarios"]
    eb = s["energy_balance_j"]
    assert set(eb) >= {"chemical_j", "pack_terminal_j", "internal_loss_j", "residual_rel"}
    assert abs(eb["residual_rel"]) < 1e-3  # meaningful: today's line read 1.00e+00 relative
    assert s["final_soc"] < s["initial_soc"] and s["rows"] > 0


def test_simulate_pulse_discharge_energy_line_is_the_batterys(tmp_path, capsys):
    assert main(["simulate", "--scenario", "pulse-discharge", "--out",
                 str(tmp_path / "p.csv"), "--json", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    (line,) = [x for x in out.splitlines() if "energy balance" in x]
    assert line.startswith("  battery energy balance (J): chemical ")
    rel = float(line.rsplit("(", 1)[1].split()[0])
    assert abs(rel) < 1e-3
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["scenarios"][0]["scenario"] == "pulse-discharge"


def test_check_config_json(tmp_path, capsys):
    cfg = REPO / "configs" / "paper-2010.toml"
    assert main(["check-config", str(cfg), "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] is True and doc["receives"] == ["MotorCommand", "PlantControl"]
    assert doc["status_messages"] == 5 and doc["buses"] == ["main"]
    assert main(["check-config", str(cfg), "--json", str(tmp_path / "c.json")]) == 0
    assert capsys.readouterr().out.startswith("OK: ")
    assert json.loads((tmp_path / "c.json").read_text()) == doc


def test_jitter_json_to_stdout(tmp_path, capsys):
    cap = tmp_path / "c.log"
    cap.write_text("".join(f"(1700000000.{k * 10000:06d}) can0 123#00\n" for k in range(50)
                           if k != 20))
    assert main(["jitter", str(cap), "--json", "-"]) == 0
    doc = json.loads(capsys.readouterr().out)
    (m,) = doc["messages"]
    assert m["missed"]["count"] == 1


def test_demo_has_python_cans_short_flags(capsys, monkeypatch):
    monkeypatch.delenv("CAN_CHANNEL", raising=False)
    assert main(["demo", "-i", "pcan"]) == 2
    assert "--interface pcan" in capsys.readouterr().err


def test_overlay_figure_has_one_legend_above_the_panels(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import bevhil
    from bevhil.reports import paper_figures as plots

    traces = [bevhil.simulate(None, n, step_s=0.01) for n in ("hard", "hill-up")]
    seen = {}
    real_savefig = plt.Figure.savefig

    def spy(fig, *a, **k):
        seen["fig"] = fig
        return real_savefig(fig, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plt.Figure, "savefig", spy)
        plots.plot_traces(traces, tmp_path / "o.png")
    fig = seen["fig"]
    assert all(ax.get_legend() is None for ax in fig.axes)  # nothing covers a curve
    (leg,) = fig.legends
    assert [t.get_text() for t in leg.get_texts()] == ["hard", "hill-up", "speed: actual",
                                                        "speed: desired"]
    assert (tmp_path / "o.png").read_bytes()[:4] == b"\x89PNG"


def test_pulse_figure_keeps_the_curve_off_the_frame(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import bevhil
    from bevhil.reports import paper_figures as plots

    tr = bevhil.simulate(None, "pulse-discharge")
    seen = {}
    real_savefig = plt.Figure.savefig

    def spy(fig, *a, **k):
        seen["fig"] = fig
        return real_savefig(fig, *a, **k)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(plt.Figure, "savefig", spy)
        plots.plot_traces([tr], tmp_path / "p.png")
    (ax,) = seen["fig"].axes
    lo, hi = ax.get_ylim()
    v = tr["cell_voltage_v"]
    assert lo < float(np.min(v)) - 0.02 and hi > float(np.max(v)) + 0.02
    assert lo < tr.config.battery.cell_voltage_min_v
