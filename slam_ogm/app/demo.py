"""`slam-ogm demo`: simulate the built-in world and map it with every method the project has."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..eval.map_metrics import format_metrics_table
from ..io.atomic import atomic_output, ensure_dir
from ..io.jsonfile import write_json
from ..mapping.calibrate import CALIBRATION_SOLVER
from ..mapping.config import MappingConfig
from ..mapping.pipeline import build_graph, calibrate_model, grid_for
from ..sim.simulator import simulate
from ..solvers import DEFAULT_METHOD, available_methods
from ..solvers.warmup import compiling_ahead
from ..viz.plots import map_image, plot_map_rows
from .maprun import describe_calibration, for_method, map_once, panel_title


def run_demo(*, out: Path, world, config: MappingConfig, sim_seconds: float = 120.0) -> dict:
    """Simulate `sim_seconds` in `world` (seed config.seed) and map the run with every method under `config`
    (its resolution, time budget per method, seed), the beam model first fitted to the run."""
    out = Path(out)
    ensure_dir(out)
    print(f"simulating {sim_seconds:g} s of wandering in {world.name!r} ({world.size[0]:g} x {world.size[1]:g} m)")
    # a first run after an install: the calibration's solver compiled meanwhile (not the methods': each
    # compiles before its budget starts, and a child compiling beside a budget would take its CPU)
    with compiling_ahead([(CALIBRATION_SOLVER, config.model, None)]):
        scans = simulate(world, seconds=sim_seconds, seed=config.seed)
        grid = grid_for(scans, config)
        # the forward-model methods' model, fitted here
        calibration = calibrate_model(scans, config, grid)
        config = config.with_fitted_model(calibration.model, calibration.summary())
    graph = build_graph(scans, config, grid)  # as the calibrated model wants the rays traced
    print(describe_calibration(calibration, "the run"))
    truth = world.rasterise(graph.grid)
    observed = graph.observed
    print(f"{scans.n_scans} scans, {graph.n_rays} rays, {graph.n_edges} ray-cell edges, "
          f"grid {graph.grid.nx} x {graph.grid.ny} at {config.resolution} m")
    rows: dict[str, dict] = {}
    panels = [("ground truth + trajectory", map_image(truth, np.ones_like(observed), graph.grid.shape))]
    for method in tqdm(available_methods(), desc="methods", unit="method", leave=False):
        run = map_once(graph, for_method(config, method), out / method, truth=truth)
        rows[method] = run.row
        panels.append((panel_title(run), run.image))
    half = (len(panels) + 1) // 2  # two rows read better than one long strip
    fig = plot_map_rows([(world.name, panels[:half]), ("", panels[half:])], [graph.grid.extent] * 2,
                        out / "maps.png", trajectories=[scans.poses, None])
    table = format_metrics_table({f"{k} (default)" if k == DEFAULT_METHOD else k: v for k, v in rows.items()})
    with atomic_output(out / "metrics.md", "w") as fh:
        fh.write(f"# Demo: {world.name}, {sim_seconds:g} s simulated, {config.resolution} m, "
                 f"{config.max_seconds:g} s (wall clock) per method\n\n")
        fh.write("Forward-model methods use the beam model calibrated on this run; ism is the log-odds baseline; "
                 "(default) is what `slam-ogm map` runs without --method.\n\n")
        fh.write(table + "\n")
    write_json(out / "metrics.json", rows)
    print(table)
    print(f"wrote maps, {fig} and {out / 'metrics.md'}")
    return rows
