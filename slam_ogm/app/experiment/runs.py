"""Running the solvers: the paper's settings, one guarded call per method, traces on disk.

Every method runs on the same ray graph for the same CPU-time budget with the paper's settings
(PCSM 1/900/1000, no occupancy prior, DD step 50). A method that raises is recorded as failed
so that one broken solver spares the rest.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ...graph.tinygraph import graph_from_rays
from ...io.atomic import atomic_output
from ...mapping.config import MappingConfig, model_defaults
from ...model.sensor import SensorModel
from ...solvers import get_method
from ...solvers.base import TRACE_COLUMNS, Result
from .. import maprun
from .datasets import HOLD_OUT

log = logging.getLogger(__name__)

PAPER_MODEL = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=900.0, e_other=1000.0)
DD_ALPHA = 50.0
DD_STEPS = (20.0, 50.0, 100.0, 200.0, 500.0)
STEP_STUDY_DATASET = "cave"
# Time, not iterations or convergence, ends every run (as in the paper's plots); the solvers' own
# default iteration limits would otherwise stop the fast ones long before the budget.
UNLIMITED_ITERS = 10**9
METHOD_OPTIONS: dict[str, dict] = {"dd": {"step": "constant", "alpha": DD_ALPHA}}
# Energy against F1 along a solver's iterations: each point is a fresh run stopped after this many
# iterations (the runs are deterministic, so it is the longer run's iterate at that count).
ITERATION_POINTS = (1, 2, 5, 10, 20, 50)
ITERATION_METHODS = ("mh", "bp-sum", "bp-max", "dd", "srmp")


@dataclass
class MethodRun:
    """One solver call: its result, or why it failed, its total wall time (set-up included), and
    the map's quality row (F1 columns, held-out prediction) when it was scored."""

    label: str
    method: str
    options: dict
    result: Result | None = None
    error: str | None = None
    call_seconds: float = 0.0
    quality: dict | None = None
    image: np.ndarray | None = None
    config: MappingConfig | None = None

    @property
    def ok(self) -> bool:
        return self.result is not None


def method_config(method: str, *, budget: float, seed: int, options: dict | None = None,
                  model: SensorModel | None = None, calibration: dict | None = None) -> MappingConfig:
    """The paper's settings for `method` (its PCSM unless `model` is given), ended by `budget` seconds of wall-clock time.
    The paper's solver options (DD's step 50) go with its PCSM; another model gets the options it calls
    for (`config.model_defaults`: the beam model's Polyak step). `calibration`: what fitting `model` to the
    dataset found (`Calibration.summary()`), whose probability scales the maps' probabilities take, as
    `slam-ogm map`'s do."""
    paper = model is None or model.kind == "pcsm"
    opts = dict(METHOD_OPTIONS.get(method, {})) if paper else {}
    opts.update(options or {})
    return MappingConfig(method=method, model=model or PAPER_MODEL, max_seconds=budget, seed=seed,
                         max_iters=None if get_method(method).one_pass else UNLIMITED_ITERS, converge_tol=0.0, options=opts,
                         calibration=dict(calibration or {}))


def method_options(method: str, model: SensorModel | None = None) -> dict:
    """The options `method` runs with here beyond its defaults: the paper's, or those the model calls for."""

    config = method_config(method, budget=1.0, seed=0, model=model)
    return {**model_defaults(method, config.model, config.options), **config.options}


def run_method(graph, config: MappingConfig, label: str | None = None, *, prefix: Path | None = None,
               truth: np.ndarray | None = None, held=None, hold_out: int | None = None,
               inputs: dict | None = None) -> MethodRun:
    """Run one solver (saving its map under `prefix`, with `inputs` in its record, and scoring it where
    asked); an exception becomes `MethodRun.error`."""
    label = label or config.method
    run = MethodRun(label=label, method=config.method, options=dict(config.options), config=config)
    t0 = time.perf_counter()
    try:
        done = maprun.map_once(graph, config, prefix, label=label, truth=truth, held=held, hold_out=hold_out,
                               inputs=inputs)
        run.result, run.quality, run.image = done.result, done.row, done.image
    except Exception as exc:  # noqa: BLE001 - reported in the table and REPORT.md instead
        log.warning("%s failed", label, exc_info=True)
        run.error = (f"{type(exc).__name__}: {exc}".splitlines() or [type(exc).__name__])[0]
    run.call_seconds = time.perf_counter() - t0
    return run


def warm_up(methods: list[str], seed: int, model: SensorModel | None = None) -> dict[str, str]:
    """Run every method once on a toy graph, so numba compiling (or loading its cache) is not charged
    to the first dataset's CPU time. Returns {method: error} for those that failed."""

    if model is not None and model.kind == "beam" and not model.z_max:
        model = dataclasses.replace(model, z_max=10.0)  # the toy graph has no sensor range of its own
    toy = graph_from_rays([[0, 1, 2, 3], [4, 1, 5], [6, 2, 7, 3], [0, 5, 7]], 9, hit=[True, True, True, False])
    failed = {}
    for method in methods:
        config = method_config(method, budget=math.inf, seed=seed, model=model)
        config.max_iters = None if get_method(method).one_pass else 2
        run = run_method(toy, config)
        if not run.ok:
            failed[method] = run.error
    return failed


