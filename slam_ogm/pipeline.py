"""The mapping stage: scans with poses -> ray graph -> solver -> result. No I/O here."""

from __future__ import annotations

import inspect
import logging
import time
from dataclasses import dataclass


from .config import MappingConfig
from .errors import UserError
from .factors import fill_shadows
from .grid import GridSpec, check_cell_budget
from .raytrace import RayGraph, trace_rays
from .scans import LaserScans
from .solvers import get_solver
from .solvers.base import Result

log = logging.getLogger(__name__)


def build_graph(scans: LaserScans, config: MappingConfig, grid: GridSpec | None = None) -> RayGraph:
    """Trace the scans into the shared CSR graph, on `grid` or on one sized to fit them."""
    if grid is None:
        grid = GridSpec.from_scans(scans, config.resolution, margin=config.margin, usable_range=config.usable_range,
                                   max_cells=config.max_cells)
    else:
        check_cell_budget(grid.nx, grid.ny, grid.resolution, config.max_cells)
    graph = trace_rays(scans, grid, usable_range=config.usable_range, min_chord=config.min_chord)
    if graph.n_rays == 0:
        raise UserError(f"no beam of {scans.name or 'the scans'} crosses the grid (origin {grid.origin}, "
                        f"{grid.nx} x {grid.ny} cells of {grid.resolution} m): is it the right grid?")
    return graph


def run_solver(graph: RayGraph, config: MappingConfig, *, callback=None, **extra) -> Result:
    """Run `config.method` on `graph` with the shared signature; options the solver lacks are an error."""
    solve = get_solver(config.method)
    options = {**model_defaults(config.method, config.model, config.options), **config.options}
    kwargs = dict(max_seconds=config.max_seconds, seed=config.seed, callback=callback, **options, **extra)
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
    result = solve(graph, config.model, **kwargs)
    if config.fill_shadows and config.method != "ism":
        result.labels = fill_shadows(graph, result.labels)  # energy-neutral: Result.energy still holds
    return result


def model_defaults(method: str, model, options: dict) -> dict:
    """Solver options that depend on the model's energy scale.

    DD's constant step of 50 suits PCSM's energies (1 / 900 / 1000); the beam model's are
    log-likelihoods a few units apart, where that step overshoots by two orders of magnitude
    and a Polyak step (scaled by the measured gap) converges instead. Measured on the built-in
    cave (0.05 m, 8 CPU s): beam DD F1 0.815 with step 50, 0.876 with 1.0, 0.915 with Polyak.
    A step size the user chose (alpha) keeps the constant rule.
    """
    if method == "dd" and model.kind == "beam" and not {"step", "alpha"} & set(options):
        return {"step": "polyak"}
    return {}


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
