#!/usr/bin/env python3
"""Counting-rule maps: the trade-off between floor-plan F1 and held-out prediction, before any model.

A cell is occupied when it holds at least one reading and readings are at least a share t of the
rays that touch it (readings + passes); the ISM's 2:1 log-odds vote is about t = 0.32. Every 10th
scan is held out; the map of the others is scored by occupied F1 against the floor plan
(tolerance 0 / 1 cell, where there is one) and by the share of held-out beams it predicts within
one cell; for the worlds, the floor plan itself is scored as a map too.

    python scripts/studies/hit_shape/count_rule.py [--datasets builtin,stagecave,intel,aces,csail]
"""

import argparse

import numpy as np

from slam_ogm.eval.map_metrics import quality_metrics
from slam_ogm.eval.scan_prediction import held_out_prediction, split_hold_out
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.locate import find_data
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, grid_for
from slam_ogm.model.sensor import SensorModel
from slam_ogm.sim.simulator import simulate
from slam_ogm.sim.worlds import load_world, stage_world_path

SHARES = (0.02, 0.1, 0.2, 0.32, 0.5, 0.7)
RADISH = {"intel": "intel-corrected", "aces": "aces-corrected", "csail": "csail-corrected",
          "fr101": "freiburg-101-corrected"}


def dataset(name):
    """(scans, world or None), or None when the data is missing."""
    if name == "builtin":  # the regression test's cave
        world = load_world("cave")
        return simulate(world, seconds=25, seed=0, progress=False), world
    if name == "stagecave":
        path = stage_world_path("cave")
        if path is None:
            return None
        world = load_world(path)
        return simulate(world, seconds=120, seed=0, progress=False), world
    path = find_data("radish", RADISH[name] + ".log.gz")
    return None if path is None else (read_carmen(path, progress=False).scans, None)


def count_rule_maps(graph):
    """(readings, touches) per cell: rays whose reading lies in the cell, and rays that cross it at all."""
    n = np.diff(graph.ray_ptr)
    reading = graph.hit & (n > 0)
    readings = np.bincount(graph.ray_cells[graph.free_ends()[reading]], minlength=graph.n_cells)
    return readings, graph.degree()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default="builtin,stagecave,intel,aces,csail")
    args = parser.parse_args()
    # PCSM's graph: rays end in their reading's cell, so a ray's reading edge is its last
    config = MappingConfig(method="ism", model=SensorModel(kind="pcsm"), resolution=0.05)
    for name in args.datasets.split(","):
        data = dataset(name)
        if data is None:
            print(f"{name}: data not found, skipped")
            continue
        scans, world = data
        train, held = split_hold_out(scans, 10)
        grid = grid_for(scans, config)
        graph = build_graph(train, config, grid)
        readings, touches = count_rule_maps(graph)
        truth = world.rasterise(grid) if world is not None else None
        cells = []
        for t in SHARES:
            labels = ((readings >= 1) & (readings >= t * np.maximum(touches, 1))).astype(np.uint8)
            w1 = held_out_prediction(held, grid, labels, graph.observed)["within1"]
            if truth is not None:
                q = quality_metrics(labels, truth, graph.observed, shape=grid.shape)
                cells.append(f"{q['f1']:.3f}/{q['f1_tol1']:.3f} w1 {w1:.3f}")
            else:
                cells.append(f"w1 {w1:.3f}")
        print(f"{name}: " + "; ".join(f"t {t:g}: {c}" for t, c in zip(SHARES, cells)), flush=True)
        if truth is not None:  # the floor plan itself as the map (F1 = 1)
            w1 = held_out_prediction(held, grid, truth.reshape(-1).astype(np.uint8), graph.observed)["within1"]
            print(f"{name}: the floor plan as the map: w1 {w1:.3f}", flush=True)


if __name__ == "__main__":
    main()
