"""Splicing ray graphs: rays out, rays in, grid grown, per-edge solver state carried along.

Every operation here is a whole-array numpy pass or a numba kernel over the CSR (see
raytrace.RayGraph), O(E) memory traffic and never a Python loop over rays. A ray is known by
its identity (scan slot, beam index), which survives any number of splices, so solver state
(SRMP's reparametrisation, DD's multipliers, BP's messages: one float32 per edge) follows the
ray it belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..grid import GridSpec
from ..raytrace import RayGraph


@dataclass
class RayTable:
    """A `RayGraph` plus who every ray is: slot (the scan it came from) and beam."""

    graph: RayGraph
    slot: np.ndarray  # (F,) int32
    beam: np.ndarray  # (F,) int32

    def identity(self, n_beams: int) -> np.ndarray:
        return self.slot.astype(np.int64) * n_beams + self.beam


def grid_offset(inner: GridSpec, outer: GridSpec) -> tuple[int, int]:
    """(columns, rows) from `outer`'s first cell to `inner`'s, for a grid `outer` that contains
    `inner` cell for cell (the same resolution, origins a whole number of cells apart)."""
    dx = int(round((inner.origin[0] - outer.origin[0]) / inner.resolution))
    dy = int(round((inner.origin[1] - outer.origin[1]) / inner.resolution))
    return dx, dy


@njit(cache=True)
def _shift_cells(cells, old_nx, new_nx, dx, dy, out):
    for e in range(cells.shape[0]):
        iy = cells[e] // old_nx
        out[e] = (iy + dy) * new_nx + (cells[e] - iy * old_nx + dx)


def shift_cells(cells: np.ndarray, old: GridSpec, new: GridSpec) -> np.ndarray:
    """Flat cell indices of `old` re-expressed in `new`, a grid that contains it cell for cell."""
    dx, dy = grid_offset(old, new)
    out = np.empty(cells.shape[0], dtype=np.int32)
    _shift_cells(np.ascontiguousarray(cells, dtype=np.int32), old.nx, new.nx, dx, dy, out)
    return out


def shift_cell_values(values: np.ndarray, old: GridSpec, new: GridSpec) -> np.ndarray:
    """A per-cell array of `old` placed in `new` (new cells get 0)."""
    dx, dy = grid_offset(old, new)
    out = np.zeros(new.shape, dtype=values.dtype)
    out[dy:dy + old.ny, dx:dx + old.nx] = np.asarray(values).reshape(old.shape)
    return out.reshape(-1)


@njit(cache=True)
def _gather_rays(ptr_a, vals_a, ptr_b, vals_b, from_b, src_ray, out_ptr, out):
    """out's ray f = ray src_ray[f] of graph b (from_b[f]) or of graph a, edge values copied in order.

    Ray by ray, so no (E,) index array is built: a splice moves each edge value once."""
    for f in range(out_ptr.shape[0] - 1):
        o = out_ptr[f]
        n = out_ptr[f + 1] - o
        j = src_ray[f]
        if from_b[f]:
            s = ptr_b[j]
            for i in range(n):
                out[o + i] = vals_b[s + i]
        else:
            s = ptr_a[j]
            for i in range(n):
                out[o + i] = vals_a[s + i]


@njit(cache=True)
def _transfer_along_rays(old_ptr, old_dist, old_values, new_ptr, new_dist, match, out):
    """out[e] = old_values of the old edge at the nearest distance from the sensor, ray by ray.

    match[f] is the old ray of new ray f (-1: none, out is left alone). A re-traced ray keeps
    its range, so distances line its edges up with the old ones: free space stays free space
    and the hit stays the hit, only the cells under them change.
    """
    for f in range(new_ptr.shape[0] - 1):
        j = match[f]
        if j < 0:
            continue
        p = old_ptr[j]
        last = old_ptr[j + 1] - 1
        for e in range(new_ptr[f], new_ptr[f + 1]):
            d = np.int64(new_dist[e])
            while p < last and abs(np.int64(old_dist[p + 1]) - d) <= abs(np.int64(old_dist[p]) - d):
                p += 1
            out[e] = old_values[p]


def match_rays(old_ids: np.ndarray, new_ids: np.ndarray) -> np.ndarray:
    """(F_new,) index of each new ray's namesake among the old rays, -1 where there is none."""
    if old_ids.size == 0:
        return np.full(new_ids.shape[0], -1, dtype=np.int64)
    order = np.argsort(old_ids, kind="stable")
    pos = np.minimum(np.searchsorted(old_ids[order], new_ids), old_ids.size - 1)
    found = old_ids[order[pos]] == new_ids
    return np.where(found, order[pos], -1).astype(np.int64)


