"""bench.bench_srmp: SRMP's figures are all there and consistent; the warm first iteration is the median of
the calls it times (on a clock the test drives), the memory figures hold what SRMP keeps."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from slam_ogm.app.bench import srmp as srmp_bench
from slam_ogm.app.bench.srmp import bench_srmp
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import Stop, solve


def small_graph():
    rays = [[i, i + 1, i + 2, i + 3] for i in range(0, 60, 2)]
    return graph_from_rays(rays, 64, hit=[i % 3 != 0 for i in range(len(rays))])  # 120 edges, 64 cells


def state_arrays(state) -> list:
    """The arrays a solver's state holds (a dataclass or a dict)."""
    values = ([getattr(state, f.name) for f in dataclasses.fields(state)] if dataclasses.is_dataclass(state)
              else list(state.values()))
    return [v for v in values if isinstance(v, np.ndarray)]


def can_reset_peak_memory() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return False
    return True


def test_bench_srmp_reports_every_figure():
    graph = small_graph()
    out = bench_srmp(graph, repeats=1, iters=3, cold=False)
    assert out["edges"] == graph.n_edges
    first = out["first_iteration_warm"]  # a whole call timed: neither clock can read 0
    assert first["cpu_seconds"] > 0 and first["wall_seconds"] > 0
    one = out["1_thread"]
    assert one["sweep_cpu_seconds"] > 0 and math.isfinite(one["iteration_over_sweep_cpu"])
    assert one["bound"] <= one["energy"]
    if "2_threads" in out:
        assert out["same_result_1_and_2_threads"] is True
    run = out["run"]  # a longer run: its mean iteration, decodings included
    assert run["iterations"] == 24 and 1 <= run["decoded"] <= 24 and run["iteration_cpu_seconds"] > 0
    memory = out["memory"]
    if not can_reset_peak_memory():  # the probe needs the peak reset (Linux); without it, it says why
        assert isinstance(memory["skipped"], str)
        return
    assert "skipped" not in memory
    # what SRMP keeps per edge, read off a run's state: its edge-sized arrays (the graph has fewer cells)
    state = solve("srmp", graph, SensorModel(), stop=Stop(max_iters=2, converge_tol=0.0)).state
    kept = sum(a.itemsize for a in state_arrays(state) if a.shape[:1] == (graph.n_edges,))
    assert kept > 0 and memory["state_bytes_per_edge"] == kept
    # the graph's own arrays: cells int32, distance uint16 and chord uint8 per edge at least
    assert memory["graph_bytes_per_edge"] >= 4 + 2 + 1
    assert memory["solver_peak_bytes"] >= 0 and memory["process_peak_bytes"] >= memory["solver_peak_bytes"]
    assert memory["solver_peak_bytes_per_edge"] == pytest.approx(memory["solver_peak_bytes"] / graph.n_edges)


class SteppedClock:
    """A process_time and perf_counter that move only when the test moves them."""

    def __init__(self):
        self.cpu = self.wall = 0.0

    def process_time(self):
        return self.cpu

    def perf_counter(self):
        return self.wall

    def __getattr__(self, name):  # anything else the bench asks of `time`
        return getattr(time, name)


def test_the_warm_first_iteration_is_the_median_of_the_timed_calls(monkeypatch):
    """The first one-iteration call touches the kernels' data and is not counted; each of the next `repeats`
    costs what the clock moves during it, and the figure is their median (of CPU, and of wall apart)."""
    clock = SteppedClock()
    cpu_steps = iter([100.0, 3.0, 1.0, 2.0, 10.0, 5.0])   # median of the last five: 3
    wall_steps = iter([200.0, 7.0, 4.0, 6.0, 1.0, 8.0])   # median of the last five: 6
    real_solve = srmp_bench.solve

    def timed_solve(*args, stop=None, **kw):
        result = real_solve(*args, stop=stop, **kw)
        if stop is not None and stop.max_iters == 1:  # the first-iteration calls, in order
            clock.cpu += next(cpu_steps)
            clock.wall += next(wall_steps)
        return result

    monkeypatch.setattr(srmp_bench, "time", clock)
    monkeypatch.setattr(srmp_bench, "solve", timed_solve)
    first = bench_srmp(small_graph(), repeats=5, iters=2, cold=False)["first_iteration_warm"]
    assert first["cpu_seconds"] == 3.0 and first["wall_seconds"] == 6.0


def test_the_large_bench_table_shows_srmps_figures():
    from slam_ogm.app.bench.large import format_large

    rays = [[i, i + 1, i + 2] for i in range(0, 40, 2)]
    out = bench_srmp(graph_from_rays(rays, 48, hit=[True] * len(rays)), repeats=1, iters=3, cold=False)
    lines = format_large({"srmp_cave": out})
    assert any("first iteration CPU s warm / cold" in line for line in lines)
    assert any("iteration over sweep" in line for line in lines)
    assert any("a run of 24 iterations" in line for line in lines)
