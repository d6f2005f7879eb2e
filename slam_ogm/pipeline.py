"""The mapping stage: scans with poses -> ray graph -> solver -> result. No I/O here."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass


from .config import MappingConfig
from .errors import UserError
from .factors import fill_shadows
from .grid import GridSpec, check_cell_budget
from .raytrace import RayGraph, trace_rays
from .scans import LaserScans
from .solvers import get_method
from .solvers.warmup import compile_kernels
from .solvers.base import Result

log = logging.getLogger(__name__)


def grid_for(scans: LaserScans, config: MappingConfig) -> GridSpec:
    """The grid `build_graph` sizes to fit `scans` under `config`."""
    _check_mappable(scans, config)
    return GridSpec.from_scans(scans, config.resolution, margin=config.margin, usable_range=config.usable_range_for(scans),
                               max_cells=config.max_cells)


def _check_mappable(scans: LaserScans, config: MappingConfig) -> None:
    if config.usable_range is None and not scans.hit.any():
        raise UserError(f"every one of the {scans.n_rays} readings of {scans.name or 'the scans'} is a no-return "
                        f"(at or beyond max range {scans.max_range:g} m): nothing to map; pass a larger "
                        f"--max-range if they are hits, or --usable-range to map the free space alone")


def build_graph(scans: LaserScans, config: MappingConfig, grid: GridSpec | None = None) -> RayGraph:
    """Trace the scans into the shared CSR graph, on `grid` or on one sized to fit them, as config.model
    wants them traced (SensorModel.overshoot: the beam model's hit rays go a little past their readings)."""
    _check_mappable(scans, config)
    reach = config.usable_range_for(scans)
    log.info("usable range %.4g m (%s)", reach, "option" if config.usable_range is not None else
             "1.25 x the range of 99.9 %% of the hits, at most max range")
    if grid is None:
        grid = grid_for(scans, config)
    else:
        check_cell_budget(grid.nx, grid.ny, grid.resolution, config.max_cells)
    graph = trace_rays(scans, grid, usable_range=reach, min_chord=config.min_chord,
                       overshoot=config.model.overshoot())
    check_crosses(graph, scans)
    return graph


def check_crosses(graph: RayGraph, scans: LaserScans) -> None:
    """A graph with no ray is a grid that misses the scans: say so."""
    if graph.n_rays == 0:
        grid = graph.grid
        raise UserError(f"no beam of {scans.name or 'the scans'} crosses the grid (origin {grid.origin}, "
                        f"{grid.nx} x {grid.ny} cells of {grid.resolution} m): is it the right grid?")


def calibrate_model(scans: LaserScans, config: MappingConfig, grid: GridSpec, **kwargs):
    """`calibrate.calibrate` of `scans` on `grid` with the usable range and min_chord of `config`'s map."""
    from .calibrate import calibrate

    kwargs.setdefault("model", config.model if config.model.kind == "beam" else None)
    return calibrate(scans, grid, usable_range=config.usable_range_for(scans), min_chord=config.min_chord,
                     seed=config.seed, **kwargs)


def run_solver(graph: RayGraph, config: MappingConfig, *, callback=None, init_state: dict | None = None) -> Result:
    """Run `config.method` on `graph` with its options and stop rule; an option the method lacks is a UserError.

    The labels of a forward-model method get their ties of unseen cells settled (`fill_shadows`,
    energy-neutral) unless config.fill_shadows is False.
    """
    method = get_method(config.method)
    options = config.solver_options()
    # outside the solver's CPU budget; a warm start may be an online update's, of some rays only
    compiled = compile_kernels(config.method, config.model, options, local=init_state is not None)
    if compiled > 0.05:
        log.info("%s: %.2f CPU s compiling or loading its kernels", config.method, compiled)
    result = method.solve(graph, config.model, options, config.stop(), callback=callback, init_state=init_state)
    if config.fill_shadows and config.method != "ism":
        result.labels = fill_shadows(graph, result.labels)  # energy-neutral: Result.energy still holds
    return result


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
