"""`slam-ogm experiment`: the paper's Figures 2, 3 and 4 and a results table, with numbers (Sec. VII).

Datasets: the Stage worlds "cave" and "hospital section" driven by the wander simulator for
two minutes (about 270,000 measurements, as the paper), and Radish logs with their corrected
poses held fixed ("freiburg", "intel"; the paper's albert-b log is not in the shared data).
Every method runs on the same ray graph for the same CPU-time budget with the paper's
settings (PCSM 1/900/1000, no occupancy prior, DD step 50), and every energy is the same
forward-model energy, so the traces are comparable.

Outputs under `out/`: traces/<dataset>_<method>.csv, fig2_dd_step_sizes.png,
fig3_energy_vs_time.png, fig4_maps.png, maps/<dataset>_<method>.{pgm,yaml,png,npz},
results.json and REPORT.md (settings, machine, tables, findings computed from the numbers).
"""

from __future__ import annotations

import datetime
import logging
import math
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..config import MappingConfig
from ..errors import UserError
from ..atomic import atomic_output, ensure_dir, write_json
from ..mapio import save_map
from ..maprecord import map_record, write_config_json
from ..metrics import format_metrics_table, map_metrics
from ..models import SensorModel
from ..pipeline import build_graph, run_solver
from ..plots import UNKNOWN_GREY, MapPanel, map_image, plot_energy_traces, plot_map_panels, plot_primal_dual
from .progress import SolverProgress
from ..raytrace import RayGraph
from ..solvers.base import TRACE_COLUMNS, Result

log = logging.getLogger(__name__)

SIMULATED = {"cave": "cave", "hospital": "hospital_section"}     # dataset -> Stage bitmap
BUILTIN_FALLBACK = {"cave": "cave", "hospital": "office"}        # when the Stage bitmap is absent
RADISH_LOGS = {"freiburg": "freiburg-101-corrected", "intel": "intel-corrected"}
DATASETS = ("cave", "hospital", "freiburg", "intel")
QUICK_DATASETS = ("cave", "hospital", "freiburg")

RESOLUTION = 0.05
QUICK_RESOLUTION = 0.1
SIM_SECONDS = 120.0
QUICK_SIM_SECONDS = 30.0
QUICK_BUDGET = 2.0

PAPER_MODEL = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=900.0, e_other=1000.0)
DD_ALPHA = 50.0
DD_STEPS = (20.0, 50.0, 100.0, 200.0, 500.0)
STEP_STUDY_DATASET = "cave"
# Time, not iterations or convergence, ends every run (as in the paper's plots); the solvers' own
# default iteration limits would otherwise stop the fast ones long before the budget.
UNLIMITED_ITERS = 10**9
METHOD_OPTIONS: dict[str, dict] = {"dd": {"step": "constant", "alpha": DD_ALPHA}}
FIG4_METHODS = ("ism", "mh", "mh-heat", "bp-sum", "dd", "srmp")  # the paper's columns (+ srmp)
WITHIN = (0.01, 0.001)  # "seconds to reach within 1 % / 0.1 % of the best energy"
CROP_QUANTILE = 0.01    # Fig. 4 shows where 98 % of the returns fall (1 % cut on every side) ...
CROP_MARGIN_M = 1.0     # ... plus this margin
FIG4_DPI = 200


@dataclass
class Dataset:
    """A ray graph to map, with what the report and Fig. 4 need beside it."""

    name: str
    graph: RayGraph
    source: str
    n_scans: int
    n_measurements: int
    trajectory: np.ndarray                    # (T, 3) sensor poses
    truth: np.ndarray | None = None           # (ny, nx) bool ground truth (simulated data)
    reference: np.ndarray | None = None       # Radish reference rendering, grey in [0, 1], row 0 at the bottom
    notes: list[str] = field(default_factory=list)


@dataclass
class MethodRun:
    """One solver call: its result, or why it failed, and its total wall time (set-up included)."""

    label: str
    method: str
    options: dict
    result: Result | None = None
    error: str | None = None
    call_seconds: float = 0.0
    config: MappingConfig | None = None

    @property
    def ok(self) -> bool:
        return self.result is not None


# ----------------------------------------------------------------------------------------------
# Datasets
# ----------------------------------------------------------------------------------------------

def shared_data_dir() -> Path:
    """The reference-data root (see slam_ogm.datasets.locate); ../shared/data when there is none."""
    from ..datasets.locate import candidate_roots, data_root

    return data_root() or candidate_roots()[-1]


