"""The worker side: one tile's rays traced into a CSR graph of their own, and the solvers' kernels run on it.

A `Tile` lives on one worker (a dask actor) for the whole solve. It plans every beam of the scans (one pass,
no edges), keeps the rays whose end cell lies in its strip of rows and traces only those, with the whole
graph's dist_scale, so each of its rays is edge for edge the ray the one-process graph holds.

Its graph is compacted: the cells its rays touch are renumbered 0..n-1 in the order of their global index
(`cells`), so its beliefs, labels and tallies are sized by what it touches, not by the grid. The kernels
only index cells through ray_cells, and the sensor model reads nothing of the grid but its resolution, so
the compacted graph's "grid" is one row of n cells of the true resolution.

Shared cells, touched by the rays of other tiles too, are given by the client (`share`) as local indices in
the order of the exchange's slots; the tile sends its partial sums there and takes the totals back.
"""

from __future__ import annotations

import dataclasses
import time

import numba
import numpy as np

from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..graph.parallel import ray_blocks
from ..graph.raygraph import RayGraph
from ..graph.tracing import plan_segments, trace_rays
from ..mapping.probability import conditional_beliefs
from ..model.factors import labels_energy, max_ray_length
from ..model.tables import energy, graph_args
from ..solvers.bp import BPOptions, Flood
from ..solvers.dd import DDOptions, dd_iteration, dd_primal, next_shift
from ..solvers.ism import ISMOptions, ism_update
from ..solvers.shadows import ShadowTally
from ..solvers.warmup import compile_kernels
from .partition import TraceSettings, end_rows
from .worker import numba_as_environment_says


def owned_scans(scans: LaserScans, grid: GridSpec, settings: TraceSettings, rows: tuple[int, int]):
    """(the scans with every beam but the tile's marked invalid, (F_tile,) int64 global key of each of its
    rays: its index among the valid beams, which orders the tile's rays as the whole graph orders them)."""
    seg, counts, _, _, _ = plan_segments(scans, grid, settings.usable_range, overshoot=settings.overshoot)
    row = end_rows(seg, grid.ny)
    owned = (counts > 0) & (row >= rows[0]) & (row < rows[1])
    beams = np.flatnonzero(scans.valid.reshape(-1))[owned]  # rows of the plan are the valid beams in scan order
    keep = np.zeros(scans.valid.size, dtype=np.bool_)
    keep[beams] = True
    ranges = np.where(keep.reshape(scans.valid.shape), scans.ranges, np.nan)
    mine = LaserScans(poses=scans.poses, ranges=ranges, angles=scans.angles, max_range=scans.max_range,
                      min_range=scans.min_range, name=scans.name, _derived=True)
    return mine, np.flatnonzero(owned).astype(np.int64)


# Edges renumbered at a time: the renumbering's temporaries stay this small, not edge-sized.
RENUMBER_CHUNK = 1 << 22


def compacted(graph: RayGraph) -> tuple[RayGraph, np.ndarray]:
    """(graph over only the cells it touches, renumbered in global order; (n,) int64 their global indices).
    `graph`'s ray_cells are renumbered in place (the tile's freshly traced graph, used by nothing else): a copy
    and its int64 temporary cost 12 bytes an edge at the tile's peak."""
    touched = np.zeros(graph.n_cells, dtype=np.bool_)
    touched[graph.ray_cells] = True
    cells = np.flatnonzero(touched)
    local = (np.cumsum(touched, dtype=np.int64) - 1).astype(np.int32)
    ray_cells = graph.ray_cells
    for lo in range(0, ray_cells.size, RENUMBER_CHUNK):
        part = ray_cells[lo:lo + RENUMBER_CHUNK]
        part[:] = local[part]
    grid = GridSpec(origin=graph.grid.origin, resolution=graph.grid.resolution, shape=(1, max(1, cells.size)))
    return dataclasses.replace(graph, grid=grid, ray_cells=ray_cells), cells


