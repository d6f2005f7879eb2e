"""How the per-iteration kernels use every core and still give the same numbers on any thread count.

Two splits, each independent of the number of threads:

  ray blocks   a factor-side pass (BP's messages, DD's slaves) runs over RAY_BLOCKS blocks of
               consecutive rays holding about equal numbers of edges (`ray_blocks`); each ray
               writes only its own edges, so the blocks run in any order on any core.
  cell parts   a per-cell sum over edges (a belief, a tally) is added in edge order, by one
               pass over the edges per part of the cells: every part streams the whole edge
               list and adds only into its own cells (`cell_sums`, `cell_tally`). Streaming
               the edges costs far less than gathering them through the transpose (one cache
               miss an edge), and each cell's sum is the one-thread sum, bit for bit.

Sums over rays (energies, duals) are taken in ray order afterwards (`ordered_sum`). An update
whose order matters per cell (the ISM's clamped sums) runs in cell parts too, rays in order.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

RAY_BLOCKS = 64  # enough for two to eight cores to share the work evenly


def ray_blocks(ray_ptr: np.ndarray, n_blocks: int = RAY_BLOCKS, rays: np.ndarray | None = None) -> np.ndarray:
    """(B+1,) int64 ray indices: block b is rays [out[b], out[b+1]), each about E / B edges.
    Fewer blocks on tiny graphs (at least one ray a block). Depends on the graph (and `rays`) and
    n_blocks alone: the solvers pass RAY_BLOCKS, so that their sums come out the same on any thread
    count; the tracing passes its thread count (its CSR is the same for any blocks).

    rays ((F,) bool or uint8): only the edges of those rays count, for a pass that skips the others. The
    threads share a parallel loop's blocks as equal runs of consecutive blocks, so blocks of equal edges
    would leave a thread idle while the rays that work lie in the other's half (an online update's newest
    scans)."""
    n_rays = ray_ptr.shape[0] - 1
    if n_rays == 0:
        return np.zeros(2, dtype=np.int64)  # one empty block: the sweeps' per-block arrays stay non-empty
    n_blocks = max(1, min(int(n_blocks), n_rays))
    weight = ray_ptr
    if rays is not None:
        weight = np.zeros(n_rays + 1, dtype=np.int64)
        np.cumsum(np.diff(ray_ptr) * (np.asarray(rays) != 0), out=weight[1:])
    targets = weight[-1] * np.arange(1, n_blocks, dtype=np.int64) // n_blocks
    inner = np.searchsorted(weight, targets, side="left").astype(np.int64)
    return np.unique(np.concatenate(([0], np.clip(inner, 0, n_rays), [n_rays])).astype(np.int64))


@njit(cache=True, inline="always")
def cell_part(n_cells, p, n_parts):
    """Cells [lo, hi) of part p of n_parts."""
    return n_cells * p // n_parts, n_cells * (p + 1) // n_parts


def cell_sums(ray_cells, values, out):
    """out[i] = sum of float64(values[e]) over the edges e of cell i, in edge order (out is overwritten)."""
    _cell_sums(ray_cells, values, out, numba.get_num_threads())


def cell_tally(ray_cells, x, lam, mm, want_mm, tally):
    """Per cell, in edge order: tally[i] = (sum of x, sum of lam, sum of mm if want_mm else 0) over
    its edges (DD's votes, multiplier residues and min-marginals). tally (N, 3) is overwritten."""
    _cell_tally(ray_cells, x, lam, mm, want_mm, tally, numba.get_num_threads())


# The number of cell parts is an argument, not numba.get_num_threads() read inside: a kernel
# that reads it cannot be cached. Any number of parts gives the same sums.

# Cells as unsigned offsets from their part's first: one compare tells a part's own cells (lo <= c < hi), and an
# unsigned index has no negative value for numba to wrap: 1.3-1.5x the signed pass (the bench log's 84 M edges).

@njit(cache=True, inline="always")
def _in_part(cell, lo, size):
    """(whether `cell` is one of the part's cells [lo, lo + size), the cell as an unsigned index)."""
    c = np.uint32(cell)
    return c - lo < size, c


@njit(cache=True, parallel=True)
def _cell_sums(ray_cells, values, out, n_parts):
    n_cells = out.shape[0]
    for p in prange(n_parts):
        lo, hi = cell_part(n_cells, p, n_parts)
        for i in range(lo, hi):
            out[i] = 0.0
        base, size = np.uint32(lo), np.uint32(hi - lo)
        for e in range(ray_cells.shape[0]):
            own, c = _in_part(ray_cells[e], base, size)
            if own:
                out[c] += np.float64(values[e])


@njit(cache=True, parallel=True)
def _cell_tally(ray_cells, x, lam, mm, want_mm, tally, n_parts):
    n_cells = tally.shape[0]
    for p in prange(n_parts):
        lo, hi = cell_part(n_cells, p, n_parts)
        for i in range(lo, hi):
            tally[i, 0] = 0.0
            tally[i, 1] = 0.0
            tally[i, 2] = 0.0
        base, size = np.uint32(lo), np.uint32(hi - lo)
        for e in range(ray_cells.shape[0]):
            own, c = _in_part(ray_cells[e], base, size)
            if own:
                tally[c, 0] += x[e]
                tally[c, 1] += np.float64(lam[e])
                if want_mm:
                    tally[c, 2] += np.float64(mm[e])


def edge_values(ray_cells, per_cell):
    """(E,) per_cell[ray_cells[e]] for every edge e, in the dtype of per_cell: numpy's take on all cores (84 M
    edges of the bench log: a gather of 0.5-0.7 s on one thread)."""
    out = np.empty(ray_cells.shape[0], dtype=per_cell.dtype)
    _edge_values(ray_cells, per_cell, out, RAY_BLOCKS)
    return out


@njit(cache=True, parallel=True)
def _edge_values(ray_cells, per_cell, out, n_chunks):
    n = ray_cells.shape[0]
    for b in prange(n_chunks):
        for e in range(n * b // n_chunks, n * (b + 1) // n_chunks):
            out[e] = per_cell[ray_cells[e]]


@njit(cache=True)
def add_ray_sums(ray_ptr, ray_cells, values, rays, sign, out):
    """out[c] += sign * float64(values[e]) over the edges e of the rays f with rays[f] (in ray order, one
    thread: the same sums whatever the threads): the cell sums of `values` kept up to date when only those
    rays' values change, at the cost of their edges."""
    for f in range(ray_ptr.shape[0] - 1):
        if rays[f]:
            for e in range(ray_ptr[f], ray_ptr[f + 1]):
                out[np.uint32(ray_cells[e])] += sign * np.float64(values[e])


@njit(cache=True)
def ordered_sum(values):
    """A sum in index order, the same whatever the threads did."""
    total = 0.0
    for i in range(values.shape[0]):
        total += values[i]
    return total