def simulated_dataset(name: str, *, seconds: float, resolution: float, seed: int) -> Dataset:
    """The Stage bitmap (or the built-in stand-in) wandered for `seconds`, traced at `resolution`."""
    from ..datasets.simulated import simulate
    from ..datasets.worlds import load_world, stage_world_path

    notes = []
    stage = stage_world_path(SIMULATED[name])
    if stage is not None:
        world = load_world(stage)
        source = f"Stage bitmap {stage.name} ({world.size[0]:g} x {world.size[1]:g} m)"
    else:
        world = load_world(BUILTIN_FALLBACK[name])
        source = f"built-in world {world.name!r} ({world.size[0]:g} x {world.size[1]:g} m)"
        notes.append(f"Stage bitmap {SIMULATED[name]}.png not found under {shared_data_dir() / 'stage'}: "
                     f"used the built-in {world.name!r} world instead")
    scans = simulate(world, seconds=seconds, seed=seed)
    graph = build_graph(scans, MappingConfig(resolution=resolution))
    source += f", wander driver {seconds:g} s, seed {seed}"
    return Dataset(name=name, graph=graph, source=source, n_scans=scans.n_scans,
                   n_measurements=int(np.count_nonzero(scans.valid)), trajectory=scans.poses,
                   truth=world.rasterise(graph.grid), notes=notes)


def radish_dataset(name: str, *, resolution: float) -> Dataset | None:
    """A Radish corrected log with its logged (laser) poses held fixed; None when the log is absent."""
    from ..datasets.carmen import read_carmen

    path = shared_data_dir() / "radish" / f"{RADISH_LOGS[name]}.log.gz"
    if not path.is_file():
        return None
    carmen = read_carmen(path, laser_offset=0.0)  # the corrected poses are already laser poses
    scans = carmen.scans
    graph = build_graph(scans, MappingConfig(resolution=resolution))
    png = path.with_name(f"{RADISH_LOGS[name]}.png")
    notes = []
    reference = load_reference_png(png) if png.is_file() else None
    if reference is None:
        notes.append(f"no reference rendering {png.name} beside the log")
    else:
        notes.append(f"reference {png.name} ({reference.shape[1]} x {reference.shape[0]} px) has no "
                     "resolution or origin: Fig. 4 shows it as-is, not aligned with our grid")
    return Dataset(name=name, graph=graph, source=f"Radish {path.name}, logged corrected poses (laser offset 0)",
                   n_scans=scans.n_scans, n_measurements=int(np.count_nonzero(scans.valid)),
                   trajectory=scans.poses, reference=reference, notes=notes)


def load_reference_png(path: Path) -> np.ndarray:
    """A reference map rendering as grey levels in [0, 1], flipped so that row 0 is the bottom."""
    from PIL import Image

    with Image.open(path) as im:
        grey = np.asarray(im.convert("L"), dtype=np.float64) / 255.0
    return grey[::-1]


def load_dataset(name: str, *, quick: bool, resolution: float, seed: int, notes: list[str]) -> Dataset | None:
    if name in SIMULATED:
        return simulated_dataset(name, seconds=QUICK_SIM_SECONDS if quick else SIM_SECONDS,
                                 resolution=resolution, seed=seed)
    dataset = radish_dataset(name, resolution=resolution)
    if dataset is None:
        notes.append(f"{name}: skipped, {RADISH_LOGS[name]}.log.gz not found under {shared_data_dir() / 'radish'}")
    return dataset


# ----------------------------------------------------------------------------------------------
# Running the solvers
# ----------------------------------------------------------------------------------------------

def method_config(method: str, *, budget: float, seed: int, options: dict | None = None) -> MappingConfig:
    """The paper's settings for `method`, ended by `budget` CPU seconds."""
    opts = dict(METHOD_OPTIONS.get(method, {}))
    opts.update(options or {})
    return MappingConfig(method=method, model=PAPER_MODEL, max_seconds=budget, seed=seed,
                         max_iters=None if method == "ism" else UNLIMITED_ITERS, converge_tol=0.0, options=opts)


def run_method(graph: RayGraph, config: MappingConfig, label: str | None = None) -> MethodRun:
    """Run one solver; an exception becomes `MethodRun.error` so that one broken solver spares the rest."""
    label = label or config.method
    run = MethodRun(label=label, method=config.method, options=dict(config.options), config=config)
    t0 = time.perf_counter()
    try:
        with SolverProgress(label, config.max_seconds) as bar:
            run.result = run_solver(graph, config, callback=bar.update)
    except Exception as exc:  # noqa: BLE001 - reported in the table and REPORT.md instead
        log.warning("%s failed", label, exc_info=True)
        run.error = (f"{type(exc).__name__}: {exc}".splitlines() or [type(exc).__name__])[0]
    run.call_seconds = time.perf_counter() - t0
    return run


def warm_up(methods: list[str], seed: int) -> dict[str, str]:
    """Run every method once on a toy graph, so numba compiling (or loading its cache) is not charged
    to the first dataset's CPU time. Returns {method: error} for those that failed."""
    from ..tinygraph import graph_from_rays

    toy = graph_from_rays([[0, 1, 2, 3], [4, 1, 5], [6, 2, 7, 3], [0, 5, 7]], 9, hit=[True, True, True, False])
    failed = {}
    for method in methods:
        config = method_config(method, budget=math.inf, seed=seed)
        config.max_iters = None if method == "ism" else 2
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