def write_trace_csv(path: Path, trace: np.ndarray) -> Path:
    trace = np.asarray(trace, dtype=np.float64).reshape(-1, len(TRACE_COLUMNS))
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, "w") as fh:
        fh.write(",".join(TRACE_COLUMNS) + "\n")
        for cpu, wall, it, energy, bound in trace:
            fh.write(f"{cpu:.6f},{wall:.6f},{int(it)},{energy:.17g},{bound:.17g}\n")
    return path


def run_dataset(ds, methods: list[str], *, budget: float, seed: int, out: Path, bar,
                model: SensorModel | None = None, calibration: dict | None = None) -> tuple[
        list[MethodRun], dict[str, np.ndarray]]:
    """Every method on `ds`: maps under out/maps, traces under out/traces (`calibration`: `method_config`'s)."""
    runs = []
    traces = {}
    for method in methods:
        bar.set_postfix_str(f"{ds.name}/{method}")
        run = run_method(ds.graph, method_config(method, budget=budget, seed=seed, model=model, calibration=calibration),
                         prefix=out / "maps" / f"{ds.name}_{method}", truth=ds.truth, held=ds.held,
                         hold_out=HOLD_OUT if ds.held is not None else None,
                         inputs={"dataset": ds.name, "source": ds.source})
        runs.append(run)
        if run.ok:
            r = run.result
            traces[method] = r.trace
            write_trace_csv(out / "traces" / f"{ds.name}_{method}.csv", r.trace)
            msg = f"{ds.name:14s} {method:8s} E {r.energy:.8g}"
            if math.isfinite(r.bound):
                msg += f"  bound {r.bound:.8g}  gap {r.gap:.3g}"
            for key in ("f1", "f1_tol1", "within1", "auc"):
                if key in run.quality:
                    msg += f"  {key} {run.quality[key]:.3f}"
            tqdm.write(msg + f"  ({int(r.trace[-1, 2]) if len(r.trace) else 0} it, {run.call_seconds:.1f} s)")
        else:
            tqdm.write(f"{ds.name:14s} {method:8s} FAILED: {run.error}")
        bar.update(1)
    return runs, traces


def main_dd_is_step_run(alpha: float, model: SensorModel | None) -> bool:
    """The main DD run already is Fig. 2's run at step `alpha` (its options are that constant step)."""
    return method_options("dd", model) == {"step": "constant", "alpha": alpha}


def step_study(ds, main_dd: MethodRun | None, *, budget: float, seed: int, out: Path, bar,
               model: SensorModel | None = None) -> list[MethodRun]:
    """DD at every step size of Fig. 2 on `ds` (the main run stands in for the paper's step)."""
    runs: list[MethodRun] = []
    for alpha in DD_STEPS:
        label = f"dd step {alpha:g}"
        if main_dd is not None and main_dd.ok and main_dd_is_step_run(alpha, model):
            run = MethodRun(label=label, method="dd", options=main_dd.options, result=main_dd.result,
                            call_seconds=main_dd.call_seconds, quality=main_dd.quality)
        else:
            bar.set_postfix_str(f"{ds.name}/{label}")
            # cold, as the paper ran it: a warm start (the beam model's default) would hide the step's effect
            config = method_config("dd", budget=budget, seed=seed, options={"alpha": alpha, "warm_start": "none"},
                                   model=model)
            run = run_method(ds.graph, config, label, truth=ds.truth)
            bar.update(1)
        runs.append(run)
        if run.ok:
            write_trace_csv(out / "traces" / f"{ds.name}_dd-step{alpha:g}.csv", run.result.trace)
    return runs


def iteration_study(ds, methods: list[str], *, budget: float, seed: int, bar,
                    model: SensorModel | None = None) -> dict[str, list[dict]]:
    """{method: [{iterations, energy, f1, f1_tol1, f1_tol2}, ...]}: each solver stopped after each of
    ITERATION_POINTS iterations (and never beyond `budget` CPU s), its map scored against the truth."""
    points: dict[str, list[dict]] = {}
    for method in (m for m in ITERATION_METHODS if m in methods):
        rows = []
        for iters in ITERATION_POINTS:
            bar.set_postfix_str(f"{ds.name}/{method} x{iters}")
            config = method_config(method, budget=budget, seed=seed, model=model)
            config.max_iters = iters
            run = run_method(ds.graph, config, f"{method} x{iters}", truth=ds.truth)
            if not run.ok:
                break
            done = int(run.result.trace[-1, 2]) if len(run.result.trace) else iters
            rows.append({"iterations": done, "energy": float(run.result.energy),
                         **{k: run.quality[k] for k in ("f1", "f1_tol1", "f1_tol2")}})
            if done < iters:  # converged or out of budget: more iterations give the same map
                break
        bar.update(1)
        if rows:
            points[method] = rows
    return points
