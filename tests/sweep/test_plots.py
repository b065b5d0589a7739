"""The Pareto figure: front points say which configuration they are; the paper's car marked."""

from __future__ import annotations

import numpy as np

from bevhil.sweep.pareto import plot_pareto, point_label
from bevhil.sweep.results import Results, pareto_front


def _res():
    return Results({
        "config": np.arange(4),
        "vehicle.gear_ratio": np.array([7.0, 9.0, 11.0, 9.0]),
        "battery.cells_parallel": np.array([8, 12, 16, 8]),
        "vehicle.mass_kg": np.array([1500.0, 1600.0, 1700.0, 1600.0]),
        "t_0_100_s": np.array([12.0, 10.0, 9.0, 14.0]),
        "range_km": np.array([30.0, 40.0, 35.0, 20.0]),
        "gear_ratio": np.array([7.0, 9.0, 11.0, 9.0]),
        "pack_cells": np.array([592, 888, 1184, 592]),
        "motor_peak_torque_nm": np.array([75.5, 75.5, 113.3, 75.5]),
        "motor_peak_power_kw": np.array([25.0, 25.0, 25.0, 25.0]),
    })


def test_point_label_says_gear_pack_motor_and_swept_keys():
    res = _res()
    assert point_label(res, 2) == "11:1, 1184 cells (16P), 113 N*m, 25 kW, 1700 kg"


def test_figure_marks_front_labels_and_reference(tmp_path):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    res = _res()
    assert pareto_front(res["t_0_100_s"], res["range_km"]).tolist() == [False, True, True,
                                                                         False]
    seen = {}
    orig = plt.Figure.savefig

    def grab(fig, *a, **k):  # look at the figure as drawn, then write it
        ax = fig.axes[0]
        seen["texts"] = [t.get_text() for t in ax.texts]
        seen["legend"] = [t.get_text() for t in ax.get_legend().get_texts()]
        return orig(fig, *a, **k)

    plt.Figure.savefig = grab
    try:
        path = plot_pareto(res, tmp_path / "p.png", title="t",
                           reference={"t_0_100_s": 11.0, "range_km": 33.0})
    finally:
        plt.Figure.savefig = orig
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "9:1, 888 cells (12P), 76 N*m, 25 kW, 1600 kg" in seen["texts"]
    assert "11:1, 1184 cells (16P), 113 N*m, 25 kW, 1700 kg" in seen["texts"]
    assert "Pareto front (2)" in seen["legend"]
    assert "paper's car (Seaman & McPhee 2010)" in seen["legend"]
