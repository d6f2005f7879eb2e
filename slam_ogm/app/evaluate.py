"""`slam-ogm evaluate`: a map's figures from its files and its log alone.

energy     the map's forward-model energy for the log's (training) scans, under the model the
           map's record names (`mapping.record.load_map_record`; PCSM with the paper's constants when
           it records none: maps made before the record existed);
within1, within2, median_err
           held-out scan prediction (`scan_prediction`) on the scans `map --hold-out K` left out;
f1_tol0, f1_tol1, f1_tol2
           occupied F1 against a floor plan with 0, 1 and 2 cells of tolerance (`metrics.boundary_f1`).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from ..core.errors import UserError
from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..eval.map_metrics import tolerant_f1
from ..eval.scan_prediction import check_hold_out, held_out_prediction, split_hold_out
from ..io.trajectory import read_trajectory
from ..mapping.config import MappingConfig
from ..mapping.pipeline import build_graph
from ..mapping.record import load_map_record
from ..maps.files import load_map
from ..model.tables import energy


def truth_on_grid(world, grid: GridSpec, observed: np.ndarray) -> np.ndarray:
    """The floor plan rasterised on the map's grid; an error when it does not overlap the map."""
    x0, x1, y0, y1 = grid.extent
    w, h = world.size
    iy, ix = np.nonzero(np.asarray(observed, bool).reshape(grid.shape))
    if iy.size:  # judge by the part of the map the data saw, not by its margin
        cx = grid.origin[0] + (ix + 0.5) * grid.resolution
        cy = grid.origin[1] + (iy + 0.5) * grid.resolution
        inside = (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        overlaps = bool(inside.any())
    else:
        overlaps = x0 < w and x1 > 0 and y0 < h and y1 > 0
    if not overlaps:
        raise UserError(f"truth {world.name!r} ({w:g} x {h:g} m from (0, 0)) does not overlap the map's observed "
                        f"cells (x {x0:g}..{x1:g}, y {y0:g}..{y1:g} m): wrong --world-size or another frame?")
    return world.rasterise(grid)


def evaluate_map(map_yaml: Path | str, scans: LaserScans, *, hold_out: int | None = None, truth_world=None,
                 poses: str = "log") -> dict:
    """The figures of `evaluate` as a dict (key -> number)."""

    map_yaml = Path(map_yaml)
    grid, labels, observed = load_map(map_yaml)
    record = load_map_record(map_yaml)
    model = record.model
    for note in record.notes:
        print(f"note: {map_yaml.with_suffix('.npz')} {note}", file=sys.stderr)
    if poses != "log":
        scans = scans.with_poses(read_trajectory(poses, n_scans=scans.n_scans)[0])
    recorded_k = record.inputs.get("hold_out")
    k = hold_out if hold_out is not None else recorded_k
    if hold_out is not None and recorded_k is not None and hold_out != recorded_k:
        print(f"note: the map was made with --hold-out {recorded_k}, scoring --hold-out {hold_out}", file=sys.stderr)
    held = None
    train = scans
    if k is not None:
        check_hold_out(k, scans.n_scans)
        train, held = split_hold_out(scans, k)
    figures: dict = {}
    graph = build_graph(train, MappingConfig(resolution=grid.resolution, usable_range=record.config.usable_range,
                                             min_chord=record.config.min_chord, model=model), grid)
    figures["energy"] = energy(graph, model, labels.reshape(-1))
    if held is not None:
        figures.update(held_out_prediction(held, grid, labels, observed))
        figures["hold_out"] = int(k)
    if truth_world is not None:
        truth = truth_on_grid(truth_world, grid, observed)
        figures.update(tolerant_f1(labels, truth, observed))
    figures["model"] = model.kind
    return figures


def format_figures(figures: dict) -> str:
    """key=value on one line; floats to 10 significant digits."""
    def fmt(v):
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if math.isinf(v) else f"{v:.10g}")
        return str(v)
    return " ".join(f"{k}={fmt(v)}" for k, v in figures.items())
