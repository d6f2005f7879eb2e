"""Ray tracing: every valid beam becomes one factor over the cells it crosses (the `RayGraph` of raygraph.py).

Traversal is Amanatides & Woo's exact grid walk ("A fast voxel traversal algorithm",
Eurographics 1987). The number of cells a segment crosses is known in closed form
(|dix| + |diy| + 1), so the CSR is sized in O(1) per ray and filled in a second pass.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

from ..core.errors import UserError
from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..core.workspace import Workspace, empty, zeros
from .parallel import ray_blocks
from .raygraph import CHORD_UNITS, DIST_UNITS, RayGraph, chord_scale_for

# Keep clipped end points strictly inside the grid so floor() never lands on the far edge.
_EDGE_EPS = 1e-9


@njit(cache=True, inline="always")
def _clip_segment(u0, v0, u1, v1, nx, ny):
    """Liang–Barsky clip of (u0,v0)-(u1,v1) to [0,nx]x[0,ny] in cell units.

    Returns (ok, t_in, t_out) as fractions of the segment.
    """
    t_in = 0.0
    t_out = 1.0
    du = u1 - u0
    dv = v1 - v0
    for k in range(4):
        if k == 0:
            p, q = -du, u0
        elif k == 1:
            p, q = du, nx - u0
        elif k == 2:
            p, q = -dv, v0
        else:
            p, q = dv, ny - v0
        if p == 0.0:
            if q < 0.0:
                return False, 0.0, 0.0
        else:
            t = q / p
            if p < 0.0:
                if t > t_in:
                    t_in = t
            else:
                if t < t_out:
                    t_out = t
    return t_in <= t_out, t_in, t_out


@njit(cache=True, inline="always")
def _cell_of(u, n):
    i = int(np.floor(u))
    if i < 0:
        return 0
    if i >= n:
        return n - 1
    return i


@njit(cache=True)
def _plan_rays(poses, angles, ranges, valid, max_range, usable_range, over0, over1, ox, oy, res, nx, ny,
               scan_first, seg, counts, hit, ray_range, ray_scan):
    """First pass: clipped segment (in cell units) and cell count of every valid beam, a hit traced
    over0 + over1 * range past its reading.

    Scan t writes its rays from scan_first[t] on (the number of valid beams before it). One
    thread: this pass costs a few per cent of the walk, and a serial kernel compiles in half
    the time of a parallel one (the first run after an install pays for it)."""
    T, K = ranges.shape
    # cos and sin of heading + beam angle by the angle-addition formula: two trigonometric calls a scan
    # and two a beam, not two a ray (they were most of this pass)
    cos_beam = np.cos(angles)
    sin_beam = np.sin(angles)
    for t in range(T):
        f = scan_first[t]
        px = (poses[t, 0] - ox) / res
        py = (poses[t, 1] - oy) / res
        cos_pose = np.cos(poses[t, 2])
        sin_pose = np.sin(poses[t, 2])
        for k in range(K):
            if not valid[t, k]:
                continue
            r = ranges[t, k]
            is_hit = r < max_range and r <= usable_range
            past = over0 + over1 * r if is_hit else 0.0
            length = (r + past) if is_hit else usable_range
            u1 = px + length * (cos_pose * cos_beam[k] - sin_pose * sin_beam[k]) / res
            v1 = py + length * (sin_pose * cos_beam[k] + cos_pose * sin_beam[k]) / res
            ok, t_in, t_out = _clip_segment(px, py, u1, v1, nx, ny)
            ray_scan[f] = t
            ray_range[f] = length - past
            if not ok:
                counts[f] = 0
                hit[f] = False
            else:
                if t_out * length < length - past:
                    is_hit = False  # the reading lies outside the grid: what it hit is not a cell of ours
                su = px + t_in * (u1 - px)
                sv = py + t_in * (v1 - py)
                eu = px + t_out * (u1 - px)
                ev = py + t_out * (v1 - py)
                seg[f, 0] = su
                seg[f, 1] = sv
                seg[f, 2] = eu
                seg[f, 3] = ev
                seg[f, 4] = t_in * length
                seg[f, 5] = (t_out - t_in) * length
                # the reading's cell (flat index): kept whatever its chord; -1: none (no return, or outside)
                seg[f, 6] = -1.0
                if is_hit:
                    at = (length - past) / length if length > 0.0 else 0.0  # a zero reading is at the sensor
                    ru = px + at * (u1 - px)
                    rv = py + at * (v1 - py)
                    seg[f, 6] = _cell_of(rv, ny) * nx + _cell_of(ru, nx)
                ix0 = _cell_of(su, nx)
                iy0 = _cell_of(sv, ny)
                ix1 = _cell_of(eu, nx)
                iy1 = _cell_of(ev, ny)
                counts[f] = abs(ix1 - ix0) + abs(iy1 - iy0) + 1
                hit[f] = is_hit
            f += 1


@njit(cache=True, inline="always")
def _walk(su, sv, eu, ev, d0, seg_len, nx, ny, inv_scale, chord_inv, min_chord, keep, cells, dist, chord, start):
    """Amanatides–Woo walk from (su,sv) to (eu,ev) over its |dix|+|diy|+1 cells; returns how many it wrote
    and how many of them come after the cell `keep` (0 if the walk does not meet it).

    A cell whose chord (the length of the ray inside it, in cells) is below `min_chord` is
    skipped, except the cell the ray ends in and the cell `keep` (the reading's, for a ray traced
    past it): a ray that only clips a cell's corner says
    next to nothing about that cell, and counting it as "free" like a ray through its
    centre is what erases walls that grazing rays cross.
    The step count is fixed in advance and an axis with no steps left is parked at
    t = inf, so round-off in the crossing parameters can reorder two nearly
    simultaneous crossings but never add, drop or overshoot a cell.
    """
    ix = _cell_of(su, nx)
    iy = _cell_of(sv, ny)
    left_x = abs(_cell_of(eu, nx) - ix)
    left_y = abs(_cell_of(ev, ny) - iy)
    du = eu - su
    dv = ev - sv
    step_x = 1 if du > 0 else -1
    step_y = nx if dv > 0 else -nx
    t_max_x = np.inf
    t_delta_x = 0.0
    if left_x > 0:
        t_delta_x = abs(1.0 / du)
        t_max_x = ((ix + (1 if du > 0 else 0)) - su) / du
    t_max_y = np.inf
    t_delta_y = 0.0
    if left_y > 0:
        t_delta_y = abs(1.0 / dv)
        t_max_y = ((iy + (1 if dv > 0 else 0)) - sv) / dv
    # distance in fixed-point units at parameter sum s = t_enter + t_exit: a + b * s (+0.5 rounds)
    a = d0 * inv_scale + 0.5
    b = 0.5 * seg_len * inv_scale
    c = seg_len * chord_inv  # chord units per unit of t (+0.5 rounds)
    # chord below min_chord cells <=> parameter interval below t_min
    length_cells = np.sqrt(du * du + dv * dv)
    t_min = min_chord / length_cells if length_cells > 0 else 0.0
    cell = iy * nx + ix
    n = left_x + left_y + 1
    t_enter = 0.0
    w = start
    at_keep = -1
    for j in range(n - 1):
        if t_max_x < t_max_y:
            t_exit = t_max_x
            left_x -= 1
            t_max_x = t_max_x + t_delta_x if left_x > 0 else np.inf
            nxt = cell + step_x
        else:
            t_exit = t_max_y
            left_y -= 1
            t_max_y = t_max_y + t_delta_y if left_y > 0 else np.inf
            nxt = cell + step_y
        t_exit = min(max(t_exit, t_enter), 1.0)
        if cell == keep:
            at_keep = w
        if t_exit - t_enter >= t_min or cell == keep:
            cells[w] = cell
            dist[w] = np.uint16(a + b * (t_enter + t_exit))
            chord[w] = np.uint8(min(c * (t_exit - t_enter) + 0.5, CHORD_UNITS))
            w += 1
        cell = nxt
        t_enter = t_exit
    if cell == keep:
        at_keep = w
    cells[w] = cell
    dist[w] = np.uint16(a + b * (t_enter + 1.0))
    chord[w] = np.uint8(min(c * (1.0 - t_enter) + 0.5, CHORD_UNITS))
    return w + 1 - start, (w - at_keep if at_keep >= 0 else 0)


# A called function, not inlined into the two kernels below: the walk is then compiled once, not once
# in each (a second and more of the first run after an install); a call per block costs nothing.
@njit(cache=True, nogil=True)
def _fill_block(b, blocks, seg, ray_ptr, nx, ny, inv_scale, chord_inv, min_chord, cells, dist, chord, kept, past):
    """Rays blocks[b]:blocks[b+1] walk one after another from their block's first slot, each writing
    right after the cells its predecessor kept (crossings shorter than min_chord are dropped, so a
    ray never reaches past the end of its own slot, sized for all its cells). kept[f] receives the
    count of ray f; returns the block's."""
    first = ray_ptr[blocks[b]]
    w = first
    for f in range(blocks[b], blocks[b + 1]):
        k, past[f] = _walk(seg[f, 0], seg[f, 1], seg[f, 2], seg[f, 3], seg[f, 4], seg[f, 5], nx, ny, inv_scale,
                           chord_inv, min_chord, np.int64(seg[f, 6]), cells, dist, chord, w)
        kept[f] = k
        w += k
    return w - first


