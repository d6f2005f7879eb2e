"""The ray factor graph's structure: one factor per beam over the cells it crosses (traced by tracing.py).

`RayGraph` is the one CSR structure every solver reads:

    ray_ptr    (F+1,) int64    edges of ray f are ray_ptr[f]:ray_ptr[f+1]
    ray_cells  (E,)   int32    flat cell index of each edge, ordered from the sensor outward;
                               for a hit ray the last one is the cell the beam ended in
    ray_dist   (E,)   uint16   distance from the sensor to the middle of the ray's chord in that cell,
                               in units of `dist_scale` metres (fixed point, at most max-length/65535
                               of error, about 1 mm for an 80 m beam)
    ray_chord  (E,)   uint8    length of the ray's chord in that cell, in units of `chord_scale`
                               (resolution sqrt 2 / 255: the longest chord a cell has): 11 bytes an edge
    hit        (F,)   bool     False for no-return beams (traced to the usable range) and for
                               beams whose reading lies outside the grid
    ray_range  (F,)   float32  measured range (hits) or traced length (no return)
    ray_past   (F,)   uint16   edges of a hit ray after its reading's cell (0 unless traced past it)
    overshoot  (2,)            a hit ray is traced past its reading by overshoot[0] + overshoot[1] * range
                               metres (a sensor model with range noise wants the cells just behind
                               the reading in the factor: see model.sensor.SensorModel.overshoot); (0, 0):
                               a hit ray ends in the cell of its reading
    scan_ptr   (T+1,) int64    rays of scan t are scan_ptr[t]:scan_ptr[t+1] (rays keep scan order)
    cell_ptr   (N+1,) int64    transpose: edges touching cell i are cell_edges[cell_ptr[i]:cell_ptr[i+1]]
    cell_edges (E,)   int32    edge indices grouped by cell (ascending within a cell)

The transpose is built on first use: the ISM and the factor-side kernels never need it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from numba import njit, prange

from ..core.grid import GridSpec
from ..core.workspace import Workspace, empty
from .edgemap import EdgeMap, mark_rays_through
from .parallel import ray_blocks

DIST_UNITS = 65534  # one below the uint16 maximum, so rounding never wraps
CHORD_UNITS = 255.0
CHORD_CELL = 180  # a chord of one cell side, in chord units (255 / sqrt 2)


def chord_scale_for(resolution: float) -> float:
    """Metres per unit of `ray_chord` on a grid of `resolution`: the cell's diagonal is 255 units."""
    return float(resolution) * np.sqrt(2.0) / CHORD_UNITS


