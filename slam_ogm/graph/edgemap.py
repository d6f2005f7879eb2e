"""Where the edges of one ray graph went in another: a piecewise shift of edge indices.

A splice (slam_ogm.graph.splice) keeps most rays of a graph, moved as runs: the edges before
its first change stay, each later run of kept rays shifts by one amount, the edges of rays
taken out go nowhere. `EdgeMap` is that map, as sorted piece starts and one shift per piece
(DEAD: gone). Maps compose, so something indexed by the edges of a graph several splices ago
(its transpose: which edges touch each cell) can still be read in today's graph, at the cost of
a binary search per entry instead of a rebuild over every edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

DEAD = np.iinfo(np.int64).min  # the shift of a piece whose edges are gone


@dataclass(frozen=True)
class EdgeMap:
    """Edge x (x >= 0) of the source goes to x + shifts[i], for the piece i with starts[i] <= x < starts[i + 1]
    (the last piece runs on), or nowhere where shifts[i] == DEAD. starts[0] == 0."""

    starts: np.ndarray  # (P,) int64, increasing
    shifts: np.ndarray  # (P,) int64

    @staticmethod
    def identity() -> "EdgeMap":
        return EdgeMap(np.zeros(1, np.int64), np.zeros(1, np.int64))

    @staticmethod
    def of_runs(src: np.ndarray, dst: np.ndarray, length: np.ndarray) -> "EdgeMap":
        """Edges [src[i], src[i] + length[i]) to dst[i] onwards, every other edge gone; runs in order, apart."""
        src, dst, length = (np.asarray(a, dtype=np.int64) for a in (src, dst, length))
        keep = length > 0
        src, dst, length = src[keep], dst[keep], length[keep]
        ends = src + length
        # a dead piece before each run (empty ones are dropped) and after the last
        starts = np.empty(2 * src.shape[0] + 1, np.int64)
        shifts = np.empty_like(starts)
        starts[0], shifts[0] = 0, DEAD
        starts[1::2], shifts[1::2] = src, dst - src
        starts[2::2], shifts[2::2] = ends, DEAD
        return _simplified(starts, shifts)

    def then(self, after: "EdgeMap") -> "EdgeMap":
        """This map followed by `after`."""
        alive = self.shifts != DEAD
        image = self.starts[alive] + self.shifts[alive]  # where each live piece starts in between
        ends = np.append(self.starts[1:], np.iinfo(np.int64).max)[alive]
        # after's piece starts that fall inside a live piece's image, pulled back to this map's edges
        piece = np.searchsorted(image, after.starts, side="right") - 1
        inside = piece >= 0
        pulled = after.starts[inside] - self.shifts[alive][piece[inside]]
        inside_piece = pulled < ends[piece[inside]]
        starts = np.union1d(self.starts, pulled[inside_piece])
        mine = self.shifts[np.searchsorted(self.starts, starts, side="right") - 1]
        live = mine != DEAD
        theirs = np.full(starts.shape[0], DEAD, np.int64)
        mid = starts[live] + mine[live]
        theirs[live] = after.shifts[np.searchsorted(after.starts, mid, side="right") - 1]
        total = np.full(starts.shape[0], DEAD, np.int64)
        ok = live & (theirs != DEAD)
        total[ok] = mine[ok] + theirs[ok]
        return _simplified(starts, total)

    def live_ranges(self, n_source: int) -> tuple[np.ndarray, np.ndarray]:
        """(starts, ends) in the target of the source edges [0, n_source) that go somewhere."""
        ends = np.append(self.starts[1:], n_source).clip(max=n_source)
        alive = (self.shifts != DEAD) & (ends > self.starts)
        return self.starts[alive] + self.shifts[alive], ends[alive] + self.shifts[alive]


def _simplified(starts: np.ndarray, shifts: np.ndarray) -> EdgeMap:
    """Empty pieces dropped, neighbours with one shift joined."""
    keep = np.append(starts[1:] > starts[:-1], True)  # of pieces starting together, the last counts
    starts, shifts = starts[keep], shifts[keep]
    join = np.concatenate([[True], shifts[1:] != shifts[:-1]])
    starts, shifts = starts[join], shifts[join]
    if starts[0] != 0:
        starts, shifts = np.append(0, starts), np.append(DEAD, shifts)
    return EdgeMap(starts, shifts)


@njit(cache=True)
def mark_rays_through(cell_ptr, cell_edges, map_starts, map_shifts, ray_ptr, cells, marks):
    """marks[f] = 1 for the ray f of every edge that the transpose (cell_ptr, cell_edges) lists for `cells`,
    each entry taken through the map to this graph's edges (entries gone are skipped)."""
    for c in cells:
        for k in range(cell_ptr[c], cell_ptr[c + 1]):
            x = np.int64(cell_edges[k])
            shift = map_shifts[np.searchsorted(map_starts, x, side="right") - 1]
            if shift != DEAD:
                marks[np.searchsorted(ray_ptr, x + shift, side="right") - 1] = 1
