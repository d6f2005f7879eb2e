"""Hand-made factor graphs: rays given as explicit cell lists (tests, oracles, examples)."""

from __future__ import annotations

import numpy as np

from ..core.grid import GridSpec
from .raygraph import RayGraph


def graph_from_rays(rays: list[list[int]], n_cells: int, *, hit: list[bool] | None = None,
                    ranges: list[float] | None = None, dists: list[list[float]] | None = None,
                    max_range: float = float("nan")) -> RayGraph:
    """A RayGraph over cells 0..n_cells-1 (a 1 x n_cells grid) whose ray f crosses `rays[f]` in order.

    Distances default to the cell's position along the ray (0.5, 1.5, ...) and ranges
    to the last cell's distance, so GSM factors are meaningful too. `max_range` is the sensor's
    no-return range, which the beam model needs (NaN: unknown).
    """
    f = len(rays)
    hit = [True] * f if hit is None else hit
    if dists is None:
        dists = [[k + 0.5 for k in range(len(r))] for r in rays]
    if ranges is None:
        ranges = [d[-1] for d in dists]
    ray_ptr = np.zeros(f + 1, dtype=np.int64)
    ray_ptr[1:] = np.cumsum([len(r) for r in rays])
    longest = max(max(d) for d in dists)
    scale = longest / 65534
    return RayGraph(grid=GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(1, n_cells)), ray_ptr=ray_ptr,
                    ray_cells=np.concatenate([np.asarray(r, dtype=np.int32) for r in rays]),
                    ray_dist=np.round(np.concatenate([np.asarray(d) for d in dists]) / scale).astype(np.uint16),
                    dist_scale=scale, hit=np.asarray(hit, dtype=np.bool_),
                    ray_range=np.asarray(ranges, dtype=np.float32), scan_ptr=np.array([0, f], dtype=np.int64),
                    max_range=float(max_range))
