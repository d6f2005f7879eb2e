"""The mapping stage: scans with poses -> ray graph -> solver -> result. No I/O here."""

from __future__ import annotations

import inspect
import logging
import time
from dataclasses import dataclass


from .config import MappingConfig
from .errors import UserError
from .grid import GridSpec, check_cell_budget
from .raytrace import RayGraph, trace_rays
from .scans import LaserScans
from .solvers import get_solver
from .solvers.base import Result

log = logging.getLogger(__name__)


def build_graph(scans: LaserScans, config: MappingConfig, grid: GridSpec | None = None) -> RayGraph:
    """Trace the scans into the shared CSR graph, on `grid` or on one sized to fit them."""
    if config.usable_range is None and not scans.hit.any():
        raise UserError(f"every one of the {scans.n_rays} readings of {scans.name or 'the scans'} is a no-return "
                        f"(at or beyond max range {scans.max_range:g} m): nothing to map; pass a larger "
                        f"--max-range if they are hits, or --usable-range to map the free space alone")
    reach = config.usable_range_for(scans)
    log.info("usable range %.4g m (%s)", reach, "option" if config.usable_range is not None else
             "1.25 x the range of 99.9 %% of the hits, at most max range")
    if grid is None:
        grid = GridSpec.from_scans(scans, config.resolution, margin=config.margin, usable_range=reach,
                                   max_cells=config.max_cells)
    else:
        check_cell_budget(grid.nx, grid.ny, grid.resolution, config.max_cells)
    graph = trace_rays(scans, grid, usable_range=reach)
    if graph.n_rays == 0:
        raise UserError(f"no beam of {scans.name or 'the scans'} crosses the grid (origin {grid.origin}, "
                        f"{grid.nx} x {grid.ny} cells of {grid.resolution} m): is it the right grid?")
    return graph


def run_solver(graph: RayGraph, config: MappingConfig, *, callback=None, **extra) -> Result:
    """Run `config.method` on `graph` with the shared signature; options the solver lacks are an error."""
    solve = get_solver(config.method)
    kwargs = dict(max_seconds=config.max_seconds, seed=config.seed, callback=callback, **config.options, **extra)
    if config.max_iters is not None:
        kwargs["max_iters"] = config.max_iters
    if config.gap_tol > 0:
        kwargs["gap_tol"] = config.gap_tol
    accepted = _accepted_options(solve)
    if accepted is not None:
        for k in sorted(k for k in kwargs if k not in accepted):
            if k in config.options:
                raise UserError(f"option {k!r} does not apply to method {config.method}")
            if k == "gap_tol":
                log.warning("%s has no bound: --gap is ignored", config.method)
            kwargs.pop(k)
    return solve(graph, config.model, **kwargs)


def _accepted_options(solve) -> set[str] | None:
    target = getattr(solve, "__wrapped_solve__", solve)
    params = inspect.signature(target).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return None
    return set(params)


@dataclass
class MapOutput:
    graph: RayGraph
    result: Result
    trace_seconds: float
    solve_seconds: float


def map_scans(scans: LaserScans, config: MappingConfig, *, grid: GridSpec | None = None, callback=None) -> MapOutput:
    """Scans (with poses) in, map out: the whole mapping stage as one call."""
    t0 = time.perf_counter()
    graph = build_graph(scans, config, grid)
    t1 = time.perf_counter()
    log.info("traced %d rays into %d edges over %d x %d cells in %.2f s", graph.n_rays, graph.n_edges,
             graph.grid.ny, graph.grid.nx, t1 - t0)
    result = run_solver(graph, config, callback=callback)
    return MapOutput(graph=graph, result=result, trace_seconds=t1 - t0, solve_seconds=time.perf_counter() - t1)
