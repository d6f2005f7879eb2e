"""The distributed solve: scans in, the map out, its graph only ever in pieces on the workers.

    map_on_cluster(client, scans, config, *, grid=None, callback=None) -> DistributedMap

`client` is a `dask.distributed.Client`; `config` a `MappingConfig` whose model is the one to map with
(calibrate first, as `slam-ogm map` does: `map_on_cluster` fits nothing). One tile a worker:

1. the scans are scattered to every worker; each plans a share of them and counts the planned edges by the
   row their rays end in; the client cuts the rows into strips of equal edges (`partition`);
2. each worker traces its strip's rays into its own graph (`tile.Tile`, a dask actor);
3. the client finds the shared cells from the cells each tile touches (`exchange.Exchange`);
4. the method runs: each iteration every tile updates its factors from the cell totals and sums its
   messages per cell; the shared cells' partial sums are added in tile order and sent back.

The client holds the scans, a few arrays of the shared cells and, at the end, the map. The energy and the
stop rule are those of one process: every tile sums its rays' energies, the client adds the tiles' sums and
feeds one `solvers.base.Tracer`. The flooding driver below follows `solvers.bp.solve` step for step (the
warm max-product sweeps of BP-sum, the energy of the labels each sweep read, stamped one sweep late, the
best labels of BP-max, the final labels of BP-sum's marginals); a change there must be made here too, and
tests/test_distributed.py compares the two.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.errors import UserError
from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..mapping.config import MappingConfig
from ..mapping.pipeline import grid_for
from ..mapping.solve import scale_probabilities
from ..model.tables import tables_pay_for
from ..solvers import get_method
from ..solvers.base import Callback, Result, Stop, Tracer
from ..solvers.bp import BPOptions, belief_marginals
from ..solvers.dd import WARM_START_OPTIONS, DDLoop, DDOptions, dd_primal, warm_start_stop
from ..solvers.ism import ISMOptions, occupancy_of
from ..solvers.shadows import ShadowTally
from .exchange import Exchange
from .methods import check_distributable
from .partition import Tiling, TraceSettings, cut_strips, planned_edges_by_row, scan_share
from .tile import Tile
from .worker import numba_as_environment_says

# Seconds a worker may take to answer one call (a tile's tracing, one sweep) before the solve fails with
# one line naming it, rather than waiting on a lost worker forever.
CALL_TIMEOUT = 600.0

@dataclass
class DistributedMap:
    """What `map_on_cluster` gives: the map and what made it, without the graph (no process holds it)."""

    grid: GridSpec
    result: Result
    observed: np.ndarray            # (N,) bool, as RayGraph.observed of the whole graph
    tiling: Tiling
    workers: list[str]              # the worker of each tile
    tile_sizes: list[tuple[int, int, int]] = field(default_factory=list)  # (rays, edges, cells) per tile
    shared_cells: int = 0

    @property
    def n_rays(self) -> int:
        return sum(s[0] for s in self.tile_sizes)

    @property
    def n_edges(self) -> int:
        return sum(s[1] for s in self.tile_sizes)

    def record(self) -> dict:
        """What a map's record says of how it was solved."""
        return {"tiling": self.tiling.to_dict(), "workers": list(self.workers), "shared_cells": self.shared_cells,
                "tiles": [dict(zip(("rays", "edges", "cells"), s)) for s in self.tile_sizes]}


