"""One method of a `MappingConfig` run on a traced ray graph: the step the pipeline, calibration and
the online mapper share."""

from __future__ import annotations

import logging

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..graph.raygraph import RayGraph
from ..solvers import get_method
from ..solvers.base import Result, SolverState
from ..solvers.shadows import fill_shadows
from ..solvers.warmup import compile_kernels
from .config import MappingConfig
from .probability import belief_probabilities, conditional_beliefs

log = logging.getLogger(__name__)


def check_crosses(graph: RayGraph, scans: LaserScans) -> None:
    """A graph with no ray is a grid that misses the scans: say so."""
    if graph.n_rays == 0:
        grid = graph.grid
        raise UserError(f"no beam of {scans.name or 'the scans'} crosses the grid (origin {grid.origin}, "
                        f"{grid.nx} x {grid.ny} cells of {grid.resolution} m): is it the right grid?")


def compile_solver(config: MappingConfig, init_state: SolverState | None = None) -> float:
    """`compile_kernels` of what `run_solver(graph, config, init_state=init_state)` runs (a warm start of some rays
    only, an online update's, also the local sweeps); CPU seconds, 0 once done in this process."""
    return compile_kernels(config.method, config.model, config.solver_options(),
                           local=getattr(init_state, "active_rays", None) is not None)


def run_solver(graph: RayGraph, config: MappingConfig, *, callback=None,
               init_state: SolverState | None = None, start_map: tuple | None = None) -> Result:
    """Run `config.method` on `graph` with its options and stop rule; an option the method lacks is a UserError.

    The labels of a forward-model method get their ties of unseen cells settled (`fill_shadows`,
    energy-neutral) unless config.fill_shadows is False. start_map: (per-cell beliefs, what) of a map of a
    sample of the scans (`Calibration.start_map`, the model choice's), which a method that would map a sample
    of its own first starts from instead (`Method.start_from_map`); without init_state only.
    """
    method = get_method(config.method)
    options = config.solver_options()
    if init_state is None and start_map is not None and method.start_from_map is not None:
        init_state = method.start_from_map(graph, options, *start_map)
    compiled = compile_solver(config, init_state)  # outside the solver's CPU budget
    if compiled > 0.05:
        log.info("%s: %.2f CPU s compiling or loading its kernels", config.method, compiled)
    result = method.solve(graph, config.model, options, config.stop(), callback=callback, init_state=init_state)
    if config.fill_shadows and method.forward_model:
        result.labels = fill_shadows(graph, result.labels)  # energy-neutral: Result.energy still holds
    _probabilities(graph, config, method, result)
    return result


def _probabilities(graph: RayGraph, config: MappingConfig, method, result: Result) -> None:
    """result.marginals from the solver's beliefs (BP) or the labels' conditional ones (DD, SRMP), at the
    scales the model's calibration fitted (mapping/probability.py); as the solver left them without one."""
    if not graph.n_rays or not method.forward_model or method.sampler:
        return
    beliefs = getattr(result.state, "beliefs", None)
    if beliefs is not None:
        scale, what = config.calibration.get("belief_scale_per_ray"), "beliefs"
    else:
        scale, what = config.calibration.get("conditional_scale_per_ray"), "conditional beliefs of the labels"
        if scale:
            beliefs = conditional_beliefs(graph, config.model, result.labels)
    if scale:
        scale_probabilities(result, beliefs, scale, graph.n_rays, what)


def scale_probabilities(result: Result, beliefs, scale_per_ray: float, n_rays: int, what: str = "beliefs") -> None:
    """result.marginals from `beliefs` at the calibration's scale per ray over a graph of n_rays rays, and the
    record's word for it (one process's map and the distributed one's alike)."""
    result.marginals = belief_probabilities(beliefs, scale_per_ray / n_rays)
    result.info["probabilities"] = f"{what} at the scale fitted on held-out scans (mapping/probability.py)"
