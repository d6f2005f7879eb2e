"""`slam-ogm evaluate`: a map's figures from its files and its log alone.

energy     the map's forward-model energy for the log's (training) scans, under the model the
           map's record names (`mapping.record.load_map_record`; PCSM with the paper's constants when
           it records none: maps made before the record existed);
within1, within2, median_err
           held-out scan prediction (`scan_prediction`) on the scans `map --hold-out K` (every K-th) or
           `map --hold-out-blocks B` (blocks of B consecutive scans, about 10 % of the log) left out;
auc, n_auc_occupied, n_auc_free, probability_source
           with --auc: the ROC AUC of the map's P(occupied) on those scans (`eval.auc`, the Hilbert-maps
           protocol), from the .npz's probabilities (npz), else a scale-mode image's (image), else the
           labels as 1 / 0 (labels);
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
from ..eval.auc import held_out_auc, label_probabilities
from ..eval.map_metrics import tolerant_f1
from ..eval.scan_prediction import check_hold_out, check_hold_out_blocks, held_out_prediction, split_hold_out
from ..io.trajectory import read_trajectory
from ..mapping.config import MappingConfig
from ..mapping.pipeline import build_graph
from ..mapping.record import load_map_record
from ..maps.files import load_map, load_map_npz, load_map_probabilities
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


def evaluate_map(map_yaml: Path | str, scans: LaserScans, *, hold_out: int | None = None,
                 hold_out_blocks: int | None = None, truth_world=None, poses: str = "log", auc: bool = False) -> dict:
    """The figures of `evaluate` as a dict (key -> number). The held-out scans are those `hold_out` (every K-th)
    or `hold_out_blocks` (blocks of B) name, else those the map's record names."""

    map_yaml = Path(map_yaml)
    if hold_out is not None and hold_out_blocks is not None:
        raise UserError("--hold-out and --hold-out-blocks are two ways to hold scans out: give one")
    grid, labels, observed = load_map(map_yaml)
    record = load_map_record(map_yaml)
    model = record.model
    for note in record.notes:
        print(f"note: {map_yaml.with_suffix('.npz')} {note}", file=sys.stderr)
    if poses != "log":
        scans = scans.with_poses(read_trajectory(poses, n_scans=scans.n_scans)[0])
    recorded = _recorded_hold_out(record.inputs)
    asked = ("hold_out", hold_out) if hold_out is not None else \
        ("hold_out_blocks", hold_out_blocks) if hold_out_blocks is not None else None
    rule = asked or recorded
    if asked is not None and recorded is not None and asked != recorded:
        print(f"note: the map was made with {_flag(recorded)}, scoring {_flag(asked)}", file=sys.stderr)
    held = None
    train = scans
    if rule is not None:
        kind, k = rule
        if kind == "hold_out":
            check_hold_out(k, scans.n_scans)
            train, held = split_hold_out(scans, k)
        else:
            check_hold_out_blocks(k, scans.n_scans)
            train, held = split_hold_out(scans, blocks=k)
    elif auc:
        raise UserError(f"--auc scores held-out scans, and {map_yaml} records none: make the map with "
                        "'map --hold-out-blocks B' (or --hold-out K), or name them with --hold-out-blocks B")
    figures: dict = {}
    graph = build_graph(train, MappingConfig(resolution=grid.resolution, usable_range=record.config.usable_range,
                                             min_chord=record.config.min_chord, model=model), grid)
    figures["energy"] = energy(graph, model, _solver_labels(map_yaml, grid, labels).reshape(-1))
    if held is not None:
        figures.update(held_out_prediction(held, grid, labels, observed))
        figures[rule[0]] = int(rule[1])
        if auc:
            probabilities, source = map_probabilities(map_yaml, grid, labels, observed)
            figures.update(held_out_auc(held, grid, probabilities, observed))
            figures["probability_source"] = source
    if truth_world is not None:
        truth = truth_on_grid(truth_world, grid, observed)
        figures.update(tolerant_f1(labels, truth, observed))
    figures["model"] = model.kind
    return figures


def _recorded_hold_out(inputs: dict) -> tuple[str, int] | None:
    for kind in ("hold_out", "hold_out_blocks"):
        if inputs.get(kind) is not None:
            return kind, int(inputs[kind])
    return None


def _flag(rule: tuple[str, int]) -> str:
    return f"--{rule[0].replace('_', '-')} {rule[1]}"


def _solver_labels(map_yaml: Path, grid: GridSpec, labels: np.ndarray) -> np.ndarray:
    """The labels the solver's energy is of: the .npz's where it is beside the map (a ray traced past its
    reading, as the chord hit shape traces them, takes part in cells the map files show unknown), else the
    map files' (unknown as free)."""
    npz = map_yaml.with_suffix(".npz")
    if npz.is_file():
        data = load_map_npz(npz)
        if data["grid"] == grid:
            return np.asarray(data["labels"], np.uint8)
    return labels


def map_probabilities(map_yaml: Path, grid: GridSpec, labels: np.ndarray, observed: np.ndarray
                      ) -> tuple[np.ndarray, str]:
    """(P(occupied) (N,), source) of a map: its .npz's `probabilities` as the method computed them ("npz"),
    else those its map_server image holds in scale mode ("image", in steps of 1/255), else its labels as
    1 (occupied) and 0 (free), 0.5 unobserved ("labels")."""
    npz = map_yaml.with_suffix(".npz")
    if npz.is_file():
        data = load_map_npz(npz)
        p = data.get("probabilities")
        if p is not None:
            if data["grid"] != grid:
                raise UserError(f"{npz}: its grid {data['grid'].shape} differs from {map_yaml.name}'s {grid.shape}")
            return np.asarray(p, np.float32).reshape(-1), "npz"
    else:
        _, p, _, mode = load_map_probabilities(map_yaml)
        if mode == "scale":
            return p.astype(np.float32).reshape(-1), "image"
    return label_probabilities(labels, observed), "labels"


def format_figures(figures: dict) -> str:
    """key=value on one line; floats to 10 significant digits."""
    def fmt(v):
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if math.isinf(v) else f"{v:.10g}")
        return str(v)
    return " ".join(f"{k}={fmt(v)}" for k, v in figures.items())