class _Tiles:
    """The tiles' actors, called together: each call returns every tile's answer, in tile order.

    A tile's state (its graph, messages or multipliers) lives in its worker's memory alone: a worker lost
    mid-solve ends the solve with one line naming it, and no map is written (a tile restarted elsewhere from
    the other tiles' totals would give another map than one process's, so none is made up)."""

    def __init__(self, actors: list, workers: list[str], timeout: float, client=None):
        self.actors, self.workers, self.timeout, self.client = actors, workers, timeout, client

    def call(self, method: str, *per_tile_args, **same_kwargs) -> list:
        """actor.method(*args of tile t, **same_kwargs) on every tile t; per_tile_args: one list per argument."""
        futures = [getattr(actor, method)(*(a[t] for a in per_tile_args), **same_kwargs)
                   for t, actor in enumerate(self.actors)]
        return [self._answer(t, f, method) for t, f in enumerate(futures)]

    def _answer(self, tile: int, future, method: str):
        try:
            return future.result(timeout=self.timeout)
        except TimeoutError:
            raise UserError(f"worker {self.workers[tile]} did not answer tile {tile}'s {method} within "
                            f"{self.timeout:g} s") from None
        except Exception as e:
            if not self._lost(tile, e):
                raise  # the tile's own error, on a live worker: not the cluster's
            raise UserError(f"worker {self.workers[tile]} was lost during tile {tile}'s {method} "
                            f"({type(e).__name__}: {str(e)[:120]}); its tile's state went with it, "
                            "no map written: run again") from None

    def _lost(self, tile: int, error: Exception) -> bool:
        """Whether `error` of a call to tile's actor is its worker's loss: the connection failed, or the
        scheduler no longer knows the worker."""
        if isinstance(error, OSError):  # dask's "Unable to contact Actor's worker", CommClosedError
            return True
        try:
            return self.client is not None and self.workers[tile] not in self.client.scheduler_info()["workers"]
        except Exception:  # the scheduler is gone too
            return True


def map_on_cluster(client, scans: LaserScans, config: MappingConfig, *, grid: GridSpec | None = None,
                   callback: Callback = None, timeout: float = CALL_TIMEOUT, on_exchange=None) -> DistributedMap:
    """`config.method` on `scans` across the workers of `client`, one tile a worker (see the module);
    `on_exchange(bytes)` after each reduction of the shared cells (a progress bar's)."""
    method = get_method(config.method)
    options = config.solver_options()
    check_distributable(config.method, options)
    grid = grid_for(scans, config) if grid is None else grid
    workers = sorted(client.scheduler_info()["workers"])
    if not workers:
        raise UserError("the Dask cluster has no worker (started a scheduler without 'dask worker ADDRESS'?)")
    settings = TraceSettings.of(scans, config)
    scattered = client.scatter(scans, broadcast=True)
    counts = _gathered(client, [client.submit(_planned_edges_on_worker, scattered, grid, settings,
                                              scan_share(scans.n_scans, i, len(workers)), workers=[w], pure=False)
                                for i, w in enumerate(workers)], workers, "planning of the partition", timeout)
    per_row = np.sum([c[0] for c in counts], axis=0)  # integers: any order gives the same counts
    tiling = cut_strips(per_row, len(workers), max(c[1] for c in counts))
    workers = workers[:tiling.n_tiles]
    actors = _gathered(client, [client.submit(Tile, scattered, grid, settings, tiling.rows(t), tiling.dist_scale,
                                              workers=[w], actor=True, pure=False) for t, w in enumerate(workers)],
                       workers, "tracing of its tile", timeout)
    tiles = _Tiles(actors, workers, timeout, client)
    sizes = tiles.call("sizes")
    if sum(s[0] for s in sizes) == 0:
        raise UserError(f"no beam of {scans.name or 'the scans'} crosses the grid (origin {grid.origin}, "
                        f"{grid.nx} x {grid.ny} cells of {grid.resolution} m): is it the right grid?")
    cells = tiles.call("cells")
    exchange = Exchange(cells, grid.n_cells, on_exchange)
    tiles.call("share", exchange.local)
    tiles.call("compile", solver=config.method, model=config.model, options=options)  # outside the budget
    tables = tables_pay_for(sum(s[0] for s in sizes), sum(s[1] for s in sizes), config.model)
    if config.method == "ism":
        result = _ism(tiles, exchange, cells, grid, config.model, options, config, callback)
    elif config.method == "dd":
        result = _dd(tiles, exchange, cells, grid, config.model, options, config.stop(), callback, tables)
    else:
        result = _bp_flood(tiles, exchange, cells, grid, config.model, options, config.stop(), callback, tables)
        beliefs = result.info.pop("beliefs")
        scale = config.calibration.get("belief_scale_per_ray")
        if scale:
            scale_probabilities(result, beliefs, scale, sum(s[0] for s in sizes))
    if config.fill_shadows and method.forward_model:
        result.labels = _filled_shadows(tiles, cells, result.labels)
    scale = config.calibration.get("conditional_scale_per_ray")
    if config.method == "dd" and scale:  # as mapping.solve gives a map without beliefs its probabilities
        beliefs = _cell_sums(cells, tiles.call("conditional_beliefs", [result.labels[c] for c in cells],
                                               model=config.model), grid.n_cells)
        scale_probabilities(result, beliefs, scale, sum(s[0] for s in sizes), "conditional beliefs of the labels")
    observed = np.zeros(grid.n_cells, dtype=np.bool_)
    for c, seen in zip(cells, tiles.call("observed")):
        observed[c] |= seen
    result.info.update({"workers": len(workers), "shared_cells": exchange.n_shared})
    return DistributedMap(grid=grid, result=result, observed=observed, tiling=tiling, workers=workers,
                          tile_sizes=[tuple(s) for s in sizes], shared_cells=exchange.n_shared)


