"""`slam-ogm experiment`: the run as a whole - datasets in turn, every method on each, then
figures, results.json and REPORT.md."""

from __future__ import annotations

import datetime
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ...core.errors import UserError
from ...io.atomic import atomic_output, ensure_dir
from ...io.jsonfile import write_json
from ...mapping.config import DEFAULT_MODEL, DEFAULT_RESOLUTION, MappingConfig
from ...mapping.pipeline import build_graph, calibrate_model
from ...mapping.record import write_config_json
from ...solvers import METHODS, available_methods
from ...viz.plots import MapPanel
from ..maprun import describe_calibration
from .datasets import (
    DATASETS,
    HOLD_OUT,
    PAPER_RESOLUTION,
    QUICK_DATASETS,
    QUICK_SIM_SECONDS,
    SIM_SECONDS,
    Dataset,
    load_dataset,
)
from .figures import fig4_panels, paper_rows, write_figures
from .findings import dataset_findings, iteration_findings, step_findings
from .report import report_text, settings
from .runs import (
    DD_ALPHA,
    DD_STEPS,
    ITERATION_METHODS,
    ITERATION_POINTS,
    STEP_STUDY_DATASET,
    iteration_study,
    main_dd_is_step_run,
    method_config,
    run_dataset,
    step_study,
    warm_up,
)
from .scoring import disagreements, energy_quality, oscillation_pct, rank_correlation, score_runs

RESOLUTION = DEFAULT_RESOLUTION
QUICK_RESOLUTION = 0.1
QUICK_BUDGET = 2.0
# Energy against F1 along the iterations is studied on the first of these that runs.
ITERATION_DATASETS = ("paper-cave", "cave")


def _choose(requested: list[str] | None, default: tuple[str, ...] | list[str], known: tuple[str, ...],
            what: str) -> list[str]:
    if requested is None:
        return list(default)
    unknown = [r for r in requested if r not in known]
    if unknown:
        raise UserError(f"unknown {what} {', '.join(map(repr, unknown))}: choose from {', '.join(known)}")
    if not requested:
        raise UserError(f"no {what} given")
    return list(dict.fromkeys(requested))


def _choose_methods(requested: list[str] | None, notes: list[str]) -> list[str]:
    available = available_methods()
    if requested is None:
        missing = [m for m in METHODS if m not in available]
        if missing:
            notes.append(f"methods not (yet) in the package, skipped: {', '.join(missing)}")
        return available
    chosen = _choose(requested, (), tuple(dict.fromkeys([*METHODS, *METHODS])), "method")
    missing = [m for m in chosen if m not in available]
    if missing:
        notes.append(f"requested but not available, skipped: {', '.join(missing)}")
    chosen = [m for m in chosen if m in available]
    if not chosen:
        raise UserError(f"none of the requested methods is available (available: {', '.join(available)})")
    return chosen


@dataclass
class DatasetOutcome:
    """What is kept of a dataset once its graph is freed: rows for the table, images for the figures."""

    name: str
    description: dict
    rows: dict[str, dict]
    traces: dict[str, np.ndarray]
    panels: list[MapPanel]
    notes: list[str]
    paper_rows: list = field(default_factory=list)


def _describe(ds: Dataset, resolution: float) -> dict:
    g = ds.graph
    return {"source": ds.source, "scans": ds.n_scans, "measurements": ds.n_measurements, "rays": g.n_rays,
            "edges": g.n_edges, "grid": f"{g.grid.nx} x {g.grid.ny}", "cells": g.n_cells,
            "observed_cells": int(np.count_nonzero(g.observed)), "resolution": resolution,
            "extent": list(g.grid.extent)}


