"""The mapping stage: scans with poses -> ray graph -> solver -> result. No I/O here."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

from ..core.errors import UserError
from ..core.grid import GridSpec, check_cell_budget
from ..core.scans import NO_RETURN_MARGIN, LaserScans
from ..graph.raygraph import RayGraph
from ..graph.tracing import trace_rays
from ..solvers.base import Result
from .calibrate import calibrate
from .config import MappingConfig
from .selection import choose_model
from .solve import check_crosses, run_solver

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
    log.info("usable range %.4g m (%s)", reach, _usable_range_reason(scans, config))
    if grid is None:
        grid = grid_for(scans, config)
    else:
        check_cell_budget(grid.nx, grid.ny, grid.resolution, config.max_cells)
    graph = trace_rays(scans, grid, usable_range=reach, min_chord=config.min_chord,
                       overshoot=config.model.overshoot())
    check_crosses(graph, scans)
    return graph


def _usable_range_reason(scans: LaserScans, config: MappingConfig) -> str:
    if config.usable_range is not None:
        return "option"
    note = noisy_no_returns_note(scans, config)
    return "1.25 x the range of 99.9 % of the hits, at most max range" + (f"; {note}" if note else "")


def noisy_no_returns_note(scans: LaserScans, config: MappingConfig) -> str | None:
    """What the default usable range does about no-returns that noise scatters about max range (None: nothing)."""
    spread = scans.no_return_spread()
    if config.usable_range is not None or spread == 0:
        return None
    return (f"the no-returns scatter {spread:.2f} m about max range {scans.max_range:g} m (range noise): hits "
            f"beyond {config.usable_range_for(scans):.2f} m count as no-returns (the usable range is at most "
            f"{NO_RETURN_MARGIN:g} x that below max range; --usable-range chooses)")


def calibrate_model(scans: LaserScans, config: MappingConfig, grid: GridSpec, **kwargs):
    """The model `config`'s map of `scans` on `grid` wants, fitted: chosen among the candidates by held-out
    prediction (`selection.choose_model`) when config.choose_model, else `calibrate.calibrate` of
    config.model; with the usable range and min_chord of `config`'s map. `kwargs`: rounds, progress, max_rays."""
    reach = config.usable_range_for(scans)
    if config.choose_model:
        return choose_model(scans, grid, config, usable_range=reach, **kwargs)
    kwargs.setdefault("model", config.model if config.model.kind == "beam" else None)
    return calibrate(scans, grid, usable_range=reach, min_chord=config.min_chord, seed=config.seed, **kwargs)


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
