"""Held-out scan prediction against hand-built maps whose predicted ranges are known."""

import math

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.eval.scan_prediction import (
    held_out_block_index,
    held_out_index,
    held_out_prediction,
    predicted_ranges,
    prediction_scores,
    split_hold_out,
)

GRID = GridSpec((0.0, 0.0), 0.1, (20, 40))  # 4 x 2 m


def _wall_map(column: int) -> np.ndarray:
    occ = np.zeros(GRID.shape, bool)
    occ[:, column] = True  # a wall across the whole grid at x in [column/10, column/10 + 0.1)
    return occ


def _scans(ranges, angles, x=0.55, y=1.05):
    return LaserScans(poses=np.array([[x, y, 0.0]] * len(ranges)), ranges=np.array(ranges, np.float32),
                      angles=np.array(angles), max_range=9.0)


def test_a_beam_stops_at_the_middle_of_the_first_occupied_cell():
    # ahead: wall at 3.0-3.1 m, its middle 2.5 m from x = 0.55; behind (angle pi): nothing at all
    m, p = predicted_ranges(_scans([[2.5, 1.0]], [0.0, math.pi]), GRID, _wall_map(30).ravel())
    assert m.tolist() == [2.5, 1.0]
    assert p[0] == pytest.approx(2.5, abs=1e-3) and p[1] == math.inf


def test_no_return_beams_are_not_scored_and_unknown_cells_are_free():
    occ = _wall_map(30) | _wall_map(20)
    observed = np.ones(GRID.shape, bool)
    observed[:, 20] = False  # the nearer wall is unknown: it counts as free
    s = _scans([[2.5, 9.0]], [0.0, 0.1])  # the second beam returned nothing
    f = held_out_prediction(s, GRID, occ.astype(np.uint8), observed)
    assert f["n_beams"] == 1 and f["within1"] == 1.0 and f["median_err"] == pytest.approx(0.0, abs=1e-3)


def test_scores_count_cells_of_error():
    measured = np.array([1.0, 1.0, 1.0, 1.0, 1.0])
    predicted = np.array([1.05, 1.1, 1.15, 1.3, np.inf])  # 0.5, 1, 1.5, 3 cells and no wall
    s = prediction_scores(measured, predicted, 0.1)
    assert s["within1"] == pytest.approx(2 / 5) and s["within2"] == pytest.approx(3 / 5)
    assert s["median_err"] == pytest.approx(0.15) and s["n_no_wall"] == 1 and s["n_beams"] == 5


def test_every_kth_scan_is_held_out():
    assert held_out_index(25, 10).tolist() == [9, 19]
    s = _scans([[1.0]] * 7, [0.0])
    s.poses[:, 0] = np.arange(7)
    train, held = split_hold_out(s, 3)
    assert held.poses[:, 0].tolist() == [2, 5] and train.poses[:, 0].tolist() == [0, 1, 3, 4, 6]
    for bad in (0, 1, -3):
        with pytest.raises(UserError, match="hold-out"):
            held_out_index(10, bad)
    with pytest.raises(UserError, match="no scan"):
        held_out_index(5, 6)


def test_blocks_of_b_the_last_b_of_each_tenth_of_the_log():
    held = held_out_block_index(1200, 40)
    assert held.tolist() == list(range(360, 400)) + list(range(760, 800)) + list(range(1160, 1200))
    # 1000 scans: round(1000 / 400) = 2 parts of 500, the last 40 of each
    assert held_out_block_index(1000, 40).tolist() == list(range(460, 500)) + list(range(960, 1000))
    # a log shorter than 15 blocks' worth: one block, its last B scans (the Radish freiburg log has 292)
    assert held_out_block_index(292, 40).tolist() == list(range(252, 292))
    assert held_out_block_index(1161, 40)[-1] == 1160
    assert held_out_block_index(100, 1).tolist() == held_out_index(100, 10).tolist()  # B = 1: every 10th
    assert held_out_block_index(4000, 40).size == 400  # 10 % of whole periods
    s = _scans([[1.0]] * 25, [0.0])
    s.poses[:, 0] = np.arange(25)
    train, held = split_hold_out(s, blocks=2)
    assert held.poses[:, 0].tolist() == [23, 24] and train.n_scans == 23
    with pytest.raises(UserError, match="too little"):
        held_out_block_index(80, 40)  # half the log held out
    for bad in (0, -1, 2.5):
        with pytest.raises(UserError, match="hold-out-blocks"):
            held_out_block_index(1000, bad)
    with pytest.raises(ValueError):
        split_hold_out(s, 3, blocks=2)
