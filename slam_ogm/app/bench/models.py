"""`slam-ogm bench --model-cost`: what a sensor model costs each solver per iteration (the target: <= 1.2x PCSM).

On the Stage cave (120 s simulated, 0.05 m; the built-in cave without the shared data), one thread, every
solver runs a few iterations under PCSM, the beam model (normal hit) and the beam model (chord hit, its
rays traced past their readings), each on the graph its model wants; the figure is the median CPU seconds
between trace rows after the first (set-up excluded), median over the repeats, and its ratio to PCSM's.
The beam models' energies come from the stored tables on a graph this size (model.tables.graph_args).
"""

from __future__ import annotations

import math
import statistics

import numba

from ...mapping.config import DEFAULT_RESOLUTION, MappingConfig
from ...mapping.pipeline import build_graph
from ...mapping.solve import run_solver
from ...model.sensor import SensorModel, hit_shape_fields
from ...sim.simulator import simulate
from .common import cave_world, load_average
from .large import _per_iteration

METHODS = {"bp-max": 6, "bp-sum": 6, "dd": 6, "srmp": 6, "mh": 6}


def _models():

    beam = dict(sigma0=0.01, sigma1=0.01, z_max=8.0)  # the calibrated noise of a Stage-like laser, roughly
    return {"pcsm": SensorModel(), "beam-normal": SensorModel("beam", **beam, **hit_shape_fields("normal")),
            "beam-chord": SensorModel("beam", **beam, **hit_shape_fields("chord"))}


def bench_model_cost(repeats: int = 3, seconds: float = 120.0) -> dict:


    world = cave_world()
    scans = simulate(world, seconds=seconds, seed=0)
    out: dict = {"world": world.name, "sim_seconds": seconds, "threads": 1, "load_before": load_average(), "per_iteration_cpu_seconds": {}}
    numba.set_num_threads(1)
    try:
        grid = None
        for name, model in _models().items():
            config = MappingConfig(resolution=DEFAULT_RESOLUTION, model=model)
            graph = build_graph(scans, config, grid)
            grid = graph.grid
            row = {"edges": graph.n_edges}
            for method, iters in METHODS.items():
                run = MappingConfig(method=method, model=model, max_iters=iters, max_seconds=math.inf,
                                    converge_tol=0.0, seed=0)
                run_solver(graph, run)  # compiled, tables built, memory touched
                row[method] = statistics.median(_per_iteration(run_solver(graph, run).trace)[0]
                                                for _ in range(repeats))
            out["per_iteration_cpu_seconds"][name] = row
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    pcsm = out["per_iteration_cpu_seconds"]["pcsm"]
    out["ratio_to_pcsm"] = {name: {m: row[m] / pcsm[m] for m in METHODS}
                            for name, row in out["per_iteration_cpu_seconds"].items() if name != "pcsm"}
    out["load_after"] = load_average()
    return out


def format_model_cost(f: dict) -> list[str]:
    lines = []
    for name, ratios in f["ratio_to_pcsm"].items():
        worst = max(ratios.values())
        lines.append(f"| {name}: CPU per iteration / PCSM's (1 thread, {f['world']}) | "
                     + ", ".join(f"{m} {r:.2f}" for m, r in ratios.items()) + f" | <= 1.2 ({'met' if worst <= 1.2 else 'missed'}) |")
    return lines
