"""The large-log benchmark's pieces on a small graph (the full section runs minutes: `bench --large`)."""

import json

import numpy as np

from slam_ogm.app.bench import large as bench_large
from slam_ogm.core.grid import GridSpec
from slam_ogm.graph.tracing import trace_rays
from slam_ogm.model.sensor import SensorModel
from slam_ogm.sim.simulator import simulate
from tests.data import require_data


def test_kernels_report_edges_per_second_and_equal_numbers_on_every_thread_count(monkeypatch):
    monkeypatch.setattr(bench_large, "KERNEL_ITERS", {"bp-max": 3, "dd": 3})
    scans = simulate("cave", seconds=4, seed=1, progress=False)
    graph = trace_rays(scans, GridSpec.from_scans(scans, 0.1), min_chord=0.5)
    out = bench_large.bench_kernels(scans, graph, SensorModel(), repeats=1)
    rows = [v for k, v in out.items() if k.endswith(("_thread", "_threads"))]
    assert rows and all(r["bp-max"]["edges_per_second"] > 0 and r["trace"]["cells_per_second"] > 0 for r in rows)
    assert all(r["trace"]["same_graph"] and r["trace_reused_memory"]["same_graph"] for r in rows)
    assert all(r["trace_reused_memory"]["cells_per_second"] > 0 for r in rows)
    if len(rows) == 2:
        assert out["same_numbers_on_any_thread_count"] is True
    lines = bench_large.format_large({"kernels": out})
    assert any("M edges / s" in line and "in memory used again" in line for line in lines)


def test_a_section_is_merged_into_the_json_keeping_the_other_keys(tmp_path):
    path = tmp_path / "bench.json"
    path.write_text(json.dumps({"tracing": {"rays": 1}}))
    bench_large.merge_into(path, {"commit": "abc", "x": np.float64(1.5)})
    figures = json.loads(path.read_text())
    assert figures["tracing"] == {"rays": 1} and figures["large_log"]["commit"] == "abc"


def test_the_log_is_made_once_into_the_cache_folder(tmp_path, monkeypatch):
    require_data("stage", "hospital_section.png")
    made = []
    monkeypatch.setattr(bench_large, "SIM", {**bench_large.SIM, "seconds": 2.0})
    path, seconds = bench_large.large_log(tmp_path)
    made.append(seconds)
    again, seconds = bench_large.large_log(tmp_path)
    assert again == path and path.exists() and made[0] > 0 and seconds is None
