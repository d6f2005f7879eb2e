"""One map of a tool's run: progress bar -> solver -> map files -> quality figures -> figure panel.

demo, run (scan_to_map) and experiment all map a ray graph with several methods and report
each map the same way; this is that loop body, written once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..core.progress import SolverProgress
from ..eval.auc import held_out_auc, label_probabilities
from ..eval.map_metrics import quality_metrics
from ..eval.scan_prediction import held_out_prediction
from ..graph.raygraph import RayGraph
from ..mapping.calibrate import CALIBRATION_SOLVER
from ..mapping.config import MappingConfig
from ..mapping.pipeline import calibrate_model
from ..mapping.record import map_record
from ..mapping.selection import calibration_steps, describe_choice
from ..mapping.solve import run_solver
from ..maps.files import save_map
from ..solvers.base import Result
from ..viz.plots import map_image


@dataclass
class MapRun:
    """A finished map: the solver's result, its table row and its figure panel image."""

    label: str
    result: Result
    row: dict
    image: np.ndarray
    paths: dict | None = None


def solve(graph: RayGraph, config: MappingConfig, label: str | None = None, *, progress: bool | None = None,
          start_map: tuple | None = None) -> Result:
    """`run_solver` under a progress bar over the time budget (None: only on a terminal); start_map: the
    calibration's (`Calibration.start_map`), for a solver that would map a sample first."""
    with SolverProgress(label or config.method, config.max_seconds,
                        disable=None if progress is None else not progress) as bar:
        return run_solver(graph, config, callback=bar.update, start_map=start_map)


def score(result: Result, graph: RayGraph, *, truth: np.ndarray | None = None, held=None) -> dict:
    """Energy, bound, gap and CPU seconds of a result; F1 columns against `truth` (ny, nx) and
    held-out scan prediction on `held` (LaserScans) where given."""
    row = {"energy": result.energy, "bound": result.bound, "gap": result.gap, "seconds": result.cpu_seconds}
    if truth is not None:
        row.update(quality_metrics(result.labels, truth, graph.observed, shape=graph.grid.shape))
    if held is not None:
        row.update(held_out_prediction(held, graph.grid, result.labels, graph.observed))
        # the map's probabilities where the method computes them, else its labels (a coarse AUC)
        has_p = result.marginals is not None
        p = result.marginals if has_p else label_probabilities(result.labels, graph.observed)
        row["auc"] = held_out_auc(held, graph.grid, p, graph.observed)["auc"]
        row["probability_source"] = "solver" if has_p else "labels"
    return row


def map_once(graph: RayGraph, config: MappingConfig, prefix: Path | str | None, *, label: str | None = None,
             truth: np.ndarray | None = None, held=None, extra: dict | None = None,
             progress: bool | None = None, hold_out: int | None = None, inputs: dict | None = None,
             start_map: tuple | None = None) -> MapRun:
    """Solve, save the map under `prefix` (None: do not save), score it, and draw its panel.
    `inputs` go to the map's record beside `hold_out` (where the scans came from); start_map: `solve`'s."""
    label = label or config.method
    result = solve(graph, config, label, progress=progress, start_map=start_map)
    paths = None
    if prefix is not None:
        paths = save_map(prefix, graph.grid, result.labels, graph.observed, probabilities=result.marginals,
                         result=result, extra=extra, record=map_record(config, graph.grid, **{"hold_out": hold_out, **(inputs or {})}))
    row = score(result, graph, truth=truth, held=held)
    return MapRun(label=label, result=result, row=row, paths=paths,
                  image=map_image(result.labels, graph.observed, graph.grid.shape))


def panel_title(run: MapRun) -> str:
    f1 = run.row.get("f1")
    return f"{run.label}  F1 {f1:.3f}" if f1 is not None else run.label


def describe_model(model) -> str:
    if model.kind != "beam":
        return f"{model.kind} (the paper's energies)"
    return f"{model.hit_shape} hit shape, " + ", ".join(f"{k} {v:.4g}" for k, v in model.beam_params().items())


def describe_calibration(calibration, where: str = "this log") -> str:
    """What a run prints of its calibration: the candidates' scores (when it chose), then the model."""
    lines = [describe_choice(calibration.choice)] if calibration.choice else []
    return "\n".join(lines + [f"calibrated on {where}: " + describe_model(calibration.model)])


def run_calibration(scans, config: MappingConfig, grid, *, rounds: int | None = None, progress: bool = True):
    """`pipeline.calibrate_model` with a progress bar (after a second); `rounds` None: the fit's own default."""
    kwargs = {} if rounds is None else {"rounds": rounds}
    with tqdm(total=calibration_steps(config, rounds), desc="calibrating", unit="step", leave=False, delay=1.0,
              disable=not progress) as bar:
        return calibrate_model(scans, config, grid, progress=lambda k, what: bar.update(1), **kwargs)


def solver_jobs(config: MappingConfig) -> list[tuple]:
    """What `solvers.warmup.compiling_ahead` compiles for a run of `config`, in the order the run needs it:
    the calibration's solver when the run calibrates (after the ISM's first map, which the run compiles
    itself while its log is read), then the method's."""
    jobs = []
    if config.calibrates():
        jobs.append((CALIBRATION_SOLVER, config.model, None))
    jobs.append((config.method, config.model, config.solver_options()))
    return list({(m, model.kind): (m, model, opts) for m, model, opts in jobs}.values())


def for_method(config: MappingConfig, method: str) -> MappingConfig:
    """`config` for another method's map of the same run (run's ISM beside its method): the options and the
    gap tolerance given for the run's method are that method's, so the other one starts without them."""
    if method == config.method:
        return config
    return replace(config, method=method, options={}, gap_tol=0.0)