# ----------------------------------------------------------------------------------------------
# Scoring
# ----------------------------------------------------------------------------------------------

def best_energy(runs: list[MethodRun]) -> float:
    """The lowest energy of any labelling any run saw: returned maps and traced iterates alike."""
    values = []
    for run in runs:
        if run.ok:
            values.append(run.result.energy)
            if len(run.result.trace):
                values.append(float(run.result.trace[:, 3].min()))
    return min(values) if values else math.nan


def seconds_to_reach(result: Result, target: float) -> float:
    """CPU seconds of the first traced iterate with energy <= target; NaN if none did.

    A returned map that reaches it when no traced iterate did (MH's marginal map) counts
    at the end of the run.
    """
    trace = result.trace
    if len(trace):
        reached = np.flatnonzero(trace[:, 3] <= target)
        if reached.size:
            return float(trace[reached[0], 0])
        if result.energy <= target:
            return float(trace[-1, 0])
    return math.nan


def score_runs(dataset: Dataset, runs: list[MethodRun]) -> dict[str, dict]:
    """One table row per run: energies, bound, gap, times to reach the best, and map quality."""
    best = best_energy(runs)
    rows: dict[str, dict] = {}
    for run in runs:
        if not run.ok:
            rows[run.label] = {"status": "failed", "error": run.error}
            continue
        r = run.result
        trace = r.trace
        row = {
            "status": "ok",
            "energy": float(r.energy),
            "excess_pct": 100.0 * (r.energy - best) / abs(best) if best else math.nan,
            "bound": float(r.bound),
            "gap": float(r.gap),
            "iterations": int(trace[-1, 2]) if len(trace) else 0,
            "cpu_seconds": float(trace[-1, 0]) if len(trace) else 0.0,
            "call_seconds": run.call_seconds,
        }
        for tol in WITHIN:
            row[f"t_within_{tol:g}"] = seconds_to_reach(r, best + tol * abs(best))
        if dataset.truth is not None:
            m = map_metrics(r.labels, dataset.truth, dataset.graph.observed)
            row.update(accuracy=m["accuracy"], precision=m["precision"], recall=m["recall"], f1=m["f1"])
        rows[run.label] = row
    return rows


TABLE = (
    ("status", "status", ""),
    ("energy", "final energy", ".8g"),
    ("excess_pct", "above best (%)", ".3g"),
    ("bound", "best bound", ".8g"),
    ("gap", "rel. gap", ".3g"),
    ("t_within_0.01", "t to 1 % (s)", ".3g"),
    ("t_within_0.001", "t to 0.1 % (s)", ".3g"),
    ("iterations", "iterations", "g"),
    ("cpu_seconds", "CPU s", ".3g"),
    ("accuracy", "accuracy", ".4f"),
    ("precision", "precision", ".4f"),
    ("recall", "recall", ".4f"),
    ("f1", "occupied F1", ".4f"),
)


# ----------------------------------------------------------------------------------------------
# Findings: sentences computed from the table
# ----------------------------------------------------------------------------------------------

def _ok_rows(rows: dict[str, dict]) -> dict[str, dict]:
    return {k: v for k, v in rows.items() if v.get("status") == "ok"}


def _pct(a: float, b: float) -> float:
    """How much a is above b, in % of |b|."""
    return 100.0 * (a - b) / abs(b)


