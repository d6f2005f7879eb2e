"""bench.bench_srmp: SRMP's figures are all there and consistent (values are timings, not checked)."""

from __future__ import annotations

import math

from slam_ogm.tinygraph import graph_from_rays
from slam_ogm.tools.bench import bench_srmp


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
    memory = out["memory"]
    assert "skipped" in memory or (memory["state_bytes_per_edge"] == 4.0 and memory["graph_bytes_per_edge"] > 0)
