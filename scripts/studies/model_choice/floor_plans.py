"""Boundary F1 (tolerance 0 and 1 cell) of the default (model chosen per dataset) and the ISM on the
experiment's floor-plan datasets, with precision and recall, and a count of isolated occupied cells.

    python scripts/studies/model_choice/floor_plans.py paper-cave,paper-hospital,cave-noise5,cave-noise2cm,cave-posenoise,cave,hospital
"""

import sys

import numpy as np

from slam_ogm.app.experiment.datasets import load_dataset
from slam_ogm.eval.map_metrics import boundary_f1
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model
from slam_ogm.mapping.solve import run_solver


def isolated(labels, observed, shape) -> int:
    occupied = labels.reshape(shape).astype(bool) & observed.reshape(shape)
    pad = np.pad(occupied, 1)
    neighbours = sum(np.roll(np.roll(pad, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                     if (dy, dx) != (0, 0))[1:-1, 1:-1]
    return int((occupied & (neighbours == 0)).sum())


def main(names: list[str]) -> None:
    for name in names:
        ds = load_dataset(name, quick=False, resolution=0.05, seed=0, notes=[])
        grid = ds.graph.grid
        for method in ("ism", "bp-max"):
            config = MappingConfig(method=method, resolution=grid.resolution)
            chosen = ""
            start_map = None
            if config.calibrates():
                cal = calibrate_model(ds.scans, config, grid)
                start_map = cal.start_map  # as `slam-ogm map` starts the solve
                config = config.with_fitted_model(cal.model, cal.summary())
                chosen = " [" + " ".join(f"{r['name']}={r['within1']:.3f}" for r in cal.choice["candidates"])
                chosen += f" -> {cal.choice['winner']}]"
            graph = build_graph(ds.scans, config, grid)
            labels = run_solver(graph, config, start_map=start_map).labels
            parts = []
            for tol in (0, 1):
                b = boundary_f1(labels, ds.truth, graph.observed, tolerance=tol, shape=grid.shape)
                parts.append(f"tol{tol} F1 {b['f1']:.4f} (P {b['precision']:.3f} R {b['recall']:.3f})")
            print(f"{name} {method}: " + " | ".join(parts) +
                  f", isolated {isolated(labels, graph.observed, grid.shape)}{chosen}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1].split(","))