@dataclass
class RayGraph:
    grid: GridSpec
    ray_ptr: np.ndarray
    ray_cells: np.ndarray
    ray_dist: np.ndarray
    dist_scale: float
    hit: np.ndarray
    ray_range: np.ndarray
    scan_ptr: np.ndarray
    max_range: float = float("nan")  # the sensor's no-return range (what a sensor model may need)
    ray_chord: np.ndarray | None = None  # None: every chord a whole cell (graphs built by hand)
    ray_past: np.ndarray | None = None   # (F,) uint16 edges after the reading's (hit rays); None: none
    overshoot: tuple[float, float] | None = None  # None: built by hand, rays end in the cell of their reading
    _transpose: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _observed: np.ndarray | None = field(default=None, repr=False)
    _edge_crc: int | None = field(default=None, repr=False)  # the whole graph's edge_signature CRC, once known
    _ray_hash: np.ndarray | None = field(default=None, repr=False)  # see ray_hashes
    # (cell_ptr, cell_edges, edge map, its source's edges): the transpose of a graph this one was spliced from,
    # with where its edges are now (edgemap.EdgeMap), so that `rays_through` need only sort the other edges
    _transpose_carried: tuple | None = field(default=None, repr=False)
    # this graph's transpose of the edges the carried one does not cover: (cell_ptr, cell_edges, the rays whose
    # edges it leaves out: see _rest_transpose)
    _transpose_rest: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    # where the transposes are made (workspace.Workspace; None: new arrays): a graph made again and again
    # (an online mapper's) builds them in memory it holds
    _workspace: object | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.ray_chord is None:
            self.ray_chord = np.full(self.ray_cells.shape[0], CHORD_CELL, dtype=np.uint8)
        if self.ray_past is None:
            self.ray_past = np.zeros(self.ray_ptr.shape[0] - 1, dtype=np.uint16)
        if self.overshoot is not None:
            self.overshoot = (float(self.overshoot[0]), float(self.overshoot[1]))

    @property
    def past_readings(self) -> bool:
        """True when hit rays were traced past their readings (their last cell is not the reading's)."""
        return self.overshoot is not None and max(self.overshoot) > 0

    @property
    def chord_scale(self) -> float:
        return chord_scale_for(self.grid.resolution)

    @property
    def cell_ptr(self) -> np.ndarray:
        return self.transpose()[0]

    @property
    def cell_edges(self) -> np.ndarray:
        return self.transpose()[1]

    def transpose(self) -> tuple[np.ndarray, np.ndarray]:
        """(cell_ptr, cell_edges), built once on first use."""
        if self._transpose is None:
            self._transpose_carried = None  # superseded, and its arrays may be the workspace buffers used here
            cell_ptr = empty(self._workspace, "transpose:cell_ptr", self.grid.n_cells + 1, np.int64)
            cell_edges = empty(self._workspace, "transpose:cell_edges", self.n_edges, np.int32)
            transpose_ranges(self.ray_cells, [0], [self.n_edges], cell_ptr, cell_edges, self._workspace)
            self._transpose = (cell_ptr, cell_edges)
        return self._transpose

    def rays_through(self, cells: np.ndarray, marks: np.ndarray, *, build_transpose: bool = True) -> None:
        """marks[f] = 1 for every ray f through one of `cells` (marks: (F,) uint8, others left alone).

        build_transpose False: with no transpose at hand, one pass over the edges on every core instead of
        building it (4 bytes an edge kept): for a caller that asks a few times per solve, of a graph it
        will not ask again (a cold solve's residual sweeps).

        From a carried transpose (see `transpose_carried_through`) while the edges it does not cover are at
        most TAIL_SHARE of those it does, or those of them on rays `marks` does not hold yet are: only those
        are sorted (once per graph, `_rest_transpose`), so that a graph spliced from one whose transpose was
        built costs the edges put in since, not all of them. Else from the whole transpose, built once."""
        cells = np.ascontiguousarray(cells, dtype=np.int64)
        carried = self._transpose_carried
        if self._transpose is None and carried is not None:
            cell_ptr, cell_edges, moved, n_source = carried
            lo, hi = moved.live_ranges(n_source)
            rest = self._rest_transpose(lo, hi, int((hi - lo).sum()), marks, by_marks=build_transpose)
            if rest is not None:
                mark_rays_through(cell_ptr, cell_edges, moved.starts, moved.shifts, self.ray_ptr, cells, marks)
                whole = EdgeMap.identity()
                mark_rays_through(rest[0], rest[1], whole.starts, whole.shifts, self.ray_ptr, cells, marks)
                return
        if not build_transpose and self._transpose is None:
            if cells.size:
                flagged = np.zeros(self.grid.n_cells, dtype=np.uint8)
                flagged[cells] = 1
                _mark_rays_with_flagged(self.ray_ptr, self.ray_cells, flagged, ray_blocks(self.ray_ptr), marks)
            return
        whole = EdgeMap.identity()
        cell_ptr, cell_edges = self.transpose()
        mark_rays_through(cell_ptr, cell_edges, whole.starts, whole.shifts, self.ray_ptr, cells, marks)

    def _rest_transpose(self, lo: np.ndarray, hi: np.ndarray, covered: int, marks: np.ndarray, by_marks: bool = True):
        """The transpose of the edges between the carried transpose's ranges [lo, hi) (`rays_through`), or None
        when they are too many (more than TAIL_SHARE of the `covered` ones): the whole transpose is then built.

        The rays `marks` holds already need no finding: when the edges between are too many, those of the
        unmarked rays alone are sorted if they are few enough (a loop closure's update re-traces half the
        rays, and BP and the shadows ask with those rays marked), and the transpose is kept for the calls
        whose marks hold every ray it left out. by_marks False: not that (a caller whose marks change every call,
        a residual solve's, would sort them again each time)."""
        if self._transpose_rest is not None:
            rest_ptr, rest_edges, left_out = self._transpose_rest
            if left_out.size == 0 or marks[left_out].all():
                return rest_ptr, rest_edges
        starts, ends = np.append(0, hi), np.append(lo, self.n_edges)
        gap = ends > starts
        starts, ends = starts[gap], ends[gap]
        left_out = np.zeros(0, dtype=np.int64)
        if int((ends - starts).sum()) > TAIL_SHARE * covered:
            if not by_marks:
                return None
            first = np.searchsorted(self.ray_ptr, starts, side="right") - 1  # the rays the ranges hold
            after = np.searchsorted(self.ray_ptr, ends, side="left")
            rays = _concatenated_ranges(first, after)
            unmarked = marks[rays] == 0
            left_out = rays[~unmarked]
            rays = rays[unmarked]
            if int((self.ray_ptr[rays + 1] - self.ray_ptr[rays]).sum()) > TAIL_SHARE * covered:
                return None
            run = np.flatnonzero(np.diff(rays, prepend=-2) != 1)  # runs of consecutive rays: edge ranges
            starts = self.ray_ptr[rays[run]]
            ends = self.ray_ptr[np.append(rays[run[1:] - 1], rays[-1:]) + 1] if rays.size else starts
        rest_ptr = empty(self._workspace, "transpose_rest:cell_ptr", self.grid.n_cells + 1, np.int64)
        rest_edges = empty(self._workspace, "transpose_rest:cell_edges", int((ends - starts).sum()), np.int32)
        transpose_ranges(self.ray_cells, starts, ends, rest_ptr, rest_edges, self._workspace)
        self._transpose_rest = (rest_ptr, rest_edges, left_out)
        return rest_ptr, rest_edges

    def transpose_carried_through(self, moved: EdgeMap) -> tuple | None:
        """What a graph spliced from this one, whose edges are this one's taken through `moved`, can carry of
        this graph's transpose (the whole one, or the one it carries itself)."""
        if self._transpose is not None:
            return self._transpose[0], self._transpose[1], moved, self.n_edges
        if self._transpose_carried is not None:
            cell_ptr, cell_edges, before, n_source = self._transpose_carried
            return cell_ptr, cell_edges, before.then(moved), n_source
        return None

    def ray_hashes(self) -> np.ndarray:
        """(F,) uint64 hash of each ray's cell list (FNV-1a over its cells; computed once): what
        `factors.edge_signature` is made of, so that a graph spliced from rays whose hashes are known costs
        only its new rays' edges to sign."""
        if self._ray_hash is None:
            self._ray_hash = np.empty(self.n_rays, dtype=np.uint64)
            _hash_rays(self.ray_ptr, self.ray_cells, self._ray_hash)
        return self._ray_hash

    def edge_distance(self) -> np.ndarray:
        """(E,) float32 distance of every edge's cell from the sensor, in metres."""
        return self.ray_dist.astype(np.float32) * np.float32(self.dist_scale)

    @property
    def n_rays(self) -> int:
        return self.ray_ptr.shape[0] - 1

    @property
    def n_edges(self) -> int:
        return self.ray_cells.shape[0]

    @property
    def n_cells(self) -> int:
        return self.grid.n_cells

    @property
    def n_scans(self) -> int:
        return self.scan_ptr.shape[0] - 1

    @property
    def observed(self) -> np.ndarray:
        """(N,) bool: cells that at least one ray touched up to its reading (computed once): the cells a
        ray traced past its reading reaches only there are not counted, as the map's quality is not."""
        if self._observed is None:
            if self.past_readings:
                self._observed = self.observation_counts() > 0
            elif self._transpose is not None:
                self._observed = np.diff(self._transpose[0]) > 0
            else:
                self._observed = self.degree() > 0
        return self._observed

    def observation_counts(self, rays: np.ndarray | None = None, sign: int = 1,
                           out: np.ndarray | None = None) -> np.ndarray:
        """(N,) int32: how many edges up to their ray's reading touch each cell (`observed` is counts > 0), of
        the rays marked in `rays` (default all), added with `sign` to `out` (default zeros): kept up to date
        through a splice by the rays taken out and put in (`OnlineMapper`)."""
        out = np.zeros(self.grid.n_cells, dtype=np.int32) if out is None else out
        rays = np.ones(self.n_rays, dtype=np.bool_) if rays is None else rays
        ends = np.where(self.hit, self.free_ends() + 1, self.ray_ptr[1:]) if self.past_readings else self.ray_ptr[1:]
        _add_observations(self.ray_ptr, self.ray_cells, ends, rays, sign, out)
        return out

    def free_ends(self) -> np.ndarray:
        """(F,) int64: each ray's first edge past its free space: a hit ray's reading edge (its last, unless
        traced past the readings: then the one of the reading's cell), a no-return ray's end."""
        ends = self.ray_ptr[1:]
        return np.where(self.hit, ends - 1 - self.ray_past.astype(np.int64), ends)

    def degree(self) -> np.ndarray:
        """(N,) int32: how many edges touch each cell (np.bincount would take an int64 copy of the edges)."""
        out = np.zeros(self.grid.n_cells, dtype=np.int32)
        _count_edges(self.ray_cells, out)
        return out

    @property
    def ray_scan(self) -> np.ndarray:
        """(F,) scan index of every ray."""
        return np.repeat(np.arange(self.n_scans, dtype=np.int32), np.diff(self.scan_ptr))

    def of_scans(self, scans: np.ndarray) -> RayGraph:
        """The graph of the rays of `scans` (ascending scan indices) alone, on the same grid: those rays edge for
        edge, in the same order, as tracing those scans alone would give them."""
        scans = np.asarray(scans, dtype=np.int64)
        first, after = self.scan_ptr[scans], self.scan_ptr[scans + 1]
        rays = _concatenated_ranges(first, after)
        edges = _concatenated_ranges(self.ray_ptr[first], self.ray_ptr[after])
        ray_ptr = np.zeros(rays.size + 1, dtype=np.int64)
        np.cumsum(self.ray_ptr[rays + 1] - self.ray_ptr[rays], out=ray_ptr[1:])
        scan_ptr = np.zeros(scans.size + 1, dtype=np.int64)
        np.cumsum(after - first, out=scan_ptr[1:])
        return RayGraph(grid=self.grid, ray_ptr=ray_ptr, ray_cells=self.ray_cells[edges],
                        ray_dist=self.ray_dist[edges], dist_scale=self.dist_scale, hit=self.hit[rays],
                        ray_range=self.ray_range[rays], scan_ptr=scan_ptr, max_range=self.max_range,
                        ray_chord=self.ray_chord[edges], ray_past=self.ray_past[rays], overshoot=self.overshoot)

    @property
    def last_cells(self) -> np.ndarray:
        """(F,) flat index of the last cell of every ray."""
        return self.ray_cells[self.ray_ptr[1:] - 1]

    def nbytes(self) -> int:
        """Bytes of the whole structure, the transpose included (built if need be)."""
        fixed = sum(getattr(self, k).nbytes for k in ("ray_ptr", "ray_cells", "ray_dist", "ray_chord", "hit",
                                                      "ray_range", "ray_past", "scan_ptr"))
        return fixed + sum(a.nbytes for a in self.transpose())

    def bytes_per_edge(self) -> float:
        return self.nbytes() / max(1, self.n_edges)


