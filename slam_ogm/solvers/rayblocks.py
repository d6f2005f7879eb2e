"""Rays grouped into blocks that touch disjoint cells, so that a sequential sweep runs on every core.

A Gauss-Seidel sweep over the rays (SRMP's, ICM's screen) updates per-cell state as it goes, so
two rays that share a cell cannot run at once. Rays are short beside a map: most lie inside one
strip of W cells across. So the rays are split into phases; in a phase, every ray lies inside one
strip of a fixed partition of the grid into strips of W cells (phase 0: x strips at offset 0,
phase 1: x strips shifted by W/2, phases 2-3: the same along y; the axis with the better split
first), and the rays of different strips touch disjoint cells. A last phase holds the rest, as
one block. A sweep visits the phases in order (backward sweeps: in reverse), and the blocks of a
phase in any order and on any thread: the result is that of one sequential sweep in the order
`order` lists, bit for bit, whatever the thread count.

W is chosen (among powers of 1.5 cells) to minimise the estimated time of a sweep on two cores:
sum over phases of max(phase's edges / 2, its largest block) plus the last phase.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit

_PHASES = 4           # strip partitions tried in turn before a ray falls to the last, sequential, phase
_WIDTHS = 1.5         # ratio between the strip widths tried
_MIN_WIDTH = 8        # cells
_PLAN_SAMPLE = 20000  # rays the width is chosen on
_PLAN_THREADS = 2     # the machine the plan is balanced for; results never depend on it


@njit(cache=True, nogil=True)
def _ray_boxes(ray_ptr, ray_cells, nx, boxes):
    """boxes[f] = (x min, x max, y min, y max) of ray f's cells (empty rays: (0, 0, 0, 0)).
    The row of a cell is taken by a multiply and a correction, not a division (O(E))."""
    inv = 1.0 / nx
    for f in range(ray_ptr.shape[0] - 1):
        x0 = y0 = 2 ** 30
        x1 = y1 = -1
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            c = ray_cells[e]
            iy = int(c * inv)
            if iy * nx > c:
                iy -= 1
            elif (iy + 1) * nx <= c:
                iy += 1
            ix = c - iy * nx
            x0 = min(x0, ix)
            x1 = max(x1, ix)
            y0 = min(y0, iy)
            y1 = max(y1, iy)
        if x1 < 0:
            x0 = x1 = y0 = y1 = 0
        boxes[f, 0] = x0
        boxes[f, 1] = x1
        boxes[f, 2] = y0
        boxes[f, 3] = y1


@njit(cache=True)
def _plan(boxes, lengths, width, y_first, stride, key, write):
    """Estimated two-core cost (in edges) of strips `width` cells wide; with `write`, key[f] =
    phase * stride + strip (the last phase: _PHASES * stride)."""
    loads = np.zeros((_PHASES + 1, stride))
    half = width // 2
    for f in range(boxes.shape[0]):
        k = _PHASES * stride
        for p in range(_PHASES):
            axis = (p // 2 + y_first) % 2
            off = half if p % 2 == 1 else 0
            s0 = (boxes[f, 2 * axis] + off) // width
            if s0 == (boxes[f, 2 * axis + 1] + off) // width:
                k = p * stride + s0
                break
        loads[k // stride, k % stride] += lengths[f]
        if write:
            key[f] = k
    cost = 0.0
    for p in range(_PHASES + 1):
        total = 0.0
        largest = 0.0
        for s in range(stride):
            total += loads[p, s]
            largest = max(largest, loads[p, s])
        cost += max(total / _PLAN_THREADS, largest) if p < _PHASES else total
    return cost


@dataclass(frozen=True)
class RayBlocks:
    """order (F,) int32: the rays phase by phase, block by block, in graph order within a block;
    block_ptr (B + 1,) into order; phase_ptr (P + 1,) into the blocks; block_edges (B,)."""

    order: np.ndarray
    block_ptr: np.ndarray
    phase_ptr: np.ndarray
    block_edges: np.ndarray
    width: int

    @property
    def n_phases(self) -> int:
        return self.phase_ptr.shape[0] - 1

    def bins(self, threads: int) -> list[list[np.ndarray]]:
        """Per phase, the blocks of each of up to `threads` workers (largest first onto the least
        loaded: a deterministic split; results do not depend on it)."""
        out = []
        for p in range(self.n_phases):
            ids = np.arange(self.phase_ptr[p], self.phase_ptr[p + 1], dtype=np.int64)
            if threads <= 1 or ids.shape[0] <= 1:
                out.append([ids])
                continue
            load = [0] * min(threads, ids.shape[0])
            parts: list[list[int]] = [[] for _ in load]
            for b in ids[np.argsort(-self.block_edges[ids], kind="stable")]:
                t = load.index(min(load))
                parts[t].append(int(b))
                load[t] += int(self.block_edges[b])
            out.append([np.array(sorted(q), dtype=np.int64) for q in parts if q])
        return out


def plan_blocks(graph) -> RayBlocks:
    """The phases and blocks of `graph`'s rays (see the module docstring); O(E) once per graph."""
    ray_ptr = graph.ray_ptr
    n_rays = graph.n_rays
    lengths = np.diff(ray_ptr).astype(np.float64)
    boxes = np.empty((n_rays, 4), dtype=np.int32)
    _ray_boxes(ray_ptr, graph.ray_cells, graph.grid.nx, boxes)
    side = max(graph.grid.nx, graph.grid.ny)
    widths = []
    w = float(_MIN_WIDTH)
    while w < 2 * side:
        widths.append(int(w))
        w *= _WIDTHS
    widths = widths or [side]
    key = np.empty(n_rays, dtype=np.int64)
    step = max(1, n_rays // _PLAN_SAMPLE)  # the width is chosen on a sample of the rays
    # contiguous copies: a strided view would compile `_plan` a second time (a quarter second, per install)
    sample_boxes, sample_lengths = np.ascontiguousarray(boxes[::step]), np.ascontiguousarray(lengths[::step])
    best = None
    for width in widths:
        stride = side // width + 2
        for y_first in (0, 1):
            cost = _plan(sample_boxes, sample_lengths, width, y_first, stride, key, False)
            if best is None or cost < best[0]:
                best = (cost, width, y_first, stride)
    _, width, y_first, stride = best
    _plan(boxes, lengths, width, y_first, stride, key, True)
    order = np.argsort(key, kind="stable").astype(np.int32)
    keys, starts = np.unique(key[order], return_index=True)
    block_ptr = np.append(starts, n_rays).astype(np.int64)
    phase_of = keys // stride
    phase_ptr = np.searchsorted(phase_of, np.arange(_PHASES + 2)).astype(np.int64)
    phase_ptr = np.unique(phase_ptr)  # phases without rays dropped
    if phase_ptr.shape[0] < 2:
        phase_ptr = np.array([0, 0], dtype=np.int64)
    edges_of_ray = lengths.astype(np.int64)
    block_edges = np.add.reduceat(edges_of_ray[order], starts) if n_rays else np.zeros(0, dtype=np.int64)
    return RayBlocks(order=order, block_ptr=block_ptr, phase_ptr=phase_ptr, block_edges=block_edges,
                     width=int(width))


class Workers:
    """Runs a kernel (numba, nogil) on each worker's blocks of a phase, the calling thread taking
    the first share. threads: numba's thread count by default."""

    def __init__(self, threads: int | None = None):
        self.threads = max(1, int(numba.get_num_threads() if threads is None else threads))
        self._pool = ThreadPoolExecutor(self.threads - 1) if self.threads > 1 else None

    def run(self, kernel, bins: list[np.ndarray]) -> None:
        """kernel(blocks) for every worker's blocks, all done on return."""
        if self._pool is None or len(bins) == 1:
            for b in bins:
                kernel(b)
            return
        futures = [self._pool.submit(kernel, b) for b in bins[1:]]
        kernel(bins[0])
        for fut in futures:
            fut.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
