"""Ties of cells no ray can see, settled without changing the energy (`fill_shadows`): behind the first
occupied cell of every ray that reaches them, a first-hit energy cannot tell occupied from free."""

from __future__ import annotations

import numpy as np
from numba import njit

from ..model.factors import first_occupied

SHADOW_REACH_CELLS = 2.0


@njit(cache=True)
def _shadow_tally(ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_past, reach, labels, rays, first,
                  sign, seen_free, shadowed):
    """For each ray f listed: the cells before its first occupied one (seen free) and, for a return, the cells
    after it up to the reading's and within `reach` of it (shadowed), counted with `sign` into seen_free and
    shadowed. sign 1 finds the first occupied cell under labels (into first[f]); sign -1 uses first[f]."""
    for i in range(rays.shape[0]):
        f = rays[i]
        start = ray_ptr[f]
        n = ray_ptr[f + 1] - start
        if sign > 0:
            first[f] = first_occupied(ray_cells, start, n, labels)
        m = first[f]
        for k in range(m):
            seen_free[ray_cells[start + k]] += sign
        if hit[f]:
            near = ray_range[f] - reach
            for k in range(m + 1, n - ray_past[f]):
                if ray_dist[start + k] * dist_scale >= near:
                    shadowed[ray_cells[start + k]] += sign


class ShadowTally:
    """`fill_shadows` kept up to date while rays come and go and labels change (`OnlineMapper`): per cell, how
    many rays see it free and how many returns shadow it; per ray (`first`, (F,) int32, the caller's to keep
    in step with the graph), the first occupied cell it was counted at. A ray is taken out with the labels it
    was counted under, and counted again when cells on it changed label."""

    CELL_COUNTS = ("seen_free", "shadowed")  # its per-cell arrays (what an OnlineMapper shifts and saves)

    def __init__(self, n_cells: int, *, reach_cells: float = SHADOW_REACH_CELLS):
        self.seen_free = np.zeros(n_cells, dtype=np.int32)
        self.shadowed = np.zeros(n_cells, dtype=np.int32)
        self.reach_cells = float(reach_cells)

    def count(self, graph, rays: np.ndarray, labels: np.ndarray, first: np.ndarray, sign: int) -> None:
        """Add (sign 1, under `labels`) or take out (sign -1) what the rays listed in `rays` see."""
        _shadow_tally(graph.ray_ptr, graph.ray_cells, graph.hit, graph.ray_range, graph.ray_dist,
                      float(graph.dist_scale), graph.ray_past, self.reach_cells * graph.grid.resolution,
                      np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1),
                      np.ascontiguousarray(rays, dtype=np.int64), first, int(sign), self.seen_free, self.shadowed)

    def filled(self, labels: np.ndarray) -> np.ndarray:
        """`fill_shadows` of the labels every counted ray was counted under."""
        out = np.array(labels, dtype=np.uint8).reshape(-1)
        out[(self.shadowed > 0) & (self.seen_free == 0)] = 1
        return out


def fill_shadows(graph, labels: np.ndarray, *, reach_cells: float = SHADOW_REACH_CELLS) -> np.ndarray:
    """`labels` with every shadowed cell occupied; the energy is exactly the same.

    A cell is shadowed when each ray that reaches it crosses an occupied cell first, and
    at least one of them is a return that ends within `reach_cells` cells beyond it: no
    ray can tell whether it is free, so a first-hit energy leaves it at a tie (and each
    solver breaks the tie its own way: BP-max mostly occupied, DD and SRMP free). The
    return says the short stretch between the first occupied cell and the measured range
    is the obstacle's, so the tie goes to occupied: thick walls, as a bitmap floor plan has
    them. Farther from a return the tie stays as the solver left it (a beam that crossed
    an occupied cell long before its end, e.g. through a thin wall, says nothing about the
    room behind).

    Setting those other ties free (as DD and SRMP leave them) was tried: floor plans with 5 % range
    noise gained (their obstacles are hollow outlines in the raster, and BP-max fills their insides), but
    held-out prediction lost on aces (0.5594 to 0.5560), through the calibration: its maps judge held-out
    rays that run into those cells, and the refitted mixture's hit weight fell from 0.851 to 0.842
    (scripts/studies/model_choice/README.md).
    """
    tally = ShadowTally(graph.n_cells, reach_cells=reach_cells)
    tally.count(graph, np.arange(graph.n_rays), labels, np.empty(graph.n_rays, dtype=np.int32), 1)
    return tally.filled(labels)