def _concatenated_ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(sum of ends - starts,) int64: the indices start..end-1 of each range, one range after another."""
    counts = ends - starts
    offsets = np.cumsum(counts) - counts
    return np.repeat(starts - offsets, counts) + np.arange(int(counts.sum()), dtype=np.int64)


@njit(cache=True)
def _add_observations(ray_ptr, ray_cells, ends, rays, sign, out):
    for f in range(ray_ptr.shape[0] - 1):
        if rays[f]:
            for e in range(ray_ptr[f], ends[f]):
                out[ray_cells[e]] += sign


@njit(cache=True)
def _count_edges(ray_cells, out):
    for e in range(ray_cells.shape[0]):
        out[ray_cells[e]] += 1


TAIL_SHARE = 0.2  # see RayGraph.rays_through: beyond this the whole transpose is built anew


@njit(cache=True, parallel=True)
def _hash_rays(ray_ptr, ray_cells, out):
    for f in prange(ray_ptr.shape[0] - 1):
        h = np.uint64(14695981039346656037)
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            h = (h ^ np.uint64(np.uint32(ray_cells[e]))) * np.uint64(1099511628211)
        out[f] = h


@njit(cache=True, inline="always")
def _visit_part(ray_cells, starts, offsets, lo, hi, scatter, at, cell_edges):
    """Edges lo..hi-1 of the ranges taken one after another (offsets: where each range starts in that
    list): at[cell] += 1 for each (count), or each written at cell_edges[at[cell]] and at[cell] += 1."""
    i = np.searchsorted(offsets, lo, side="right") - 1
    k = lo
    while k < hi:
        e0 = starts[i] + (k - offsets[i])
        e1 = starts[i] + (min(hi, offsets[i + 1]) - offsets[i])
        for e in range(e0, e1):
            c = ray_cells[e]
            if scatter:
                cell_edges[at[c]] = e
            at[c] += 1
        k = offsets[i + 1]
        i += 1


@njit(cache=True, parallel=True)
def _transpose_ranges(ray_cells, starts, ends, cell_ptr, cell_edges, at):
    """Counting sort by cell of the edges in [starts[i], ends[i]) (the variable side of the factor graph):
    cell c's edges, by their index in ray_cells, are cell_edges[cell_ptr[c]:cell_ptr[c + 1]], in order.

    On every core: the edges are cut into n_parts = at.shape[0] runs, each counted, then written, by one
    thread (at: (n_parts, N) scratch), run p's edges of a cell after run p-1's. The result is the one-run
    sort's whatever n_parts."""
    n_cells = cell_ptr.shape[0] - 1
    n_parts = at.shape[0]
    offsets = np.zeros(starts.shape[0] + 1, dtype=np.int64)
    for i in range(starts.shape[0]):
        offsets[i + 1] = offsets[i] + ends[i] - starts[i]
    total = offsets[-1]
    at[:] = 0
    for p in prange(n_parts):
        _visit_part(ray_cells, starts, offsets, total * p // n_parts, total * (p + 1) // n_parts, False, at[p],
                    cell_edges)
    cell_ptr[0] = 0
    for c in range(n_cells):  # cell_ptr, and where each run's edges of the cell go
        base = cell_ptr[c]
        for p in range(n_parts):
            k = at[p, c]
            at[p, c] = base
            base += k
        cell_ptr[c + 1] = base
    for p in prange(n_parts):
        _visit_part(ray_cells, starts, offsets, total * p // n_parts, total * (p + 1) // n_parts, True, at[p],
                    cell_edges)


