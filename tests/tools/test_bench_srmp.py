"""bench.bench_srmp: SRMP's figures are all there and consistent (values are timings, not checked)."""

from __future__ import annotations

import math

from slam_ogm.app.bench.core import bench_srmp
from slam_ogm.graph.tinygraph import graph_from_rays


def test_bench_srmp_reports_every_figure():
    rays = [[i, i + 1, i + 2, i + 3] for i in range(0, 60, 2)]
    graph = graph_from_rays(rays, 64, hit=[i % 3 != 0 for i in range(len(rays))])
    out = bench_srmp(graph, repeats=1, iters=3, cold=False)
    assert out["edges"] == graph.n_edges
    assert out["first_iteration_warm"]["cpu_seconds"] >= 0
    one = out["1_thread"]
    assert one["sweep_cpu_seconds"] > 0 and math.isfinite(one["iteration_over_sweep_cpu"])
    assert one["bound"] <= one["energy"]
    if "2_threads" in out:
        assert out["same_result_1_and_2_threads"] is True
    run = out["run"]  # a longer run: its mean iteration, decodings included
    assert run["iterations"] == 24 and 1 <= run["decoded"] <= 24 and run["iteration_cpu_seconds"] > 0
    memory = out["memory"]
    assert "skipped" in memory or (memory["state_bytes_per_edge"] == 4.0 and memory["graph_bytes_per_edge"] > 0)


def test_the_large_bench_table_shows_srmps_figures():
    from slam_ogm.app.bench.large import format_large

    rays = [[i, i + 1, i + 2] for i in range(0, 40, 2)]
    out = bench_srmp(graph_from_rays(rays, 48, hit=[True] * len(rays)), repeats=1, iters=3, cold=False)
    lines = format_large({"srmp_cave": out})
    assert any("first iteration CPU s warm / cold" in line for line in lines)
    assert any("iteration over sweep" in line for line in lines)
    assert any("a run of 24 iterations" in line for line in lines)