def dataset_findings(name: str, rows: dict[str, dict]) -> list[str]:
    ok = _ok_rows(rows)
    if not ok:
        return [f"**{name}**: every method failed."]
    out = []
    ranking = sorted(ok, key=lambda m: ok[m]["energy"])
    out.append(f"**{name}**: lowest final energy: {ranking[0]} ({ok[ranking[0]]['energy']:.8g}); order "
               + " < ".join(ranking) + ".")
    bps = [m for m in ("bp-sum", "bp-max") if m in ok]
    if "dd" in ok and bps:
        bp = min(bps, key=lambda m: ok[m]["energy"])
        d = _pct(ok["dd"]["energy"], ok[bp]["energy"])
        verdict = "DD beats BP" if d < 0 else ("DD ties BP" if d == 0 else "BP beats DD")
        paper = "" if d <= 0 else " (the paper: \"DD outperforms BP in typical cases\"; not so here)"
        out.append(f"{name}: {verdict}: DD {ok['dd']['energy']:.8g} vs {bp} {ok[bp]['energy']:.8g} "
                   f"({d:+.3g} %){paper}.")
    mhs = [m for m in ("mh", "mh-heat") if m in ok]
    modern = [m for m in ("dd", "bp-sum", "bp-max", "srmp") if m in ok]
    if mhs and modern:
        mh = min(mhs, key=lambda m: ok[m]["energy"])
        worst = max(modern, key=lambda m: ok[m]["energy"])
        d = _pct(ok[mh]["energy"], ok[worst]["energy"])
        holds = d > 0
        out.append(f"{name}: best MH run ({mh}, {ok[mh]['energy']:.8g}) is {d:+.3g} % above the worst of "
                   f"{'/'.join(modern)} ({worst}, {ok[worst]['energy']:.8g}): the paper's claim that BP and DD "
                   f"reach lower energies than MH {'holds' if holds else 'does NOT hold'} here.")
    if "mh" in ok and "mh-heat" in ok:
        d = _pct(ok["mh-heat"]["energy"], ok["mh"]["energy"])
        out.append(f"{name}: the heat map changes MH's final energy by {d:+.3g} %.")
    if "dd" in ok and math.isfinite(ok["dd"]["gap"]):
        out.append(f"{name}: DD's relative gap (E - bound) / |E| at the end of the budget: {ok['dd']['gap']:.3g}.")
    reach = {m: v["t_within_0.01"] for m, v in ok.items() if math.isfinite(v["t_within_0.01"])}
    if reach:
        first = min(reach, key=reach.get)
        never = sorted(set(ok) - set(reach))
        out.append(f"{name}: first within 1 % of the best energy: {first} ({reach[first]:.3g} CPU s)"
                   + (f"; never within 1 %: {', '.join(never)}" if never else "") + ".")
    if "ism" in ok and "f1" in ok["ism"]:
        f_ism = ok["ism"]["f1"]
        parts = [f"{m} {ok[m]['f1']:.4f} ({'above' if ok[m]['f1'] > f_ism else 'not above'} ISM)"
                 for m in ("dd", "bp-sum", "bp-max", "srmp", "mh", "mh-heat") if m in ok]
        out.append(f"{name}: occupied-class F1: ISM {f_ism:.4f}; " + ", ".join(parts) + ".")
        if "dd" in ok and "precision" in ok["dd"]:
            out.append(f"{name}: precision / recall of the occupied class: ISM {ok['ism']['precision']:.3f} / "
                       f"{ok['ism']['recall']:.3f}, DD {ok['dd']['precision']:.3f} / {ok['dd']['recall']:.3f}.")
    return out


def step_findings(step_rows: dict[str, dict]) -> list[str]:
    ok = _ok_rows(step_rows)
    if not ok:
        return []
    by_energy = min(ok, key=lambda k: ok[k]["energy"])
    bounded = {k: v for k, v in ok.items() if math.isfinite(v["bound"])}
    out = [f"Fig. 2 (DD step sizes on {STEP_STUDY_DATASET}): lowest energy with {by_energy} "
           f"({ok[by_energy]['energy']:.8g})"]
    if bounded:
        by_bound = max(bounded, key=lambda k: bounded[k]["bound"])
        out[0] += f", highest bound with {by_bound} ({bounded[by_bound]['bound']:.8g})"
    out[0] += "."
    wobbly = [f"{k} {v['oscillation_pct']:.3g} %" for k, v in ok.items() if math.isfinite(v.get("oscillation_pct",
                                                                                                  math.nan))]
    if wobbly:
        out.append("Spread (max - min) / |E| of the primal energy over the last half of the iterations "
                   "(oscillation): " + ", ".join(wobbly) + ". The paper: too large a step oscillates, too small "
                   "a one converges slowly; compare the late spread and the bounds above.")
    return out