@njit(cache=True)
def _fill_rays(seg, ray_ptr, blocks, nx, ny, inv_scale, chord_inv, min_chord, cells, dist, chord, kept, past,
               block_kept):
    """Second pass, on one core: the blocks one after another."""
    for b in range(blocks.shape[0] - 1):
        block_kept[b] = _fill_block(b, blocks, seg, ray_ptr, nx, ny, inv_scale, chord_inv, min_chord, cells, dist,
                                    chord, kept, past)


@njit(cache=True, parallel=True)
def _fill_rays_parallel(seg, ray_ptr, blocks, nx, ny, inv_scale, chord_inv, min_chord, cells, dist, chord, kept,
                        past, block_kept):
    """`_fill_rays` on every core: the blocks' slots are disjoint, so the CSR is the same on any thread count."""
    for b in prange(blocks.shape[0] - 1):  # b is unsigned here: cast, or `_fill_block` compiles twice
        block_kept[b] = _fill_block(np.int64(b), blocks, seg, ray_ptr, nx, ny, inv_scale, chord_inv, min_chord,
                                    cells, dist, chord, kept, past)


def _close_gaps(ray_ptr, blocks, block_kept, kept, cells, dist, chord) -> int:
    """Move every block's cells up to the end of the previous block's and rewrite ray_ptr to that
    compacted layout; returns the number of edges kept. Cells only move towards the front, one block
    after another, so it is safe in place; numpy's slice assignment is a memmove (about 10 GB/s here,
    three times a numba loop over the three arrays; nothing moves with a single block)."""
    starts = ray_ptr[blocks[:-1]]
    w = 0
    for s, k in zip(starts.tolist(), block_kept.tolist()):
        if w != s:
            for a in (cells, dist, chord):
                a[w:w + k] = a[s:s + k]
        w += k
    np.cumsum(kept, out=ray_ptr[1:])
    return w