def _planned_edges_on_worker(*args):
    """`partition.planned_edges_by_row` as a worker's first task: its numba set by its environment first."""
    numba_as_environment_says()
    return planned_edges_by_row(*args)


def _gathered(client, futures: list, workers: list[str], what: str, timeout: float) -> list:
    """The futures' results; a task pinned to a worker that is lost waits for it forever, so one not done within
    `timeout` is one line naming its worker."""
    from dask.distributed import wait  # the module needs no dask until a client is given

    try:
        wait(futures, timeout=timeout)
    except TimeoutError:
        worker = next((w for f, w in zip(futures, workers) if not f.done()), None)
        if worker is None:  # every one finished just after the wait gave up
            return client.gather(futures)
        raise UserError(f"worker {worker} did not finish its {what} within {timeout:g} s (lost?)") from None
    return client.gather(futures)


def _assembled(cells: list[np.ndarray], values: list[np.ndarray], n_cells: int, fill, dtype) -> np.ndarray:
    """(N,) map of the tiles' values of their cells (a shared cell's are the same on every tile)."""
    out = np.full(n_cells, fill, dtype=dtype)
    for c, v in zip(cells, values):
        out[c] = v
    return out


def _cell_sums(cells: list[np.ndarray], values: list[np.ndarray], n_cells: int) -> np.ndarray:
    """(N,) float64 the tiles' per-cell sums added, tile 0 first (a shared cell's terms grouped by tile)."""
    out = np.zeros(n_cells)
    for c, v in zip(cells, values):
        out[c] += v  # a tile's cells are distinct
    return out


def _energy(tiles: _Tiles, cells: list[np.ndarray], model, labels: np.ndarray) -> float:
    """The forward-model energy of a map's labels: every tile's rays' sum, added in tile order."""
    return sum(tiles.call("energy", [labels[c] for c in cells], model=model))


def _filled_shadows(tiles: _Tiles, cells: list[np.ndarray], labels: np.ndarray) -> np.ndarray:
    """`solvers.shadows.fill_shadows` of the whole graph: its per-cell counts are sums of the tiles' counts."""
    tally = ShadowTally(labels.size)
    for c, counts in zip(cells, tiles.call("shadow_counts", [labels[c] for c in cells])):
        for name, count in zip(ShadowTally.CELL_COUNTS, counts):
            getattr(tally, name)[c] += count
    return tally.filled(labels)


