"""Splicing ray graphs: rays out, rays in, grid grown, per-edge solver state carried along.

A ray is known by its identity (scan slot, beam index), which survives any number of splices,
so solver state (SRMP's reparametrisation, DD's multipliers, BP's messages: one float32 per
edge) follows the ray it belongs to. A splice costs what changed: the rays before its first
change stay where they lie in buffers with room to grow, the kept rays after it move as runs
(slice copies), and what the graph knows of itself (ray hashes, its transpose through an
EdgeMap) is carried, not recomputed. Per-ray work is whole-array numpy; no Python loop over
rays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..core.grid import GridSpec
from .edgemap import EdgeMap
from .parallel import ray_blocks
from .raygraph import RayGraph


@dataclass
class RayTable:
    """A `RayGraph` plus who every ray is: slot (the scan it came from) and beam."""

    graph: RayGraph
    slot: np.ndarray  # (F,) int32
    beam: np.ndarray  # (F,) int32
    buffers: dict = field(default_factory=dict)  # name -> the buffer (with room) an edge array is the start of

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


def shift_cells(cells: np.ndarray, old: GridSpec, new: GridSpec, out: np.ndarray | None = None) -> np.ndarray:
    """Flat cell indices of `old` re-expressed in `new`, a grid that contains it cell for cell (into `out`,
    which may be `cells` itself)."""
    dx, dy = grid_offset(old, new)
    out = np.empty(cells.shape[0], dtype=np.int32) if out is None else out
    _shift_cells(np.ascontiguousarray(cells, dtype=np.int32), old.nx, new.nx, dx, dy, out)
    return out


def shift_cell_values(values: np.ndarray, old: GridSpec, new: GridSpec) -> np.ndarray:
    """A per-cell array of `old` placed in `new` (new cells get 0)."""
    dx, dy = grid_offset(old, new)
    out = np.zeros(new.shape, dtype=values.dtype)
    out[dy:dy + old.ny, dx:dx + old.nx] = np.asarray(values).reshape(old.shape)
    return out.reshape(-1)


def _move_runs(src: np.ndarray, dst: np.ndarray, run_src: np.ndarray, run_dst: np.ndarray,
               run_len: np.ndarray) -> None:
    """dst[run_dst[i]:+run_len[i]] = src[run_src[i]:+run_len[i]] for every run; src may be dst itself.
    Then those moving left go in ascending order and those moving right in descending order: runs in
    order with disjoint sources and targets (a splice's kept rays) so never overwrite a source not yet
    moved. A slice copy per run (numpy's memmove: a few runs of many edges each, in most splices)."""
    left = run_dst <= run_src
    for i in np.concatenate([np.flatnonzero(left), np.flatnonzero(~left)[::-1]]):
        s, d, n = run_src[i], run_dst[i], run_len[i]
        dst[d:d + n] = src[s:s + n]


@njit(cache=True, parallel=True)
def _transfer_along_rays(old_ptr, old_dist, old_values, new_ptr, new_dist, match, blocks, out):
    """out[e] = old_values of the old edge at the nearest distance from the sensor, ray by ray
    (the new rays in `blocks` on every core: each writes its own edges).

    match[f] is the old ray of new ray f (-1: none, its values are 0). A re-traced ray keeps
    its range, so distances line its edges up with the old ones: free space stays free space
    and the hit stays the hit, only the cells under them change.
    """
    for b in prange(blocks.shape[0] - 1):
        for f in range(blocks[b], blocks[b + 1]):
            j = match[f]
            if j < 0:
                out[new_ptr[f]:new_ptr[f + 1]] = 0.0
                continue
            if new_ptr[f + 1] == new_ptr[f]:
                continue
            p = old_ptr[j]
            last = old_ptr[j + 1] - 1
            # the old edge at p and its successor's distance held, not read again for every new edge (0.89 of the
            # time on 13 M edges of the cave)
            here = np.int64(old_dist[p])
            after = np.int64(old_dist[p + 1]) if p < last else here
            value = old_values[p]
            for e in range(new_ptr[f], new_ptr[f + 1]):
                d = np.int64(new_dist[e])
                while p < last and abs(after - d) <= abs(here - d):
                    p += 1
                    here, value = after, old_values[p]
                    if p < last:
                        after = np.int64(old_dist[p + 1])
                out[e] = value


def match_rays(old_ids: np.ndarray, new_ids: np.ndarray) -> np.ndarray:
    """(F_new,) index of each new ray's namesake among the old rays, -1 where there is none."""
    if old_ids.size == 0:
        return np.full(new_ids.shape[0], -1, dtype=np.int64)
    order = np.argsort(old_ids, kind="stable")
    pos = np.minimum(np.searchsorted(old_ids[order], new_ids), old_ids.size - 1)
    found = old_ids[order[pos]] == new_ids
    return np.where(found, order[pos], -1).astype(np.int64)


def transfer_edge_values(old: RayTable, old_values: np.ndarray, new: RayTable, match: np.ndarray,
                         out: np.ndarray | None = None) -> np.ndarray:
    """(E_new,) float32 edge values for `new`'s rays from their namesakes in `old` (0 where none), into
    `out` if given. Graphs on two distance scales (a usable range or an overshoot decided anew) are matched
    in `new`'s units."""
    out = np.empty(new.graph.n_edges, dtype=np.float32) if out is None else out
    old_dist = old.graph.ray_dist
    if old.graph.dist_scale != new.graph.dist_scale:
        ratio = old.graph.dist_scale / new.graph.dist_scale
        old_dist = np.minimum(np.rint(old_dist * ratio), np.iinfo(old_dist.dtype).max).astype(old_dist.dtype)
    _transfer_along_rays(old.graph.ray_ptr, old_dist, np.asarray(old_values, dtype=np.float32),
                         new.graph.ray_ptr, new.graph.ray_dist, match, ray_blocks(new.graph.ray_ptr, rays=match >= 0),
                         out)
    return out


ROOM = 1.5  # a new edge buffer holds this many times the edges it must, so that appends rarely reallocate


def splice(kept: RayTable, keep_ray: np.ndarray, fresh: RayTable, slot_rank: np.ndarray, n_beams: int,
           kept_edges: dict[str, np.ndarray], fresh_edges: dict[str, np.ndarray],
           kept_rays: dict[str, np.ndarray] | None = None,
           fresh_rays: dict[str, np.ndarray] | None = None) -> tuple[RayTable, dict, dict]:
    """The rays of `kept` selected by `keep_ray`, and all of `fresh`, in one graph ordered by
    (slot_rank[slot], beam), so that the result does not depend on the history of splices.

    Both graphs must be on the same grid with the same dist_scale. kept_edges / fresh_edges:
    per-edge arrays (solver state) of each, laid out alongside; kept_rays / fresh_rays: per-ray ones.
    Returns the table, the edge arrays and the ray arrays.

    Work follows what changed: the rays of `kept` before the first one removed or passed by a fresh
    ray stay where they are. Their edges are neither moved nor read: every edge array of the result
    is a view of a buffer with room to grow (kept.buffers, reused when it is big enough), and only the
    edges after them are written, the kept ones moved where they lie. So `kept`'s own arrays may be
    overwritten: the splice consumes it.
    """
    g0, g1 = kept.graph, fresh.graph
    kept_hash = g0.ray_hashes()  # before the moves below rewrite g0's cells (a grown grid left them unhashed)
    plan = _SplicePlan.of(kept, keep_ray, fresh, slot_rank, n_beams)
    pick, pick_ray = plan.pick, plan.pick_ray
    slot = pick_ray(kept.slot, fresh.slot).astype(np.int32)
    ranks = slot_rank[slot]
    out = RayGraph(grid=g1.grid, ray_ptr=plan.ray_ptr, ray_cells=pick("ray_cells", g0.ray_cells, g1.ray_cells),
                   ray_dist=pick("ray_dist", g0.ray_dist, g1.ray_dist),
                   ray_chord=pick("ray_chord", g0.ray_chord, g1.ray_chord),
                   dist_scale=g1.dist_scale, overshoot=g1.overshoot,
                   hit=pick_ray(g0.hit, g1.hit), ray_range=pick_ray(g0.ray_range, g1.ray_range),
                   ray_past=pick_ray(g0.ray_past, g1.ray_past), scan_ptr=_scan_ptr(ranks, slot_rank.shape[0]),
                   max_range=float(np.fmax(g0.max_range, g1.max_range)))  # either may be empty (NaN)
    edges = {k: pick(f"state:{k}", kept_edges[k], fresh_edges[k]) for k in fresh_edges}
    rays = {k: pick_ray(kept_rays[k], v) for k, v in (fresh_rays or {}).items()}
    out._ray_hash = pick_ray(kept_hash, g1.ray_hashes())  # the kept rays' carried, the fresh ones' computed
    # the ray energies (model.tables.graph_args' tables) where both graphs hold them under one model: a ray's do
    # not depend on where it lies
    tables0, tables1 = g0.__dict__.get("_energy_tables", {}), g1.__dict__.get("_energy_tables", {})
    for key in tables0.keys() & tables1.keys():
        out.__dict__["_energy_tables"] = {key: (pick("table", tables0[key][0], tables1[key][0]),
                                                pick_ray(tables0[key][1], tables1[key][1]))}
    moved = EdgeMap.of_runs(np.append(0, plan.run_src), np.append(0, plan.run_dst), np.append(plan.e_p, plan.run_len))
    out._transpose_carried = g0.transpose_carried_through(moved)
    out._workspace = g0._workspace
    table = RayTable(out, slot, pick_ray(kept.beam, fresh.beam).astype(np.int32), buffers=plan.buffers)
    return table, edges, rays


@dataclass
class _SplicePlan:
    """Where every ray and edge of a splice comes from: the first p rays of `kept` stay (e_p edges), the rest
    are the merged order of kept rays from p on and fresh rays, moved as runs (src, dst, length)."""

    kept: RayTable
    p: int
    e_p: int
    n_merged: int
    ray_ptr: np.ndarray
    kept_runs: tuple    # rays of kept from p on: (dst, src, length), from _ray_runs
    fresh_runs: tuple   # rays of fresh
    run_src: np.ndarray   # kept's edge runs after e_p
    run_dst: np.ndarray
    run_len: np.ndarray
    fresh_run_src: np.ndarray
    fresh_run_dst: np.ndarray
    fresh_run_len: np.ndarray
    buffers: dict = field(default_factory=dict)

    @classmethod
    def of(cls, kept: RayTable, keep_ray: np.ndarray, fresh: RayTable, slot_rank: np.ndarray,
           n_beams: int) -> "_SplicePlan":
        g0, g1 = kept.graph, fresh.graph
        kept_key = slot_rank[kept.slot].astype(np.int64) * n_beams + kept.beam
        fresh_key = slot_rank[fresh.slot].astype(np.int64) * n_beams + fresh.beam
        p = _unchanged_prefix(kept_key, keep_ray, fresh_key)
        e_p = int(g0.ray_ptr[p])
        # the rest, merged: kept rays from p on that stay, and every fresh ray
        tail = p + np.flatnonzero(keep_ray[p:])
        n_tail = tail.shape[0]
        order = np.argsort(np.concatenate([kept_key[tail], fresh_key]), kind="stable")
        from_fresh = order >= n_tail
        src_ray = order.copy()  # each merged ray's index among kept's rays from p on, or among fresh's
        src_ray[~from_fresh] = tail[order[~from_fresh]] - p
        src_ray[from_fresh] -= n_tail
        lengths = np.empty(order.shape[0], dtype=np.int64)
        lengths[~from_fresh] = np.diff(g0.ray_ptr)[p + src_ray[~from_fresh]]
        lengths[from_fresh] = np.diff(g1.ray_ptr)[src_ray[from_fresh]]
        ray_ptr = np.empty(p + order.shape[0] + 1, dtype=np.int64)
        ray_ptr[:p + 1] = g0.ray_ptr[:p + 1]
        np.cumsum(lengths, out=ray_ptr[p + 1:])
        ray_ptr[p + 1:] += e_p
        # the kept rays after p as runs of rays that stay together (moved as one), and the fresh ones as runs
        # too: those of consecutive scans lie together in both graphs (a scan is re-traced whole), so a few
        # slice copies place them, not a copy per ray
        at, fresh_at = np.flatnonzero(~from_fresh), np.flatnonzero(from_fresh)
        kept_runs = _ray_runs(at, src_ray[at])  # in rays from p on
        fresh_runs = _ray_runs(fresh_at, src_ray[fresh_at])
        return cls(kept, p, e_p, order.shape[0], ray_ptr, kept_runs, fresh_runs,
                   *_edge_runs(kept_runs, g0.ray_ptr[p:], ray_ptr[p:]),
                   *_edge_runs(fresh_runs, g1.ray_ptr, ray_ptr[p:]))

    def pick(self, name: str, a_old: np.ndarray, a_new: np.ndarray) -> np.ndarray:
        """The spliced per-edge array `name` from kept's (a_old, moved in place in its buffer) and fresh's."""
        n_edges = int(self.ray_ptr[-1])
        a_new = np.ascontiguousarray(a_new)
        a_old = np.ascontiguousarray(a_old, dtype=a_new.dtype)
        buf = _room(self.kept.buffers.get(name), a_old, self.e_p, n_edges)
        _move_runs(buf if np.may_share_memory(buf, a_old) else a_old, buf, self.run_src, self.run_dst, self.run_len)
        # after the moves: they may free its room
        _move_runs(a_new, buf, self.fresh_run_src, self.fresh_run_dst, self.fresh_run_len)
        self.buffers[name] = buf
        return buf[:n_edges]

    def pick_ray(self, a_old: np.ndarray, a_new: np.ndarray) -> np.ndarray:
        """The spliced per-ray array from kept's and fresh's."""
        p = self.p
        out = np.empty(p + self.n_merged, dtype=np.result_type(a_old, a_new))
        out[:p] = a_old[:p]
        _move_runs(a_old[p:], out[p:], self.kept_runs[1], self.kept_runs[0], self.kept_runs[2])
        _move_runs(a_new, out[p:], self.fresh_runs[1], self.fresh_runs[0], self.fresh_runs[2])
        return out


def _ray_runs(dst_rays: np.ndarray, src_rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first ray in the result, first ray in the source, rays) of the runs that move rays src_rays[i] to
    dst_rays[i]: a run is rays consecutive on both sides."""
    if dst_rays.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    cut = np.flatnonzero((np.diff(dst_rays) != 1) | (np.diff(src_rays) != 1)) + 1
    first, end = np.concatenate([[0], cut]), np.concatenate([cut, [dst_rays.shape[0]]])
    return dst_rays[first], src_rays[first], end - first


def _edge_runs(runs, src_ptr: np.ndarray, dst_ptr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start in the source, start in the result, length) of the edges of ray runs (`_ray_runs`)."""
    dst, src, n = runs
    run_src = src_ptr[src]
    return run_src, dst_ptr[dst], src_ptr[src + n] - run_src


def _unchanged_prefix(kept_key: np.ndarray, keep_ray: np.ndarray, fresh_key: np.ndarray) -> int:
    """How many of kept's first rays are in order, kept, and before every fresh ray (they stay in place)."""
    p = kept_key.shape[0]
    if p == 0:
        return 0
    unordered = np.flatnonzero(np.diff(kept_key) <= 0)
    if unordered.size:
        p = int(unordered[0]) + 1
    removed = np.flatnonzero(~keep_ray[:p])
    if removed.size:
        p = int(removed[0])
    rest = np.concatenate([kept_key[p:], fresh_key])  # every ray after the prefix must sort after it
    return int(np.searchsorted(kept_key[:p], rest.min())) if rest.size else p


def _room(buf: np.ndarray | None, a_old: np.ndarray, e_p: int, n_edges: int) -> np.ndarray:
    """A buffer of at least n_edges whose first e_p values are a_old's: `buf` itself when a_old is its
    start and it is big enough, else a new one with room to grow (ROOM) and a_old[:e_p] copied in."""
    if (buf is not None and buf.shape[0] >= n_edges and a_old.base is buf
            and a_old.__array_interface__["data"][0] == buf.__array_interface__["data"][0]):
        return buf
    out = np.empty(max(16, int(ROOM * n_edges)), dtype=a_old.dtype)
    out[:e_p] = a_old[:e_p]
    return out


def _scan_ptr(ranks: np.ndarray, n_scans: int) -> np.ndarray:
    ptr = np.zeros(n_scans + 1, dtype=np.int64)
    np.cumsum(np.bincount(ranks, minlength=n_scans), out=ptr[1:])
    return ptr