def _walk_blocks() -> int:
    """Blocks of the parallel walk: one a thread (see trace_rays)."""
    return numba.get_num_threads()


# Graphs of at least this many edges are walked on every core; smaller ones take well under a
# second on one, and skip compiling the parallel kernel (seconds, once per install).
PARALLEL_EDGES = 20_000_000


def _shrunk(a: np.ndarray, n: int) -> np.ndarray:
    """The first n entries of a, in its own memory shrunk in place where numpy can (else a copy)."""
    try:
        a.resize(n, refcheck=False)  # a is ours alone (made by trace_rays); a realloc keeps its data
        return a
    except ValueError:
        return a[:n].copy()


def dist_scale_for(reach: float) -> float:
    """The `dist_scale` that holds any ray up to `reach` metres (what graphs spliced together share)."""
    return max(float(reach), 1e-6) / DIST_UNITS


def longest_traced(ray_range: np.ndarray, overshoot=(0.0, 0.0)) -> float:
    """Metres of the longest ray traced (the kept rays' `ray_range`, past the reading by `overshoot`): what
    trace_rays' default dist_scale holds, and what tiles traced apart must agree on."""
    longest = float(ray_range.max()) if ray_range.size else 1.0
    return longest + overshoot[0] + overshoot[1] * longest


