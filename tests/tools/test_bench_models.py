"""`bench --model-cost`: every solver's per-iteration CPU under each model, and the ratios to PCSM's."""

from __future__ import annotations

from slam_ogm.app.bench.models import METHODS, bench_model_cost, format_model_cost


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
    assert len(lines) == 2 and all("<= 1.2" in line for line in lines)
