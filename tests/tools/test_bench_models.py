"""`bench --model-cost`: every solver's per-iteration CPU under each model, and the ratios to PCSM's."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.app.bench.large import _per_iteration
from slam_ogm.app.bench.models import METHODS, bench_model_cost, format_model_cost


def test_the_target_line_says_met_only_when_every_ratio_is_within_it():
    figures = {"world": "cave", "ratio_to_pcsm": {
        "beam-normal": {"bp-max": 1.10, "dd": 1.2, "srmp": 0.95},     # the worst, 1.2, is within 1.2x
        "beam-chord": {"bp-max": 1.05, "dd": 1.25, "srmp": 1.01},     # dd's 1.25 is not
    }}
    normal, chord = format_model_cost(figures)
    assert "bp-max 1.10, dd 1.20, srmp 0.95" in normal and normal.endswith("| <= 1.2 (met) |")
    assert "bp-max 1.05, dd 1.25, srmp 1.01" in chord and chord.endswith("| <= 1.2 (missed) |")
    assert normal.startswith("| beam-normal:") and "(1 thread, cave)" in normal


def test_per_iteration_cpu_leaves_the_first_row_out():
    # the steps between the rows after the first (set-up excluded): CPU 0.9 -> 1.1 -> 1.4 -> 1.5, steps 0.2,
    # 0.3, 0.1, median 0.2 (the first row's 0.5 and the 0.4 up to 0.9 left out); wall steps 0.5, 0.4, 0.7
    trace = np.array([[0.5, 1.0], [0.9, 2.0], [1.1, 2.5], [1.4, 2.9], [1.5, 3.6]])
    assert _per_iteration(trace) == pytest.approx((0.2, 0.5))
    # one row: the only figure there is
    assert _per_iteration(np.array([[0.25, 0.5]])) == pytest.approx((0.25, 0.5))


def test_model_cost_reports_every_solver_under_every_model():
    f = bench_model_cost(repeats=1, seconds=4.0)
    rows = f["per_iteration_cpu_seconds"]
    assert set(rows) == {"pcsm", "beam-normal", "beam-chord"}
    assert rows["beam-chord"]["edges"] > rows["pcsm"]["edges"] == rows["beam-normal"]["edges"]  # traced past readings
    for name, ratios in f["ratio_to_pcsm"].items():
        assert set(ratios) == set(METHODS)
        for m, r in ratios.items():
            assert r == rows[name][m] / rows["pcsm"][m] and r > 0
    lines = format_model_cost(f)
    assert len(lines) == 2
    for line, ratios in zip(lines, f["ratio_to_pcsm"].values()):
        assert line.endswith("(met) |" if max(ratios.values()) <= 1.2 else "(missed) |")