def transpose_ranges(ray_cells, starts, ends, cell_ptr, cell_edges, workspace: Workspace | None = None) -> None:
    """`_transpose_ranges` on every core (cell_ptr: (N+1,) int64, cell_edges: as many as the ranges' edges),
    in as many parts as threads while each part has at least as many edges as there are cells (its
    scratch is a count per cell: a few edges on a big grid take one part)."""
    n_cells = cell_ptr.shape[0] - 1
    n_parts = max(1, min(numba.get_num_threads(), cell_edges.shape[0] // max(1, n_cells)))
    _transpose_ranges(ray_cells, np.ascontiguousarray(starts, dtype=np.int64),
                      np.ascontiguousarray(ends, dtype=np.int64), cell_ptr, cell_edges,
                      empty(workspace, "transpose:at", (n_parts, n_cells), np.int32))


@njit(cache=True, parallel=True)
def _mark_rays_with_flagged(ray_ptr, ray_cells, flagged, blocks, marks):
    """marks[f] = 1 for every ray f with a cell that `flagged` marks, in ray blocks on every core."""
    for b in prange(blocks.shape[0] - 1):
        for f in range(blocks[b], blocks[b + 1]):
            if marks[f]:
                continue
            for e in range(ray_ptr[f], ray_ptr[f + 1]):
                if flagged[ray_cells[e]]:
                    marks[f] = 1
                    break


def reserve_transpose(workspace: Workspace, n_edges: int, n_cells: int) -> None:
    """Room in `workspace` for the whole transpose of a graph of n_edges edges over n_cells cells, made there
    by a graph that carries the workspace (RayGraph._workspace)."""
    workspace.reserve("transpose:cell_edges", n_edges, np.int32)
    workspace.reserve("transpose:cell_ptr", n_cells + 1, np.int64)