def oscillation_pct(trace: np.ndarray) -> float:
    """(max - min) / |min| of the energy over the last half of the trace, in %."""
    if len(trace) < 4:
        return math.nan
    tail = trace[len(trace) // 2:, 3]
    return 100.0 * (tail.max() - tail.min()) / abs(tail.min())


# ----------------------------------------------------------------------------------------------
# The experiment
# ----------------------------------------------------------------------------------------------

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
    from ..solvers import METHODS, available_methods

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
    """What is kept of a dataset once its graph is freed: rows for the table, images for Fig. 4."""

    name: str
    description: dict
    rows: dict[str, dict]
    traces: dict[str, np.ndarray]
    panels: list[MapPanel]
    notes: list[str]


def _describe(ds: Dataset, resolution: float) -> dict:
    g = ds.graph
    return {"source": ds.source, "scans": ds.n_scans, "measurements": ds.n_measurements, "rays": g.n_rays,
            "edges": g.n_edges, "grid": f"{g.grid.nx} x {g.grid.ny}", "cells": g.n_cells,
            "observed_cells": int(np.count_nonzero(g.observed)), "resolution": resolution,
            "extent": list(g.grid.extent)}


def returns_box(graph: RayGraph, *, quantile: float = CROP_QUANTILE, margin: float = CROP_MARGIN_M) -> tuple[
        slice, slice]:
    """(rows, cols) of the grid around where all but the outermost `quantile` of the laser returns fall.

    A few long returns (80 m on the Radish logs) stretch the grid far beyond the building;
    Fig. 4 shows the part the returns describe, not the rays' far ends.
    """
    grid = graph.grid
    last = graph.last_cells[graph.hit]
    if last.size == 0:
        return slice(0, grid.ny), slice(0, grid.nx)
    iy, ix = np.divmod(last, grid.nx)
    pad = int(math.ceil(margin / grid.resolution))
    lo_y, hi_y = np.percentile(iy, [100 * quantile, 100 * (1 - quantile)])
    lo_x, hi_x = np.percentile(ix, [100 * quantile, 100 * (1 - quantile)])
    rows = slice(max(0, int(lo_y) - pad), min(grid.ny, int(math.ceil(hi_y)) + 1 + pad))
    cols = slice(max(0, int(lo_x) - pad), min(grid.nx, int(math.ceil(hi_x)) + 1 + pad))
    return rows, cols


def _fig4_panels(ds: Dataset, runs: list[MethodRun]) -> list[MapPanel]:
    g = ds.graph
    shape, observed = g.grid.shape, g.observed
    rows, cols = returns_box(g)
    x0, y0 = g.grid.origin
    res = g.grid.resolution
    extent = (x0 + cols.start * res, x0 + cols.stop * res, y0 + rows.start * res, y0 + rows.stop * res)

    def crop(img: np.ndarray) -> np.ndarray:
        return img[rows, cols]

    if ds.truth is not None:
        first = MapPanel("ground truth + trajectory", crop(map_image(ds.truth, np.ones(g.n_cells, bool), shape)),
                         extent, ds.trajectory)
    elif ds.reference is not None:
        first = MapPanel("Radish reference (as-is, unaligned)", ds.reference)
    else:
        first = MapPanel("trajectory (no reference)", crop(np.full(shape, UNKNOWN_GREY)), extent, ds.trajectory)
    panels = [first]
    by_label = {r.label: r for r in runs}
    for method in FIG4_METHODS:
        run = by_label.get(method)
        if run is None:
            continue
        if run.ok:
            title = run.label
            if ds.truth is not None:
                m = map_metrics(run.result.labels, ds.truth, observed)
                title += f"  F1 {m['f1']:.3f}"
            panels.append(MapPanel(title, crop(map_image(run.result.labels, observed, shape)), extent))
        else:
            panels.append(MapPanel(f"{run.label}: failed", crop(np.full(shape, UNKNOWN_GREY)), extent))
    return panels


def _run_dataset(ds: Dataset, methods: list[str], *, budget: float, seed: int, out: Path, bar) -> tuple[
        list[MethodRun], dict[str, np.ndarray]]:
    runs = []
    traces = {}
    for method in methods:
        bar.set_postfix_str(f"{ds.name}/{method}")
        run = run_method(ds.graph, method_config(method, budget=budget, seed=seed))
        runs.append(run)
        if run.ok:
            r = run.result
            traces[method] = r.trace
            write_trace_csv(out / "traces" / f"{ds.name}_{method}.csv", r.trace)
            save_map(out / "maps" / f"{ds.name}_{method}", ds.graph.grid, r.labels, ds.graph.observed,
                     probabilities=r.marginals, result=r,
                     record=map_record(run.config, ds.graph.grid, dataset=ds.name, source=ds.source))
            msg = f"{ds.name:9s} {method:8s} E {r.energy:.8g}"
            if math.isfinite(r.bound):
                msg += f"  bound {r.bound:.8g}  gap {r.gap:.3g}"
            tqdm.write(msg + f"  ({int(r.trace[-1, 2]) if len(r.trace) else 0} it, {run.call_seconds:.1f} s)")
        else:
            tqdm.write(f"{ds.name:9s} {method:8s} FAILED: {run.error}")
        bar.update(1)
    return runs, traces


def _step_study(ds: Dataset, main_dd: MethodRun | None, *, budget: float, seed: int, out: Path, bar) -> tuple[
        dict[str, np.ndarray], dict[str, dict]]:
    """DD at every step size of Fig. 2 on `ds` (the main run stands in for the paper's step)."""
    traces: dict[str, np.ndarray] = {}
    runs: list[MethodRun] = []
    for alpha in DD_STEPS:
        label = f"dd step {alpha:g}"
        if alpha == DD_ALPHA and main_dd is not None and main_dd.ok:
            run = MethodRun(label=label, method="dd", options=main_dd.options, result=main_dd.result,
                            call_seconds=main_dd.call_seconds)
        else:
            bar.set_postfix_str(f"{ds.name}/{label}")
            run = run_method(ds.graph, method_config("dd", budget=budget, seed=seed, options={"alpha": alpha}), label)
            bar.update(1)
        runs.append(run)
        if run.ok:
            traces[label] = run.result.trace
            write_trace_csv(out / "traces" / f"{ds.name}_dd-step{alpha:g}.csv", run.result.trace)
    rows = score_runs(ds, runs)
    for run in runs:
        if run.ok:
            rows[run.label]["oscillation_pct"] = oscillation_pct(run.result.trace)
    return traces, rows


def run_experiment(out: Path | str = "results", budget: float = 60.0, quick: bool = False,
                   datasets: list[str] | None = None, methods: list[str] | None = None,
                   resolution: float | None = None, seed: int = 0) -> dict:
    """Run every method on every dataset; write traces, Figs. 2-4, results.json and REPORT.md under `out`.

    budget: CPU seconds per method and dataset (--quick caps it at QUICK_BUDGET).
    quick: 0.1 m grid, 30 s of simulation, cave + hospital (+ freiburg when present).
    datasets: subset of DATASETS (default all; quick: QUICK_DATASETS); methods: default every
    available one. A method that raises is reported as failed; the others still run.
    Returns the content of results.json.
    """
    if not (budget > 0):
        raise UserError(f"budget must be a positive number of CPU seconds, got {budget}")
    if resolution is not None and not (resolution > 0 and math.isfinite(resolution)):
        raise UserError(f"resolution must be a positive number of metres, got {resolution}")
    out = Path(out)
    notes: list[str] = []
    names = _choose(datasets, QUICK_DATASETS if quick else DATASETS, DATASETS, "dataset")
    chosen_methods = _choose_methods(methods, notes)
    if quick and budget > QUICK_BUDGET:
        notes.append(f"--quick: budget capped at {QUICK_BUDGET:g} CPU s per method (asked {budget:g})")
        budget = QUICK_BUDGET
    resolution = resolution or (QUICK_RESOLUTION if quick else RESOLUTION)
    ensure_dir(out)
    started = datetime.datetime.now().astimezone()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None

    configs = {m: method_config(m, budget=budget, seed=seed) for m in chosen_methods}
    configs.update({f"dd step {a:g}": method_config("dd", budget=budget, seed=seed, options={"alpha": a})
                    for a in DD_STEPS if "dd" in chosen_methods})
    write_config_json(out, {"command": "experiment", "datasets": names, "methods": chosen_methods,
                            "budget_cpu_seconds": budget, "quick": quick, "resolution_m": resolution, "seed": seed,
                            "simulated_seconds": QUICK_SIM_SECONDS if quick else SIM_SECONDS,
                            "dd_step_study": {"dataset": STEP_STUDY_DATASET, "alphas": list(DD_STEPS)}}, configs)
    warm_failures = warm_up(chosen_methods, seed)
    for method, error in warm_failures.items():
        notes.append(f"{method} failed on a toy graph during warm-up: {error}")

    do_steps = STEP_STUDY_DATASET in names and "dd" in chosen_methods
    if STEP_STUDY_DATASET not in names or "dd" not in chosen_methods:
        notes.append(f"Fig. 2 skipped: it needs the {STEP_STUDY_DATASET} dataset and the dd method")
    n_step_runs = sum(1 for a in DD_STEPS if a != DD_ALPHA) if do_steps else 0
    outcomes: list[DatasetOutcome] = []
    step_traces: dict[str, np.ndarray] = {}
    step_rows: dict[str, dict] = {}
    with tqdm(total=len(names) * len(chosen_methods) + n_step_runs, desc="experiment", unit="run") as bar:
        for name in names:
            bar.set_postfix_str(f"{name}: loading")
            ds = load_dataset(name, quick=quick, resolution=resolution, seed=seed, notes=notes)
            if ds is None:
                bar.update(len(chosen_methods))
                continue
            description = _describe(ds, resolution)
            tqdm.write(f"{name}: {description['rays']} rays, {description['edges']} edges, grid "
                       f"{description['grid']} at {resolution:g} m ({ds.source})")
            runs, traces = _run_dataset(ds, chosen_methods, budget=budget, seed=seed, out=out, bar=bar)
            if do_steps and name == STEP_STUDY_DATASET:
                main_dd = next((r for r in runs if r.method == "dd"), None)
                step_traces, step_rows = _step_study(ds, main_dd, budget=budget, seed=seed, out=out, bar=bar)
            outcomes.append(DatasetOutcome(name=name, description=description, rows=score_runs(ds, runs),
                                           traces=traces, panels=_fig4_panels(ds, runs), notes=ds.notes))
            del ds, runs  # a 0.05 m Radish graph is hundreds of MB: free it before the next

    figures = _write_figures(out, outcomes, step_traces)
    settings = _settings(budget=budget, quick=quick, resolution=resolution, seed=seed, methods=chosen_methods)
    machine = {"cpu_count": os.cpu_count(), "processor": platform.processor() or platform.machine(),
               "platform": platform.platform(), "python": sys.version.split()[0],
               "load_average_at_start": list(load) if load else None}
    findings = [f for o in outcomes for f in dataset_findings(o.name, o.rows)] + step_findings(step_rows)
    summary = {
        "started": started.isoformat(timespec="seconds"),
        "finished": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "settings": settings, "machine": machine, "notes": notes,
        "datasets": {o.name: {**o.description, "notes": o.notes, "results": o.rows} for o in outcomes},
        "dd_step_sizes": {"dataset": STEP_STUDY_DATASET, "results": step_rows} if step_rows else None,
        "figures": {k: str(v.relative_to(out)) for k, v in figures.items()},
        "findings": findings,
    }
    write_json(out / "results.json", summary)
    report = _report(summary, outcomes, step_rows)
    with atomic_output(out / "REPORT.md", "w") as fh:
        fh.write(report)
    print(f"wrote {out / 'REPORT.md'}, {out / 'results.json'}, "
          + ", ".join(str(p) for p in figures.values()) + f" and traces under {out / 'traces'}")
    return summary


def _write_figures(out: Path, outcomes: list[DatasetOutcome], step_traces: dict[str, np.ndarray]) -> dict[str, Path]:
    figures: dict[str, Path] = {}
    if step_traces:
        figures["fig2"] = plot_primal_dual(step_traces, out / "fig2_dd_step_sizes.png",
                                           title=f"DD step sizes, {STEP_STUDY_DATASET}")
    panels = [(o.name, o.traces) for o in outcomes if o.traces]
    if panels:
        figures["fig3"] = plot_energy_traces(panels, out / "fig3_energy_vs_time.png", relative=True)
    rows = [(o.name, o.panels) for o in outcomes]
    if rows:
        figures["fig4"] = plot_map_panels(rows, out / "fig4_maps.png", dpi=FIG4_DPI)
    return figures


def _settings(*, budget: float, quick: bool, resolution: float, seed: int, methods: list[str]) -> dict:
    m = PAPER_MODEL
    return {
        "budget_cpu_seconds": budget, "quick": quick, "resolution_m": resolution, "seed": seed,
        "simulated_seconds": QUICK_SIM_SECONDS if quick else SIM_SECONDS,
        "methods": methods,
        "method_options": {k: METHOD_OPTIONS.get(k, {}) for k in methods},
        "max_iters": f"{UNLIMITED_ITERS} (time ends the runs; ism: 1 pass); BP and DD may stop earlier on "
                     "convergence (BP message change < 1e-4, DD all slaves agree / gap closed)",
        "sensor_model": {"kind": m.kind, "hit_last (R1)": m.e_hit_last, "all_free (R2)": m.e_hit_free,
                         "otherwise": m.e_other, "no_return_all_free": m.e_miss_free},
        "occupancy_prior": "none",
        "dd_step_sizes_fig2": list(DD_STEPS),
        "cpu_time": "process CPU time (time.process_time) from the solver's start; set-up before its first "
                    "trace row (e.g. MH's chain statistics) is not counted; numba kernels are warmed up first",
    }


def _leading_spread(outcomes: list[DatasetOutcome]) -> str:
    """How far apart the two lowest final energies are, per dataset, as text."""
    parts = []
    for o in outcomes:
        energies = sorted(v["energy"] for v in _ok_rows(o.rows).values())
        if len(energies) >= 2:
            parts.append(f"{_pct(energies[1], energies[0]):.2g} % ({o.name})")
    return ", ".join(parts) if parts else "little"


def _report(summary: dict, outcomes: list[DatasetOutcome], step_rows: dict[str, dict]) -> str:
    s, mach = summary["settings"], summary["machine"]
    fig = summary["figures"]
    lines = [
        "# Reproduction of Dhiman et al. (ICRA 2014), Figs. 2-4 and a results table",
        "",
        f"Run {summary['started']} to {summary['finished']}: `slam-ogm experiment --budget {s['budget_cpu_seconds']:g}"
        f"{' --quick' if s['quick'] else ''} --resolution {s['resolution_m']:g} --seed {s['seed']}"
        f" --datasets {','.join(o.name for o in outcomes)} --methods {','.join(s['methods'])}`",
        "",
        "## Machine",
        "",
        f"{mach['cpu_count']} CPUs ({mach['processor']}), {mach['platform']}, Python {mach['python']}"
        + (f"; load average at start {', '.join(f'{v:.2f}' for v in mach['load_average_at_start'])}"
           " (the machine is shared: CPU times, not wall times, are compared)" if mach["load_average_at_start"]
           else ""),
        "",
        "## Settings",
        "",
        f"- budget: {s['budget_cpu_seconds']:g} CPU s per method and dataset (the paper ran 400 s); "
        f"iteration limit {s['max_iters']}",
        f"- grid: {s['resolution_m']:g} m; simulated runs: {s['simulated_seconds']:g} s of the wander driver, "
        f"seed {s['seed']}",
        f"- sensor model: PCSM, energies {s['sensor_model']['hit_last (R1)']:g} (all free but the last = R1), "
        f"{s['sensor_model']['all_free (R2)']:g} (all free = R2), {s['sensor_model']['otherwise']:g} (otherwise); "
        f"no-return rays: {s['sensor_model']['no_return_all_free']:g} all free, "
        f"{s['sensor_model']['otherwise']:g} otherwise (the paper does not say how it treats them); "
        f"occupancy prior: {s['occupancy_prior']}",
        f"- methods: {', '.join(s['methods'])}; options: "
        + ", ".join(f"{k} {v}" for k, v in s["method_options"].items() if v) + " (others: their defaults)",
        f"- Fig. 2 DD step sizes: {', '.join(f'{a:g}' for a in s['dd_step_sizes_fig2'])}",
        f"- CPU time: {s['cpu_time']}",
        "- energy: the forward-model energy (negative log-likelihood) of a labelling, the same function for "
        "every method; ISM: its thresholded map's energy; MH: the trace is the chain's current sample, the "
        "final energy that of its returned map (marginals > 0.5); BP-sum: its final labels, BP-max and DD: "
        "the best labels seen",
        "",
        "## Datasets",
        "",
        "| dataset | source | scans | measurements | rays | ray-cell edges | grid (cells) | observed cells |",
        "|:---|:---|---:|---:|---:|---:|---:|---:|",
    ]
    for o in outcomes:
        d = o.description
        lines.append(f"| {o.name} | {d['source']} | {d['scans']} | {d['measurements']} | {d['rays']} | "
                     f"{d['edges']} | {d['grid']} at {d['resolution']:g} m | {d['observed_cells']} |")
    lines.append("")
    all_notes = summary["notes"] + [f"{o.name}: {n}" for o in outcomes for n in o.notes]
    if all_notes:
        lines += ["Notes:", ""] + [f"- {n}" for n in all_notes] + [""]
    lines += ["## Figures", ""]
    if "fig2" in fig:
        lines += [f"![Fig. 2]({fig['fig2']})", "",
                  f"**Fig. 2** — subgradient DD on {STEP_STUDY_DATASET} with constant step sizes "
                  f"{', '.join(f'{a:g}' for a in DD_STEPS)}: left, primal energy above the lowest energy any of "
                  "these runs found, (E - E_best) / |E_best|; right, the lower bound's distance below it, "
                  "(E_best - bound) / |E_best|; both on log axes against CPU seconds (log).", ""]
    if "fig3" in fig:
        lines += [f"![Fig. 3]({fig['fig3']})", "",
                  "**Fig. 3** — energy against CPU time (log), one panel per dataset. The leading methods' final "
                  f"energies differ by {_leading_spread(outcomes)}, invisible on an absolute axis, so the curves "
                  "are the relative excess over the best energy of any method on that dataset, "
                  "(E - E_best) / |E_best|, on a log axis (values below 1e-7, i.e. the best run itself, sit on "
                  "the 1e-7 floor). Dashed: DD's lower bound, drawn as (E_best - bound) / |E_best|. "
                  "ISM is a single point (one pass).", ""]
    if "fig4" in fig:
        lines += [f"![Fig. 4]({fig['fig4']})", "",
                  "**Fig. 4** — maps, one row per dataset: ground truth with the trajectory (simulated data) or "
                  "the Radish reference rendering shown as-is (its frame is not ours), then "
                  + ", ".join(m for m in FIG4_METHODS if m in s["methods"])
                  + f". Black occupied, white free, grey unobserved; cropped to where 98 % of the laser returns "
                  f"fall (plus {CROP_MARGIN_M:g} m); maps wider than a panel are drawn antialiased, so thin walls "
                  "look grey. Full-resolution maps: `maps/`.", ""]
    lines += ["## Results", "",
              "Per dataset and method. *above best*: final energy above the lowest energy any method reached on "
              "that dataset; *t to 1 % / 0.1 %*: CPU seconds until a traced iterate came within that fraction of "
              "it (n/a: never); *gap*: (E - bound) / |E|; accuracy, precision, recall, F1 (occupied class): over "
              "observed cells against the rasterised ground truth (simulated data only). Traces: "
              "`traces/<dataset>_<method>.csv`.", ""]
    for o in outcomes:
        lines += [f"### {o.name}", "", format_metrics_table(o.rows, TABLE)]
        failed = {k: v["error"] for k, v in o.rows.items() if v.get("status") == "failed"}
        lines += [f"- {k} failed: `{v}`" for k, v in failed.items()] + ([""] if failed else [])
    if step_rows:
        lines += [f"### DD step sizes ({STEP_STUDY_DATASET}, Fig. 2)", "",
                  format_metrics_table(step_rows, TABLE[:9] + (("oscillation_pct", "late spread (%)", ".3g"),))]
    lines += ["## Findings", "", "Computed from the numbers above (one run per method, one seed).", ""]
    lines += [f"- {f}" for f in summary["findings"]] + [""]
    return "\n".join(lines)