class Tile:
    """One tile's graph and solver state, on one worker (see the module's docstring)."""

    def __init__(self, scans: LaserScans, grid: GridSpec, settings: TraceSettings, rows: tuple[int, int],
                 dist_scale: float):
        numba_as_environment_says()
        mine, self.ray_keys = owned_scans(scans, grid, settings, rows)
        whole = trace_rays(mine, grid, usable_range=settings.usable_range, dist_scale=dist_scale,
                           min_chord=settings.min_chord, overshoot=settings.overshoot)
        self.graph, self.global_cells = compacted(whole)
        self.shared = np.zeros(0, dtype=np.int64)
        self.flood = None

    # ------------------------------------------------------------------ layout

    def cells(self) -> np.ndarray:
        """(n,) int64 global indices of the cells the tile's rays touch, ascending."""
        return self.global_cells

    def sizes(self) -> tuple[int, int, int]:
        """(rays, edges, cells touched)."""
        return self.graph.n_rays, self.graph.n_edges, int(self.global_cells.size)

    def compile(self, solver: str, model, options) -> float:
        """`solvers.warmup.compile_kernels` in this worker's process, before the solve's budget starts, as one
        process compiles (or loads from numba's cache) its kernels before its own; CPU seconds it took."""
        return compile_kernels(solver, model, options)

    def share(self, shared_local: np.ndarray) -> None:
        """The local indices of the tile's shared cells, in the order of the exchange's slots."""
        self.shared = np.ascontiguousarray(shared_local, dtype=np.int64)

    def observed(self) -> np.ndarray:
        """(n,) bool `RayGraph.observed` of the tile's cells (a cell is observed when any tile's ray sees it)."""
        return self.graph.observed

    def energy(self, labels: np.ndarray, model) -> float:
        """sum of the tile's rays' energies under `labels` (its cells' labels, local order)."""
        return energy(self.graph, model, labels)

    def conditional_beliefs(self, labels: np.ndarray, model) -> np.ndarray:
        """`mapping.probability.conditional_beliefs` of the tile's rays under `labels` (local order): per cell
        a sum over its rays, which the client adds up over the tiles."""
        return conditional_beliefs(self.graph, model, labels)

    def shadow_counts(self, labels: np.ndarray) -> tuple[np.ndarray, ...]:
        """`solvers.shadows.ShadowTally`'s per-cell counts of the tile's rays under `labels` (local order)."""
        tally = ShadowTally(self.graph.n_cells)
        tally.count(self.graph, np.arange(self.graph.n_rays), labels, np.empty(self.graph.n_rays, np.int32), 1)
        return tuple(getattr(tally, name) for name in ShadowTally.CELL_COUNTS)

    # ------------------------------------------------------------------ the ISM

    def ism(self, options: ISMOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(the ISM's log-odds of the tile's cells, which are final on the cells no other tile touches; and the
        updates of its shared cells, for the exchange to apply in the order of the rays: each one's cell as
        its place among the tile's shared cells (`share`'s order), its ray's global key and whether it is a
        return's (else a free pass)).

        The clamp makes a cell's value depend on the order of its updates, so partial sums cannot be added:
        the shared cells' updates are replayed by the exchange in the whole graph's ray order."""
        graph = self.graph
        l_occ, l_free, l_min, l_max, prior = options.logodds()
        logodds = np.full(graph.n_cells, prior, dtype=np.float32)
        free_ends = graph.free_ends()
        ism_update(graph.ray_ptr, graph.ray_cells, graph.hit, free_ends, np.float32(l_occ), np.float32(l_free),
                   np.float32(l_min), np.float32(l_max), logodds, numba.get_num_threads())
        slot_of = np.full(graph.n_cells, -1, dtype=np.int64)
        slot_of[self.shared] = np.arange(self.shared.size)
        edge_ray = np.repeat(np.arange(graph.n_rays), np.diff(graph.ray_ptr))
        at = np.arange(graph.n_edges) - free_ends[edge_ray]  # < 0: a free pass; 0 on a return: the reading
        occupied = (at == 0) & graph.hit[edge_ray]
        updates = ((at < 0) | occupied) & (slot_of[graph.ray_cells] >= 0)
        return (logodds, slot_of[graph.ray_cells[updates]], self.ray_keys[edge_ray[updates]], occupied[updates])

    # ------------------------------------------------------------------ BP, flooding

    def start_bp(self, model, options: BPOptions, tables: bool) -> None:
        """Cold messages; `tables`: whether the ray energies are stored, as the whole graph decides
        (`model.tables.tables_pay_for` of its sizes): each ray then reads its energies as it would there."""
        graph = self.graph
        self.args = graph_args(graph, model, tables=tables)
        self.flood = Flood(graph, self.args, int(max_ray_length(graph.ray_ptr)), options.semiring == "sum",
                           options.damping, options.tol, np.ones(graph.n_rays, dtype=np.uint8),
                           residual=options.schedule == "residual")
        self.msg = np.zeros(graph.n_edges, dtype=np.float32)
        self.beliefs = np.zeros(graph.n_cells, dtype=np.float64)  # the cell sums of cold messages
        self.spare = np.empty_like(self.beliefs)
        self.labels_in = np.zeros(graph.n_cells, dtype=np.uint8)
        self.best_labels = self.labels_in.copy()
        self.final_labels = self.labels_in.copy()

    def _complete(self, shared_totals: np.ndarray, keep_read_labels: bool) -> None:
        """The shared cells' totals into the beliefs (the other cells' are the tile's own sums already);
        keep_read_labels: the labels the last sweep read are the best yet (the client traced them)."""
        if keep_read_labels:
            self.best_labels[:] = self.labels_in
        self.beliefs[self.shared] = shared_totals

    def sweep(self, shared_totals: np.ndarray, soft: bool, keep_read_labels: bool):
        """One flooding sweep of the tile's factors from the beliefs (completed by `shared_totals`): (the
        partial sums of its new messages on the shared cells, largest change, unsettled messages, energy of
        the labels the sweep read, over the tile's rays; wall seconds the tile worked, for the exchange's share
        of a sweep)."""
        started = time.perf_counter()
        self._complete(shared_totals, keep_read_labels)
        np.less(self.beliefs, 0.0, out=self.labels_in.view(np.bool_))
        self.flood.soft = soft
        change, unsettled, energy_read = self.flood.sweep(self.msg, self.beliefs, self.labels_in, self.spare)
        self.beliefs, self.spare = self.spare, self.beliefs
        return self.beliefs[self.shared], change, unsettled, energy_read, time.perf_counter() - started

    def finish(self, shared_totals: np.ndarray, keep_read_labels: bool) -> float:
        """The last sweep's beliefs completed; the energy over the tile's rays of their labels [beliefs < 0]."""
        self._complete(shared_totals, keep_read_labels)
        np.less(self.beliefs, 0.0, out=self.final_labels.view(np.bool_))
        return float(labels_energy(self.args, self.final_labels))

    def bp_outcome(self, best: bool) -> tuple[np.ndarray, np.ndarray]:
        """(labels of the tile's cells: the best traced if `best`, else those of the final beliefs; the final
        beliefs)."""
        return (self.best_labels if best else self.final_labels), self.beliefs

    # ------------------------------------------------------------------ DD

    def degrees(self) -> np.ndarray:
        """(shared,) int32 the tile's edges on each of its shared cells (their degrees are the tiles' sums)."""
        return self.graph.degree()[self.shared]

    def start_dd(self, shared_degree: np.ndarray, model, options: DDOptions, tables: bool) -> None:
        """Multipliers at 0, as one process starts (`solvers.dd._Run`); `shared_degree`: the whole graph's degree
        of the tile's shared cells, which the step's projection and the primal divide by; `tables` as start_bp."""
        graph = self.graph
        self.flood = self.msg = self.beliefs = self.spare = None  # a BP warm start's, done with
        self.args = graph_args(graph, model, tables=tables)
        self.use_mm = options.primal == "minmarginal"
        self.max_len = int(max_ray_length(graph.ray_ptr))
        self.blocks = ray_blocks(graph.ray_ptr)
        self.degree = graph.degree()
        self.degree[self.shared] = shared_degree
        self.inv_deg = np.zeros(graph.n_cells, dtype=np.float64)
        np.divide(1.0, self.degree, out=self.inv_deg, where=self.degree > 0)
        self.own = np.ones(graph.n_cells, dtype=np.bool_)
        self.own[self.shared] = False
        self.own = np.flatnonzero(self.own)
        self.lam = np.zeros(graph.n_edges, dtype=np.float32)
        self.x = np.zeros(graph.n_edges, dtype=np.uint8)
        self.mm = np.zeros(graph.n_edges if self.use_mm else 1, dtype=np.float32)
        self.ray_dual = np.zeros(graph.n_rays)
        self.ray_energy = np.zeros(graph.n_rays)
        self.tally = np.zeros((graph.n_cells, 3))
        self.shift = np.zeros(graph.n_cells)
        self.labels = np.zeros(graph.n_cells, dtype=np.uint8)
        self.scratch = np.zeros(graph.n_cells, dtype=np.uint8)
        self.best_labels = np.zeros(graph.n_cells, dtype=np.uint8)

    def first_primal(self, labels: np.ndarray) -> None:
        """A warm start's labels of the tile's cells (BP-max's): DD's first primal candidate."""
        self.best_labels[:] = labels

    def _complete_tally(self, shared_totals: np.ndarray, keep: bool) -> None:
        """The shared cells' totals into the tallies and the primal labels of every cell from them; `keep`: the
        labels held until now are the best yet (the client traced them)."""
        if keep:
            self.best_labels[:] = self.labels
        self.tally[self.shared] = shared_totals
        dd_primal(self.tally, self.degree, self.use_mm, self.labels)

    def dd_pass(self, shared_totals: np.ndarray, alpha: float, keep: bool):
        """The last pass's tallies completed, the multipliers stepped by `alpha`, one pass of the tile's slaves
        (`solvers.dd.dd_iteration`): (the tallies of the shared cells, the slaves' dual and the energy of the
        labels read, over the tile's rays; dd_primal's (disagreeing, ||subgradient||^2, excess) over the cells
        only this tile touches; wall seconds the tile worked)."""
        started = time.perf_counter()
        self._complete_tally(shared_totals, keep)
        next_shift(self.tally, self.inv_deg, alpha, self.shift)
        dual, energy_read = dd_iteration(self.args, self.graph.ray_cells, self.blocks, self.max_len, alpha,
                                         self.shift, self.labels, self.lam, self.x, self.mm, self.use_mm,
                                         self.ray_dual, self.ray_energy, self.tally)
        own = dd_primal(self.tally[self.own], self.degree[self.own], self.use_mm, self.scratch)
        return self.tally[self.shared], dual, energy_read, own, time.perf_counter() - started

    def dd_energy(self, shared_totals: np.ndarray, keep: bool) -> float:
        """The primal labels of the last pass's completed tallies; their energy over the tile's rays."""
        self._complete_tally(shared_totals, keep)
        return float(labels_energy(self.args, self.labels))

    def dd_outcome(self, keep: bool) -> np.ndarray:
        """The best primal labels of the tile's cells."""
        if keep:
            self.best_labels[:] = self.labels
        return self.best_labels