def run_experiment(out: Path | str = "results", budget: float = 60.0, quick: bool = False,
                   datasets: list[str] | None = None, methods: list[str] | None = None,
                   resolution: float | None = None, seed: int = 0, command: str | None = None,
                   model=None) -> dict:
    """Run every method on every dataset; write traces, figures, results.json and REPORT.md under `out`.

    budget: seconds (wall clock) per method and dataset (--quick caps it at QUICK_BUDGET).
    quick: 0.1 m grid, 30 s of simulation, cave + hospital (+ freiburg when present).
    datasets: subset of DATASETS (default all; quick: QUICK_DATASETS); methods: default every
    available one. A method that raises is reported as failed; the others still run.
    command: the command line to quote in REPORT.md (default: one rebuilt from the settings).
    model: the sensor model of every run (default the paper's PCSM 1/900/1000).
    Returns the content of results.json.
    """
    if not (budget > 0):
        raise UserError(f"budget must be a positive number of seconds, got {budget}")
    if resolution is not None and not (resolution > 0 and math.isfinite(resolution)):
        raise UserError(f"resolution must be a positive number of metres, got {resolution}")
    out = Path(out)
    notes: list[str] = []
    names = _choose(datasets, QUICK_DATASETS if quick else DATASETS, DATASETS, "dataset")
    chosen_methods = _choose_methods(methods, notes)
    if quick and budget > QUICK_BUDGET:
        notes.append(f"--quick: budget capped at {QUICK_BUDGET:g} s per method (asked {budget:g})")
        budget = QUICK_BUDGET
    resolution = resolution or (QUICK_RESOLUTION if quick else RESOLUTION)
    ensure_dir(out)
    started = datetime.datetime.now().astimezone()
    t_start = time.perf_counter()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    _write_configs(out, names, chosen_methods, budget=budget, quick=quick, resolution=resolution, seed=seed,
                   model=model)
    warm_failures = warm_up(chosen_methods, seed, model)
    for method, error in warm_failures.items():
        notes.append(f"{method} failed on a toy graph during warm-up: {error}")
    runs = _Runs(names, chosen_methods, model, notes)
    with tqdm(total=runs.total, desc="experiment", unit="run") as bar:
        for name in names:
            runs.dataset(name, quick=quick, resolution=resolution, budget=budget, seed=seed, out=out, bar=bar)

    figures = write_figures(out, runs.outcomes, runs.step_traces, runs.iteration_points, runs.iteration_dataset)
    summary = {
        "started": started.isoformat(timespec="seconds"),
        "finished": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "wall_minutes": (time.perf_counter() - t_start) / 60.0,
        "command": command,
        "settings": settings(budget=budget, quick=quick, resolution=resolution, seed=seed, methods=chosen_methods,
                             model=model),
        "machine": _machine(load), "notes": notes,
        **runs.summary(),
        "figures": {k: str(v.relative_to(out)) for k, v in figures.items()},
        "findings": runs.findings(),
    }
    write_json(out / "results.json", summary)
    with atomic_output(out / "REPORT.md", "w") as fh:
        fh.write(report_text(summary, runs.outcomes, runs.step_rows))
    print(f"wrote {out / 'REPORT.md'}, {out / 'results.json'}, "
          + ", ".join(str(p) for p in figures.values()) + f" and traces under {out / 'traces'}")
    return summary


def _write_configs(out: Path, names: list[str], chosen_methods: list[str], *, budget: float, quick: bool,
                   resolution: float, seed: int, model) -> None:
    """OUT/config.json: the experiment's settings and every run's MappingConfig."""
    configs = {m: method_config(m, budget=budget, seed=seed, model=model) for m in chosen_methods}
    configs.update({f"dd step {a:g}": method_config("dd", budget=budget, seed=seed,
                                                   options={"alpha": a, "warm_start": "none"}, model=model)
                    for a in DD_STEPS if "dd" in chosen_methods})
    write_config_json(out, {"command": "experiment", "datasets": names, "methods": chosen_methods,
                            "budget_seconds": budget, "quick": quick, "resolution_m": resolution, "seed": seed,
                            "simulated_seconds": QUICK_SIM_SECONDS if quick else SIM_SECONDS,
                            "paper_resolution_m": PAPER_RESOLUTION, "radish_hold_out": HOLD_OUT,
                            "dd_step_study": {"dataset": STEP_STUDY_DATASET, "alphas": list(DD_STEPS)},
                            "iteration_study": {"candidates": list(ITERATION_DATASETS),
                                                "iterations": list(ITERATION_POINTS)}}, configs)


def _machine(load) -> dict:
    return {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
            "platform": platform.platform(), "python": sys.version.split()[0],
            "load_average_at_start": list(load) if load else None}