def _ism(tiles, exchange, cells, grid, model, options: ISMOptions, config, callback) -> Result:
    """The ISM across tiles: each tile's own cells from its pass, the shared ones replayed in ray order."""
    tracer = Tracer(config.stop(), options, callback=callback)
    answers = tiles.call("ism", options=options)
    logodds = _assembled(cells, [a[0] for a in answers], grid.n_cells, options.logodds()[4], np.float32)
    logodds[exchange.cells] = exchange.replay_ism([a[1:] for a in answers], options)
    labels, prob = occupancy_of(logodds)
    e = _energy(tiles, cells, model, labels)
    tracer.record(1, e)
    return Result(method="ism", labels=labels, energy=e, marginals=prob, trace=tracer.array(),
                  info={"options": options.to_dict(), "stopped_by": "one pass",
                        "exchanged_bytes": [exchange.bytes_last]})


def _bp_flood(tiles, exchange, cells, grid, model, options: BPOptions, stop: Stop, callback, tables: bool) -> Result:
    """BP's flooding schedule across tiles, as `solvers.bp.solve` runs it in one process (see the module)."""
    tiles.call("start_bp", model=model, options=options, tables=tables)
    tracer = Tracer(stop, options, callback=callback)  # as in one process: after the energies' tables
    soft = options.semiring == "sum"
    warm = options.warm_sweeps if soft else 0
    totals = exchange.zeros()
    best_energy, keep, go_on = math.inf, False, True
    changes, unsettled_counts, exchanged, sweep_seconds, work_seconds = [], [], [], [], []
    iteration = 0

    def trace(at: int, e: float) -> bool:
        """A trace row; True when its labels are the lowest-energy yet (the tiles are told to keep them)."""
        nonlocal best_energy, go_on
        better = e < best_energy
        best_energy = min(best_energy, e)
        go_on = tracer.record(at, e) and go_on
        return better

    while True:
        iteration += 1
        sweep_soft = soft and iteration > warm
        started = time.perf_counter()
        answers = tiles.call("sweep", totals, soft=sweep_soft, keep_read_labels=keep)
        keep = False
        totals = exchange.reduce([a[0] for a in answers])
        exchanged.append(exchange.bytes_last)
        # the slowest tile's work against the sweep's wall time: the rest is the exchange and the calls' overhead
        sweep_seconds.append(time.perf_counter() - started)
        work_seconds.append(max(a[4] for a in answers))
        change, unsettled = max(a[1] for a in answers), sum(a[2] for a in answers)
        changes.append(change)
        unsettled_counts.append(unsettled)
        if iteration > 1 and (iteration - 1) % options.energy_every == 0:
            keep = trace(iteration - 1, sum(a[3] for a in answers))
        converged = unsettled == 0 and sweep_soft == soft
        if unsettled == 0 and not converged:
            warm = iteration  # max-product settled: on to sum-product
        if converged:
            tracer.stopped_by = tracer.stopped_by or "messages settled"
        if converged or not go_on or tracer.out_of_budget(iteration):
            break
    final_energy = sum(tiles.call("finish", totals, keep_read_labels=keep))
    final_is_best = trace(iteration, final_energy)
    outcome = tiles.call("bp_outcome", best=not (soft or final_is_best))
    labels = _assembled(cells, [o[0] for o in outcome], grid.n_cells, 0, np.uint8)
    beliefs = _assembled(cells, [o[1] for o in outcome], grid.n_cells, 0.0, np.float64)
    marginals = belief_marginals(beliefs)
    energy = best_energy
    if soft:
        final_labels = (marginals > 0.5).astype(np.uint8)  # b = -1e-9 rounds to 0.5: the marginal decides
        energy = final_energy if np.array_equal(final_labels, labels) else _energy(tiles, cells, model, final_labels)
        labels = final_labels
    return Result(method=f"bp-{options.semiring}", labels=labels, energy=float(energy), marginals=marginals,
                  trace=tracer.array(),
                  info={"semiring": options.semiring, "schedule": options.schedule, "damping": options.damping,
                        "probabilities": "marginals" if soft else "max-marginals of the final beliefs",
                        "iterations": iteration, "converged": converged,
                        "stopped_by": tracer.stopped_by or "max_iters", "max_change": np.array(changes),
                        "unsettled": np.array(unsettled_counts), "exchanged_bytes": exchanged,
                        "sweep_seconds": sweep_seconds, "slowest_tile_seconds": work_seconds, "beliefs": beliefs})


