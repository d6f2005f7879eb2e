"""Boundary F1 over the cells the log's beams can reach in the true world, beside F1 over the observed cells.

    python scripts/studies/model_choice/visible.py paper-cave,paper-hospital,cave-noise5,cave-noise2cm,cave-posenoise,cave,hospital

The experiment's boundary F1 scores every observed cell (touched by a ray up to its reading) against the floor
plan rasterised "any part of the cell is wall", with everything beyond the bitmap solid. With range noise, long
readings reach cells behind the first true wall: inside the outer wall (solid in the raster, so a map that fills
them gains recall) and inside obstacles drawn as outlines (hollow in the raster, so filling them costs
precision). No beam can see those cells in the true world, and no map can know them. Here a cell counts when
a beam of the log, cast in the true world from the scan's true pose, reaches it: points every quarter cell
along each beam up to its true range, and the point just past it (the wall's cell). The same cells for every
method, then intersected with each map's observed cells as before.
"""

import sys

import numpy as np

from slam_ogm.app.experiment import datasets
from slam_ogm.app.experiment.datasets import load_dataset
from slam_ogm.eval.map_metrics import boundary_f1
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model
from slam_ogm.mapping.solve import run_solver
from slam_ogm.sim.simulator import _cast_scans

WORLDS = {}
_dataset = datasets._dataset


def _keep_world(name, scans, cell_size, source, **kw):
    WORLDS[name] = kw.get("world")
    return _dataset(name, scans, cell_size, source, **kw)


datasets._dataset = _keep_world


def visible_cells(world, scans, grid, every: int = 2) -> np.ndarray:
    """(N,) bool: cells a beam of every `every`-th scan reaches in the true world (see the module doc)."""
    poses = scans.truth if scans.truth is not None else scans.poses
    mx, my = world.pixel_size
    out = np.zeros(grid.n_cells, bool)
    step = grid.resolution / 4
    for t in range(0, scans.n_scans, every):
        ranges = np.empty((1, scans.n_beams))
        _cast_scans(world.occ_up, mx, my, world.outside_occupied, poses[t:t + 1], scans.angles,
                    float(scans.max_range), ranges)
        ranges = ranges[0]
        ranges = np.where(ranges >= scans.max_range, scans.max_range - 1e-6, ranges + 1e-6)
        angles = poses[t, 2] + scans.angles
        d = np.arange(0.0, float(scans.max_range) + step, step)
        reach = d[None, :] <= ranges[:, None]
        dist = np.where(reach, d[None, :], ranges[:, None])  # every beam's end point once more
        xy = np.stack([poses[t, 0] + dist * np.cos(angles)[:, None], poses[t, 1] + dist * np.sin(angles)[:, None]], -1)
        iy, ix = grid.world_to_cell(xy.reshape(-1, 2))
        inside = grid.contains(iy, ix)
        out[grid.flat_index(iy[inside], ix[inside])] = True
    return out


def scores(labels, truth, mask, shape) -> str:
    parts = []
    for tol in (0, 1):
        b = boundary_f1(labels, truth, mask, tolerance=tol, shape=shape)
        parts.append(f"tol{tol} {b['f1']:.4f} (P {b['precision']:.3f} R {b['recall']:.3f})")
    return " | ".join(parts)


def main(names: list[str]) -> None:
    for name in names:
        ds = load_dataset(name, quick=False, resolution=0.05, seed=0, notes=[])
        grid = ds.graph.grid
        visible = None
        for method in ("ism", "bp-max"):
            config = MappingConfig(method=method, resolution=grid.resolution)
            chosen = "ism"
            start_map = None
            if config.calibrates():
                cal = calibrate_model(ds.scans, config, grid)
                start_map = cal.start_map  # as `slam-ogm map` starts the solve
                config = config.with_fitted_model(cal.model, cal.summary())
                chosen = cal.choice["winner"]
            graph = build_graph(ds.scans, config, grid)
            if visible is None:
                visible = visible_cells(WORLDS[name], ds.scans, grid)
            labels = run_solver(graph, config, start_map=start_map).labels
            print(f"{name} {method} ({chosen}): observed {scores(labels, ds.truth, graph.observed, grid.shape)}",
                  flush=True)
            print(f"{name} {method} ({chosen}): visible  {scores(labels, ds.truth, visible & graph.observed, grid.shape)}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1].split(","))
