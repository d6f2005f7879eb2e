"""The bench's tracing section: ray tracing against the ISM pass and against OctoMap's insertion of the same scans (pyoctomap, when installed)."""

from __future__ import annotations

import statistics

import numpy as np

from ...graph.tracing import trace_rays
from ...solvers.ism import ism_logodds
from .common import median_time


def bench_tracing(scans, grid, repeats: int) -> dict:
    graph = trace_rays(scans, grid)  # compile + first touch
    t_trace = median_time(lambda: trace_rays(scans, grid), repeats)
    ism_logodds(graph)  # compile
    t_ism = median_time(lambda: ism_logodds(graph), repeats)
    t_transpose = median_time(lambda: (setattr(graph, "_transpose", None), graph.transpose()), repeats)
    e = graph.n_edges
    return {
        "rays": graph.n_rays, "edges": e, "grid": [grid.nx, grid.ny], "resolution": grid.resolution,
        "trace_seconds": t_trace, "ism_seconds": t_ism, "transpose_seconds": t_transpose,
        "rays_per_second_trace": graph.n_rays / t_trace,
        "ray_cells_per_second_trace": e / t_trace,
        "ray_cells_per_second_ism": e / t_ism,
        "ray_cells_per_second_trace_plus_ism": e / (t_trace + t_ism),
        "rays_per_second_trace_plus_ism": graph.n_rays / (t_trace + t_ism),
        "bytes_per_edge": graph.bytes_per_edge(),
        "bytes_per_edge_edge_arrays": (graph.ray_cells.itemsize + graph.ray_dist.itemsize
                                       + graph.cell_edges.itemsize),
    }, graph


def bench_octomap(scans, resolution: float, repeats: int, max_scans: int | None = None) -> dict:
    """OctoMap's rays/s for the same scans: insertPointCloud per scan, end points in z = 0."""
    try:
        import pyoctomap
    except ImportError:
        return {"skipped": "pyoctomap is not installed (pip install -e '.[bench]')"}
    n = scans.n_scans if max_scans is None else min(max_scans, scans.n_scans)
    hit = scans.hit
    clouds = []
    for t in range(n):
        r = scans.ranges[t, hit[t]].astype(np.float64)
        a = scans.poses[t, 2] + scans.angles[hit[t]]
        pts = np.column_stack([scans.poses[t, 0] + r * np.cos(a), scans.poses[t, 1] + r * np.sin(a),
                               np.zeros_like(r)])
        clouds.append((pts, np.array([scans.poses[t, 0], scans.poses[t, 1], 0.0])))
    n_rays = sum(len(c[0]) for c in clouds)

    def run():
        tree = pyoctomap.OcTree(resolution)
        for pts, origin in clouds:
            tree.insertPointCloud(pts, origin, max_range=scans.max_range)

    run_times = [median_time(run, 1) for _ in range(max(1, repeats))]
    t = statistics.median(run_times)
    return {"scans": n, "rays": n_rays, "seconds": t, "rays_per_second": n_rays / t}