class _Runs:
    """What the experiment has run so far, dataset by dataset: each dataset's outcome, and the DD step-size
    study (Fig. 2) and the energy-against-F1 iteration study on the datasets they run on."""

    def __init__(self, names: list[str], methods: list[str], model, notes: list[str]) -> None:
        self.names, self.methods, self.model = names, methods, model
        self.do_steps = STEP_STUDY_DATASET in names and "dd" in methods
        if not self.do_steps:
            notes.append(f"Fig. 2 skipped: it needs the {STEP_STUDY_DATASET} dataset and the dd method")
        self.notes = notes
        self.iteration_dataset = next((d for d in ITERATION_DATASETS if d in names), None)
        self.iteration_methods = [m for m in ITERATION_METHODS if m in methods]
        reuse_main_dd = DD_ALPHA in DD_STEPS and main_dd_is_step_run(DD_ALPHA, model)
        n_step_runs = len(DD_STEPS) - reuse_main_dd if self.do_steps else 0
        self.n_iteration_runs = len(self.iteration_methods) if self.iteration_dataset else 0
        self.total = len(names) * len(methods) + n_step_runs + self.n_iteration_runs
        self.outcomes: list[DatasetOutcome] = []
        self.step_rows: dict[str, dict] = {}
        self.step_traces: dict[str, np.ndarray] = {}
        self.iteration_points: dict[str, list[dict]] = {}

    def dataset(self, name: str, *, quick: bool, resolution: float, budget: float, seed: int, out: Path,
                bar) -> None:
        bar.set_postfix_str(f"{name}: loading")
        ds = load_dataset(name, quick=quick, resolution=resolution, seed=seed, notes=self.notes)
        if ds is None:
            bar.update(len(self.methods) + (self.n_iteration_runs if name == self.iteration_dataset else 0))
            if name == self.iteration_dataset:  # fall back on the next candidate that is chosen
                self.iteration_dataset = next((d for d in ITERATION_DATASETS[ITERATION_DATASETS.index(name) + 1:]
                                               if d in self.names), None)
            return
        ds_model, calibration = self.model, None
        if self.model is not None and self.model.kind == "beam":  # the beam model is fitted to each dataset's log
            bar.set_postfix_str(f"{name}: calibrating the beam model")
            ds_model, calibration = _calibrated(ds, self.model, seed)
        description = _describe(ds, ds.resolution or resolution)
        tqdm.write(f"{name}: {description['rays']} rays, {description['edges']} edges, grid "
                   f"{description['grid']} at {description['resolution']:.4g} m ({ds.source})")
        runs, traces = run_dataset(ds, self.methods, budget=budget, seed=seed, out=out, bar=bar, model=ds_model,
                                   calibration=calibration)
        if self.do_steps and name == STEP_STUDY_DATASET:
            self._step_study(ds, runs, budget=budget, seed=seed, out=out, bar=bar, model=ds_model)
        if name == self.iteration_dataset and ds.truth is not None:
            self.iteration_points = iteration_study(ds, self.iteration_methods, budget=budget, seed=seed, bar=bar,
                                                    model=ds_model)
        self.outcomes.append(DatasetOutcome(name=name, description=description, rows=score_runs(ds, runs),
                                            traces=traces, panels=fig4_panels(ds, runs), notes=ds.notes,
                                            paper_rows=paper_rows(ds, runs)))
        del ds, runs  # a 0.05 m Radish graph is hundreds of MB: free it before the next

    def _step_study(self, ds, runs, **kw) -> None:
        main_dd = next((r for r in runs if r.method == "dd"), None)
        step = step_study(ds, main_dd, **kw)
        self.step_traces = {r.label: r.result.trace for r in step if r.ok}
        self.step_rows = score_runs(ds, step)
        for r in step:
            if r.ok:
                self.step_rows[r.label]["oscillation_pct"] = oscillation_pct(r.result.trace)

    def summary(self) -> dict:
        return {
            "datasets": {o.name: {**o.description, "notes": o.notes, "results": o.rows} for o in self.outcomes},
            "dd_step_sizes": {"dataset": STEP_STUDY_DATASET, "results": self.step_rows} if self.step_rows else None,
            "energy_vs_f1_iterations": {"dataset": self.iteration_dataset, "points": self.iteration_points}
            if self.iteration_points else None,
            "energy_quality": _agreement(self.outcomes, self.iteration_dataset, self.iteration_points),
        }

    def findings(self) -> list[str]:
        findings = [f for o in self.outcomes for f in dataset_findings(o.name, o.rows)] + step_findings(self.step_rows)
        if self.iteration_points:
            findings += iteration_findings(self.iteration_dataset, self.iteration_points)
        return findings


def _calibrated(ds, model, seed: int) -> tuple:
    """(the model fitted to the dataset's log, what the fit found: `Calibration.summary()`, with the scales of
    the maps' probabilities). Chosen among the candidates by held-out prediction, as `map` chooses it, unless
    --hit-shape forced one; the graph re-traced when the fitted model wants it traced otherwise
    (SensorModel.overshoot)."""
    ds_config = MappingConfig(resolution=ds.graph.grid.resolution, seed=seed, model=model,
                              choose_model=model == DEFAULT_MODEL)
    calibration = calibrate_model(ds.scans, ds_config, ds.graph.grid)
    ds_model = calibration.model
    ds_config.model = ds_model
    if ds_model.overshoot() != ds.graph.overshoot:
        ds.graph = build_graph(ds.scans, ds_config, ds.graph.grid)
    ds.notes.append(describe_calibration(calibration, "this dataset").replace("\n", "; "))
    return ds_model, calibration.summary()


def _agreement(outcomes: list[DatasetOutcome], iteration_dataset: str | None,
               iteration_points: dict[str, list[dict]]) -> dict:
    """rho(energy, F1) and disagreeing pairs across the methods of each dataset and along each solver."""
    def entry(points: list[tuple[str, float, float, float]]) -> dict:
        return {"n": len(points), "rho": rank_correlation([p[1] for p in points], [p[2] for p in points]),
                "rho_tol1": rank_correlation([p[1] for p in points], [p[3] for p in points]),
                "n_disagreements": len(disagreements([p[:3] for p in points]))}

    across = {}
    for o in outcomes:
        if energy_quality(o.rows)["n"] >= 3:
            pts = [(m, v["energy"], v["f1"], v.get("f1_tol1", math.nan)) for m, v in o.rows.items()
                   if v.get("status") == "ok" and "f1" in v]
            across[f"{o.name}, across methods"] = entry(pts)
    along = {f"{iteration_dataset}, {m} along its iterations": entry(
        [(str(r["iterations"]), r["energy"], r["f1"], r["f1_tol1"]) for r in rows])
        for m, rows in iteration_points.items()}
    return {"across": across, "along": along}