def plan_segments(scans: LaserScans, grid: GridSpec, reach: float, *, ranges: np.ndarray | None = None,
                  valid: np.ndarray | None = None, overshoot=(0.0, 0.0),
                  workspace: Workspace | None = None) -> tuple[np.ndarray, ...]:
    """First pass of the traversal for the beams `valid` marks (default scans.valid), in scan order:
    (seg (F, 7), counts (F,), hit (F,), ray_range (F,), ray_scan (F,)); `ranges` replaces the readings;
    a hit is traced overshoot[0] + overshoot[1] * range metres past its reading. The arrays are
    `workspace`'s (names "trace:*") when one is given."""
    valid = scans.valid if valid is None else valid
    ranges = scans.ranges if ranges is None else ranges
    f_all = int(np.count_nonzero(valid))
    seg = empty(workspace, "trace:seg", (f_all, 7), np.float64)
    counts = empty(workspace, "trace:counts", f_all, np.int64)
    hit = empty(workspace, "trace:hit", f_all, np.bool_)
    ray_range = empty(workspace, "trace:ray_range", f_all, np.float32)
    ray_scan = empty(workspace, "trace:ray_scan", f_all, np.int32)
    ox, oy = grid.origin
    scan_first = np.zeros(valid.shape[0], dtype=np.int64)
    np.cumsum(np.count_nonzero(valid, axis=1)[:-1], out=scan_first[1:])
    _plan_rays(scans.poses, scans.angles, ranges, valid, float(scans.max_range), float(reach),
               float(overshoot[0]), float(overshoot[1]), ox, oy, grid.resolution, grid.nx, grid.ny, scan_first, seg,
               counts, hit, ray_range, ray_scan)
    return seg, counts, hit, ray_range, ray_scan


# trace_rays' arrays in a workspace: per ray (name, entries a ray, dtype), and per planned edge
_TRACE_RAY_ARRAYS = (("trace:seg", 7, np.float64), ("trace:counts", 1, np.int64), ("trace:hit", 1, np.bool_),
                     ("trace:ray_range", 1, np.float32), ("trace:ray_scan", 1, np.int32),
                     ("trace:ray_ptr", 1, np.int64), ("trace:kept", 1, np.int64), ("trace:past", 1, np.uint16))


_TRACE_EDGE_ARRAYS = (("trace:cells", np.int32), ("trace:dist", np.uint16), ("trace:chord", np.uint8))


def reserve_tracing(workspace: Workspace, n_rays: int, n_edges: int) -> None:
    """Room in `workspace` for a `trace_rays` of n_rays rays over n_edges cells (before min_chord drops any)."""
    for name, per_ray, dtype in _TRACE_RAY_ARRAYS:
        workspace.reserve(name, per_ray * n_rays + 1, dtype)
    for name, dtype in _TRACE_EDGE_ARRAYS:
        workspace.reserve(name, n_edges, dtype)


