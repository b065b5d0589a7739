"""Results table (CSV, Parquet), Pareto front, figure, progress, and the CLI end to end."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from bevhil.cli import main
from bevhil.sweep.results import Results, pareto_front
from bevhil.sweep.runner import Progress, run_local
from bevhil.sweep.spec import spec_from_dict

SMALL = {"sweep": {"base": "bev-realistic.toml", "chunk_size": 3},
         "metrics": {"accel_time_limit_s": 20.0},
         "parameters": {"vehicle.gear_ratio": [8.0, 10.0],
                        "battery.cells_parallel": [8, 12, 16]}}


def test_pareto_front():
    cost = np.array([1.0, 2.0, 3.0, 2.0, np.nan, 0.5, 4.0])
    ben = np.array([5.0, 6.0, 5.5, 4.0, 99.0, 1.0, 7.0])
    assert pareto_front(cost, ben).tolist() == [True, True, False, False, False, True, True]
    # ties: the same point twice is on the front once
    assert pareto_front(np.array([1.0, 1.0]), np.array([2.0, 2.0])).sum() == 1


def test_run_local_writes_csv_and_parquet(tmp_path):
    spec = spec_from_dict(SMALL, "s.toml", root="configs")
    res = run_local(spec)
    assert len(res) == 6
    assert res.names[:3] == ["config", "vehicle.gear_ratio", "battery.cells_parallel"]
    assert res["battery.cells_parallel"].tolist() == [8, 12, 16, 8, 12, 16]
    assert res["cycle_completed"].all()
    # a bigger pack (more cells in parallel) has more usable energy and more range
    assert np.all(np.diff(res["usable_energy_kwh"][:3]) > 0)
    path = res.write_csv(tmp_path / "r.csv")
    rows = list(csv.DictReader(open(path)))
    assert len(rows) == 6 and rows[0]["t_0_100_s"] == "nan"  # not reached in 20 s
    assert float(rows[0]["range_km"]) == pytest.approx(res["range_km"][0], rel=1e-9)
    assert rows[0]["cycle_completed"] == "true"
    pq = pytest.importorskip("pyarrow.parquet")
    ppath = res.write_parquet(tmp_path / "r.parquet")
    t = pq.read_table(ppath)
    assert t.num_rows == 6 and t.column_names == res.names
    np.testing.assert_array_equal(t.column("range_km").to_numpy(), res["range_km"])


def test_plot_is_written(tmp_path):
    from bevhil.sweep.pareto import plot_pareto

    res = Results({"t_0_50_s": np.array([5.0, 6.0, np.nan]), "t_0_100_s": np.full(3, np.nan),
                   "range_km": np.array([10.0, 12.0, 3.0])})
    path = plot_pareto(res, tmp_path / "p.png", title="t")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


def test_progress_plain_lines_off_a_tty():
    buf = io.StringIO()
    now = [0.0]
    pr = Progress(100, stream=buf, tty=False, every_s=5.0, clock=lambda: now[0])
    for _ in range(10):
        now[0] += 1.0
        pr.update(10)
    assert buf.getvalue().splitlines() == [
        "sweep: 10/100 configurations (10%), 10/s",
        "sweep: 60/100 configurations (60%), 10/s",
        "sweep: 100/100 configurations (100%), 10/s"]


def test_progress_bar_on_a_tty():
    buf = io.StringIO()
    now = [0.0]
    pr = Progress(4, stream=buf, tty=True, clock=lambda: now[0])
    now[0] = 1.0
    pr.update(2)
    pr.update(2)
    assert buf.getvalue() == ("\rsweep [" + "#" * 15 + "." * 15 + "] 2/4 2/s"
                              "\rsweep [" + "#" * 30 + "] 4/4 4/s\n")


def test_cli_end_to_end(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        '[sweep]\nbase = "%s"\nsample = "random"\ncount = 5\nseed = 3\nchunk_size = 2\n'
        '[metrics]\naccel_time_limit_s = 15.0\n'
        '[parameters]\n"vehicle.mass_kg" = {min = 1400.0, max = 1800.0}\n'
        % (str(__import__("pathlib").Path("configs/paper-2010.toml").resolve())))
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--out", str(out)]) == 0
    cap = capsys.readouterr()
    assert "5 configurations in" in cap.out
    assert "sweep: 5/5 configurations (100%)" in cap.err and "\r" not in cap.err
    assert (out / "results.csv").exists() and (out / "pareto.png").exists()
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 5 and all(math.isinf(float(r["top_speed_kmh"])) for r in rows)