class _TiledDD(DDLoop):
    """`solvers.dd`'s loop over tiles: each pass every tile steps its multipliers, solves its slaves and tallies
    them per cell; the shared cells' tallies (votes, multipliers, min-marginals) are added in tile order, their
    primal counted here, the other cells' by the one tile touching them."""

    def __init__(self, tiles: _Tiles, exchange: Exchange, options: DDOptions, tracer: Tracer,
                 shared_degree: np.ndarray, best_energy: float):
        self.tiles, self.exchange, self.shared_degree = tiles, exchange, shared_degree
        self.use_mm = options.primal == "minmarginal"
        self.totals = [np.zeros((s.size, 3)) for s in exchange.slots]
        self.shared_labels = np.zeros(exchange.n_shared, dtype=np.uint8)
        self.keep = False  # the labels the tiles hold are the best yet: they keep them on their next call
        self.exchanged, self.sweep_seconds, self.work_seconds = [], [], []
        super().__init__(options, tracer, best_energy)

    def _kept(self) -> bool:
        keep, self.keep = self.keep, False
        return keep

    def _pass(self, alpha_t: float) -> tuple[float, float]:
        started = time.perf_counter()
        answers = self.tiles.call("dd_pass", self.totals, alpha=alpha_t, keep=self._kept())
        self.totals = self.exchange.reduce([a[0] for a in answers])
        self.exchanged.append(self.exchange.bytes_last)
        self.sweep_seconds.append(time.perf_counter() - started)
        self.work_seconds.append(max(a[4] for a in answers))
        self.own = [a[3] for a in answers]
        return sum(a[1] for a in answers), sum(a[2] for a in answers)

    def _primal(self) -> tuple[int, float, float]:
        shared = dd_primal(np.ascontiguousarray(self.exchange.total), self.shared_degree, self.use_mm,
                           self.shared_labels)
        parts = [shared] + self.own
        return sum(p[0] for p in parts), sum(p[1] for p in parts), sum(p[2] for p in parts)

    def _primal_energy(self) -> float:
        return sum(self.tiles.call("dd_energy", self.totals, keep=self._kept()))

    def _keep_labels(self) -> None:
        self.keep = True


def _dd(tiles, exchange, cells, grid, model, options: DDOptions, stop: Stop, callback, tables: bool) -> Result:
    """Subgradient DD across tiles, `solvers.dd`'s loop (`DDLoop`) with each pass split by tile; a BP-max warm
    start is the distributed BP-max's, its time on DD's clock as in one process."""
    tile_degree = exchange.reduce(tiles.call("degrees"))  # integers: exact in any order
    shared_degree = exchange.total
    tracer = Tracer(stop, options, callback=callback)
    best_energy = math.inf
    if options.warm_start == "bp-max":  # as solvers.dd._bp_warm_start, across the tiles
        warm = _bp_flood(tiles, exchange, cells, grid, model, WARM_START_OPTIONS,
                         warm_start_stop(tracer, options.warm_iters), None, tables)
        tiles.call("start_dd", tile_degree, model=model, options=options, tables=tables)
        tiles.call("first_primal", [warm.labels[c] for c in cells])
        tracer.record(0, warm.energy)
        best_energy = float(warm.energy)
    else:
        tiles.call("start_dd", tile_degree, model=model, options=options, tables=tables)
    run = _TiledDD(tiles, exchange, options, tracer, shared_degree, best_energy)
    run.iterate()
    labels = _assembled(cells, tiles.call("dd_outcome", keep=run._kept()), grid.n_cells, 0, np.uint8)
    result = run.result_of(labels, None)
    result.info.update({"exchanged_bytes": run.exchanged, "sweep_seconds": run.sweep_seconds,
                        "slowest_tile_seconds": run.work_seconds})
    return result