def trace_rays(scans: LaserScans, grid: GridSpec, *, usable_range: float | None = None,
               dist_scale: float | None = None, min_chord: float = 0.0, overshoot=(0.0, 0.0),
               workspace: Workspace | None = None, parallel: bool | None = None) -> RayGraph:
    """Trace every valid beam of `scans` through `grid` into the shared CSR `RayGraph`.

    Hits farther than `usable_range` (default: max_range) are treated as no-return
    beams, and no-return beams are traced as free space up to `usable_range`.
    Beams that lie wholly outside the grid are dropped; beams leaving it are clipped.
    dist_scale: metres per unit of `ray_dist` (default: the longest ray / 65534). Graphs
    traced apart and spliced together (slam_ogm.mapping.online) share one, at least reach / 65534.
    min_chord: crossings shorter than this many cells are left out, except each ray's last
    cell (see `_walk`; MappingConfig's default is 0.5).
    overshoot: (a, b), a hit ray is traced a + b * range metres past its reading (RayGraph.overshoot).
    workspace: where the graph's arrays and the tracing's own are made (names "trace:*"), for a caller
    that traces again and again (an online update) and is done with each graph before the next.
    parallel: walk the rays on every core (the same graph either way); None: on graphs of PARALLEL_EDGES
    or more, where it pays for its threads.
    """
    reach = scans.max_range if usable_range is None else float(usable_range)
    if not (np.isfinite(reach) and reach > 0):
        raise UserError(f"usable range must be a positive number of metres, got {usable_range}")
    overshoot = (float(overshoot[0]), float(overshoot[1]))
    if not (min(overshoot) >= 0 and np.isfinite(overshoot).all()):
        raise ValueError(f"overshoot must be two finite numbers >= 0, got {overshoot}")
    seg, counts, hit, ray_range, ray_scan = plan_segments(scans, grid, reach, overshoot=overshoot, workspace=workspace)
    keep = counts > 0
    if not keep.all():
        seg, counts, hit, ray_range, ray_scan = seg[keep], counts[keep], hit[keep], ray_range[keep], ray_scan[keep]
    ray_ptr = empty(workspace, "trace:ray_ptr", counts.shape[0] + 1, np.int64)
    ray_ptr[0] = 0
    np.cumsum(counts, out=ray_ptr[1:])
    n_edges = int(ray_ptr[-1])
    if n_edges >= 2**31 - 1:
        raise UserError(f"{n_edges} ray-cell edges exceed the 2^31 limit of the CSR: use a coarser resolution "
                        "or fewer scans")
    scan_ptr = np.zeros(scans.n_scans + 1, dtype=np.int64)
    np.cumsum(np.bincount(ray_scan, minlength=scans.n_scans), out=scan_ptr[1:])
    longest = longest_traced(ray_range, overshoot)
    if dist_scale is None:
        dist_scale = dist_scale_for(longest)
    elif not longest <= dist_scale * DIST_UNITS * (1 + 1e-6):
        raise ValueError(f"dist_scale {dist_scale} cannot hold a ray of {longest} m")
    cells = empty(workspace, "trace:cells", n_edges, np.int32)
    dist = empty(workspace, "trace:dist", n_edges, np.uint16)
    chord = empty(workspace, "trace:chord", n_edges, np.uint8)
    if parallel is None:
        parallel = n_edges >= PARALLEL_EDGES
    # one block a thread, of equal planned cells (prange hands each thread one): the CSR comes out the same
    # for any blocks, and each block but the first is moved up once its crossings are dropped, so fewer
    # blocks move less (half the edges on two threads, against all but 1/64 with the solvers' 64)
    blocks = (ray_blocks(ray_ptr, _walk_blocks()) if parallel
              else np.array([0, counts.shape[0]], dtype=np.int64))
    kept_per_ray = empty(workspace, "trace:kept", counts.shape[0], np.int64)
    past = zeros(workspace, "trace:past", counts.shape[0], np.uint16)
    block_kept = np.empty(blocks.shape[0] - 1, dtype=np.int64)
    (_fill_rays_parallel if parallel else _fill_rays)(seg, ray_ptr, blocks, grid.nx, grid.ny, 1.0 / dist_scale,
                                                      1.0 / chord_scale_for(grid.resolution), float(min_chord),
                                                      cells, dist, chord, kept_per_ray, past, block_kept)
    kept = _close_gaps(ray_ptr, blocks, block_kept, kept_per_ray, cells, dist, chord)
    if kept < n_edges and workspace is not None:
        cells, dist, chord = cells[:kept], dist[:kept], chord[:kept]
    elif kept < n_edges:  # give the dropped crossings' tail back: a shrinking realloc, no copy
        cells, dist, chord = _shrunk(cells, kept), _shrunk(dist, kept), _shrunk(chord, kept)
    return RayGraph(grid=grid, ray_ptr=ray_ptr, ray_cells=cells, ray_dist=dist, dist_scale=dist_scale, hit=hit,
                    ray_range=ray_range, scan_ptr=scan_ptr, max_range=float(scans.max_range), ray_chord=chord,
                    overshoot=overshoot, ray_past=past)
