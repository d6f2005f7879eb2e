"""ROC AUC of held-out scans (the Hilbert-maps protocol): the rank formula by hand and against a pairwise count,
the labelled points along each beam, and hand-built maps whose AUC is known."""

import math

import numpy as np
import pytest

from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.eval.auc import FREE_SHORT, beam_points, held_out_auc, label_probabilities, point_scores, roc_auc

GRID = GridSpec((0.0, 0.0), 0.1, (20, 40))  # 4 x 2 m
ANGLES = np.array([-0.2, 0.0, 0.2])


def pairwise_auc(scores, labels):
    """The definition: the share of (occupied, free) pairs the occupied one wins, ties a half."""
    pos, neg = scores[labels], scores[~labels]
    diff = pos[:, None] - neg[None, :]
    return (np.count_nonzero(diff > 0) + 0.5 * np.count_nonzero(diff == 0)) / diff.size


def test_auc_by_hand_with_ties():
    # sorted: 0.1 (rank 1), 0.4 0.4 0.4 (ranks 2, 3, 4: 3 each), 0.8 (rank 5); positives 0.4, 0.8, 0.4:
    # R = 3 + 5 + 3 = 11, U = 11 - 3 * 4 / 2 = 5, AUC = 5 / (3 * 2)
    scores = np.array([0.1, 0.4, 0.4, 0.8, 0.4])
    labels = np.array([0, 0, 1, 1, 1], bool)
    assert roc_auc(scores, labels) == pytest.approx(5 / 6, abs=1e-15)
    assert roc_auc(np.array([0.3, 0.3, 0.3, 0.3]), np.array([1, 0, 1, 0])) == 0.5  # all tied
    assert roc_auc(np.array([0.0, 0.2, 0.9, 1.0]), np.array([0, 0, 1, 1])) == 1.0
    assert roc_auc(np.array([0.0, 0.2, 0.9, 1.0]), np.array([1, 1, 0, 0])) == 0.0
    assert math.isnan(roc_auc(np.array([0.1, 0.2]), np.array([1, 1])))


@pytest.mark.parametrize("seed", range(4))
def test_auc_is_the_pairwise_count_on_random_data(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 600))
    scores = rng.integers(0, 7, n).astype(np.float32) / 6  # few levels: many ties
    if seed % 2:
        scores = rng.random(n).astype(np.float32)
    labels = rng.random(n) < rng.uniform(0.05, 0.95)
    labels[0], labels[1] = True, False
    assert roc_auc(scores, labels) == pytest.approx(pairwise_auc(scores, labels), abs=1e-12)


def _scans(ranges, x=0.55, y=1.05, theta=0.0, max_range=8.0):
    ranges = np.atleast_2d(np.asarray(ranges, np.float64))
    return LaserScans(poses=np.tile([x, y, theta], (len(ranges), 1)), ranges=ranges,
                      angles=ANGLES[:ranges.shape[1]], max_range=max_range)


def test_free_points_every_cell_from_the_sensor_to_0_1_m_short_then_the_end_point():
    scans = _scans([[2.53, 8.0, 0.34], [0.05, 1.0, 0.1]], theta=0.3)  # 8.0: no return; 0.05: too short to be free
    cell, occupied, dist, beam = beam_points(scans, GRID)
    hits = np.flatnonzero(scans.hit.reshape(-1))
    assert sorted(set(beam.tolist())) == hits.tolist()  # the no-return beam (flat index 1) gives no point
    for b, r in zip(hits, scans.ranges.reshape(-1)[hits].astype(float)):
        on = beam == b
        free, end = dist[on & ~occupied], dist[on & occupied]
        n_free = int(np.floor((r - FREE_SHORT) / 0.1 + 1e-9)) + 1 if r >= FREE_SHORT else 0
        np.testing.assert_allclose(free, 0.1 * np.arange(n_free), atol=1e-12)
        assert np.all(free <= r - FREE_SHORT + 1e-9)  # never within 0.1 m of the end
        assert end.tolist() == pytest.approx([r])  # one occupied point, at the end
        assert occupied[on][-1] and not occupied[on][:-1].any()
    # each point's cell is the one it lies in
    t, k = np.divmod(beam, scans.n_beams)
    a = scans.poses[t, 2] + scans.angles[k]
    iy, ix = GRID.world_to_cell(np.stack([scans.poses[t, 0] + dist * np.cos(a),
                                          scans.poses[t, 1] + dist * np.sin(a)], axis=1))
    np.testing.assert_array_equal(cell, np.where(GRID.contains(iy, ix), GRID.flat_index(iy, ix), -1))
    # the 0.34 m beam: free at 0, 0.1, 0.2 (0.24 is its last allowed distance), end at 0.34
    assert dist[beam == hits[1]].tolist() == pytest.approx([0.0, 0.1, 0.2, 0.34])


def _wall_scans():
    """Beams from (0.55, 1.05) ending at x = 3.05, the middle of column 30."""
    return _scans([(3.05 - 0.55) / np.cos(ANGLES)] * 2)


def _wall_probabilities():
    p = np.full(GRID.shape, 0.2, np.float32)  # free space in front of the wall
    p[:, 30] = 0.9  # the wall
    p[:, 31:] = 0.95  # behind it: a point placed past the end scores above the wall
    return p


def test_the_right_map_scores_one_and_breaking_the_labels_shows():
    held = _wall_scans()
    observed = np.ones(GRID.shape, bool)
    f = held_out_auc(held, GRID, _wall_probabilities(), observed)
    assert f["auc"] == 1.0 and f["n_auc_occupied"] == 6
    # 2 scans x 3 beams x 25 free points: 0, 0.1, ... 2.4 (ahead: 2.5 - 0.1 m; slanted: 2.551 - 0.1 m)
    assert f["n_auc_free"] == 2 * 3 * 25
    # free points up to the end itself (short = 0) reach the wall's cell: ties with the end points
    assert held_out_auc(held, GRID, _wall_probabilities(), observed, short=0.0)["auc"] < 1.0
    # a map that puts the wall one cell early loses its free points to it
    early = _wall_probabilities()
    early[:, 29] = 0.9
    assert held_out_auc(held, GRID, early, observed)["auc"] < 1.0
    # and one that calls the wall free and the room occupied scores 0
    assert held_out_auc(held, GRID, 1.0 - _wall_probabilities(), observed)["auc"] == 0.0


def test_cells_never_observed_and_points_off_the_grid_score_a_half():
    p = _wall_probabilities()
    observed = np.ones(GRID.shape, bool)
    p[:, 10] = 0.99  # a confident wall the map never saw: its score must not count
    observed[:, 10] = False
    assert held_out_auc(_wall_scans(), GRID, p, observed)["auc"] == 1.0
    scores = point_scores(np.array([-1, 10, 11]), p.reshape(-1), observed.reshape(-1))
    assert scores.tolist() == [0.5, 0.5, pytest.approx(0.2)]


def test_labels_as_probabilities():
    labels = np.array([1, 0, 1, 0], np.uint8)
    observed = np.array([True, True, False, False])
    assert label_probabilities(labels, observed).tolist() == [1.0, 0.0, 0.5, 0.5]
    # a binary map: end points in occupied cells, free points in free ones -> still 1
    lab = (_wall_probabilities() >= 0.9).astype(np.uint8)
    lab[:, 31:] = 0
    assert held_out_auc(_wall_scans(), GRID, label_probabilities(lab, np.ones(GRID.shape, bool)),
                        np.ones(GRID.shape, bool))["auc"] == 1.0
