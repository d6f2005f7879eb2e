"""bench's bandwidth probe and the kernels' shares of it (app/bench/bandwidth.py, core.add_bandwidth_shares)."""

from __future__ import annotations

import numba
import pytest

from slam_ogm.app.bench.bandwidth import read_bandwidth, share_of_bandwidth
from slam_ogm.app.bench.core import add_bandwidth_shares, format_bench


def test_the_probe_reads_its_whole_buffer_at_a_plausible_rate():
    bw = read_bandwidth(1 << 24, repeats=2)
    assert bw["probe_bytes"] == 1 << 24
    assert 1e8 < bw["bytes_per_second"] < 1e12  # 0.1 GB/s to 1 TB/s: a rate, not a constant


def test_shares_are_edges_times_a_word_over_the_bandwidth():
    assert share_of_bandwidth(400e6, 12.8e9) == pytest.approx(0.25)
    threads = numba.get_num_threads()
    figures = {"bandwidth": {"bytes_per_second": 8e9, "probe_bytes": 1 << 30, "load": "0"},
               "tracing": {"ray_cells_per_second_ism": 500e6 * threads, "rays_per_second_trace": 1e6,
                           "ray_cells_per_second_trace": 1e8, "ray_cells_per_second_trace_plus_ism": 1e8,
                           "bytes_per_edge": 10.0},
               "threads": {"threads": 2, "load_before": "0",  # bench_threads' own keys beside its rows
                           "1_thread": {"dd_edges_per_second": 100e6, "bp-max_edges_per_second": 200e6,
                                        "ray_cells_per_second_trace": 1e8},
                           "2_threads": {"dd_edges_per_second": 100e6, "bp-max_edges_per_second": 200e6,
                                         "ray_cells_per_second_trace": 1e8}},
               "solvers": {"bp-max": {"edges_per_second_per_iteration": 300e6, "energy": 1.0, "bound": 0.0,
                                      "peak_rss_mb": 1.0}}}
    add_bandwidth_shares(figures)
    assert figures["tracing"]["ism_share_of_bandwidth"] == pytest.approx(0.5)  # 500 M per core x 8 B / 8 GB/s
    assert figures["threads"]["1_thread"]["bp-max_share_of_bandwidth"] == pytest.approx(0.2)
    assert figures["threads"]["2_threads"]["bp-max_share_of_bandwidth"] == pytest.approx(0.1)  # per core
    assert figures["solvers"]["bp-max"]["share_of_bandwidth"] == pytest.approx(0.3)
    table = format_bench(figures)
    assert "streaming read bandwidth" in table and "0.30 of one word an edge" in table