def transfer_edge_values(old: RayTable, old_values: np.ndarray, new: RayTable, match: np.ndarray) -> np.ndarray:
    """(E_new,) float32 edge values for `new`'s rays from their namesakes in `old` (0 where none)."""
    out = np.zeros(new.graph.n_edges, dtype=np.float32)
    _transfer_along_rays(old.graph.ray_ptr, old.graph.ray_dist, np.asarray(old_values, dtype=np.float32),
                         new.graph.ray_ptr, new.graph.ray_dist, match, out)
    return out


def splice(kept: RayTable, keep_ray: np.ndarray, fresh: RayTable, slot_rank: np.ndarray, n_beams: int,
           kept_edges: dict[str, np.ndarray], fresh_edges: dict[str, np.ndarray]) -> tuple[RayTable, dict]:
    """The rays of `kept` selected by `keep_ray`, and all of `fresh`, in one graph ordered by
    (slot_rank[slot], beam), so that the result does not depend on the history of splices.

    Both graphs must be on the same grid with the same dist_scale. kept_edges / fresh_edges:
    per-edge arrays (solver state) of each, laid out alongside. Returns the table and them.
    """
    grid, scale = fresh.graph.grid, fresh.graph.dist_scale
    g0, g1 = kept.graph, fresh.graph
    keep_idx = np.flatnonzero(keep_ray)
    n_keep = keep_idx.shape[0]
    slot = np.concatenate([kept.slot[keep_idx], fresh.slot])
    beam = np.concatenate([kept.beam[keep_idx], fresh.beam])
    order = np.argsort(slot_rank[slot].astype(np.int64) * n_beams + beam, kind="stable")
    from_fresh = order >= n_keep
    src_ray = order.copy()  # each output ray's index in the graph it comes from
    src_ray[~from_fresh] = keep_idx[order[~from_fresh]]
    src_ray[from_fresh] -= n_keep
    lengths = np.empty(order.shape[0], dtype=np.int64)
    lengths[~from_fresh] = np.diff(g0.ray_ptr)[src_ray[~from_fresh]]
    lengths[from_fresh] = np.diff(g1.ray_ptr)[src_ray[from_fresh]]
    ray_ptr = np.zeros(order.shape[0] + 1, dtype=np.int64)
    np.cumsum(lengths, out=ray_ptr[1:])

    def pick(a_old, a_new):
        a_new = np.ascontiguousarray(a_new)
        out = np.empty(int(ray_ptr[-1]), dtype=a_new.dtype)
        _gather_rays(g0.ray_ptr, np.ascontiguousarray(a_old, dtype=a_new.dtype), g1.ray_ptr, a_new, from_fresh,
                     src_ray, ray_ptr, out)
        return out

    def pick_ray(a_old, a_new):
        return np.concatenate([a_old[keep_idx], a_new])[order]

    out = RayGraph(grid=grid, ray_ptr=ray_ptr, ray_cells=pick(g0.ray_cells, g1.ray_cells),
                   ray_dist=pick(g0.ray_dist, g1.ray_dist), ray_chord=pick(g0.ray_chord, g1.ray_chord),
                   dist_scale=scale, overshoot=g1.overshoot,
                   hit=pick_ray(g0.hit, g1.hit), ray_range=pick_ray(g0.ray_range, g1.ray_range),
                   ray_past=pick_ray(g0.ray_past, g1.ray_past),
                   scan_ptr=_scan_ptr(slot_rank[slot[order]], slot_rank.shape[0]),
                   max_range=float(np.fmax(g0.max_range, g1.max_range)))  # either may be empty (NaN)
    table = RayTable(out, slot[order].astype(np.int32), beam[order].astype(np.int32))
    edges = {k: pick(kept_edges[k], fresh_edges[k]) for k in fresh_edges}
    return table, edges


def _scan_ptr(ranks: np.ndarray, n_scans: int) -> np.ndarray:
    ptr = np.zeros(n_scans + 1, dtype=np.int64)
    np.cumsum(np.bincount(ranks, minlength=n_scans), out=ptr[1:])
    return ptr
