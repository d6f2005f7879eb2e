"""Pose estimation: SE(2) metrics, 2-D registration, gtsam value helpers, the full estimator."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.core.scans import LaserScans
from slam_ogm.core.se2 import integrate_motions, relative_motions, se2_between, se2_compose
from slam_ogm.poses import (
    OdometryConfig,
    PoseEstimationConfig,
    PoseGraphConfig,
    align_se2,
    array_to_values,
    ate_rmse,
    estimate_poses,
    evaluate_on_log,
    poses_from_values,
    rpe,
    values_to_array,
)
from slam_ogm.poses.icp2d import build_grid, icp_2d, translation_information, translation_observability
from slam_ogm.poses.metrics import apply_se2
from slam_ogm.sim.simulator import simulate
from tests.data import require_data


def room_points(spacing: float = 0.05) -> np.ndarray:
    """Wall points of a 6 x 4 m box room with a 1 x 0.5 m block in it (no symmetry to alias)."""
    def segment(a, b):
        n = int(np.hypot(b[0] - a[0], b[1] - a[1]) / spacing)
        t = np.linspace(0.0, 1.0, n, endpoint=False)[:, None]
        return np.asarray(a) + t * (np.asarray(b) - np.asarray(a))
    corners = [(0, 0), (6, 0), (6, 4), (0, 4)]
    walls = [segment(corners[k], corners[(k + 1) % 4]) for k in range(4)]
    block = [(4, 1), (5, 1), (5, 1.5), (4, 1.5)]
    walls += [segment(block[k], block[(k + 1) % 4]) for k in range(4)]
    return np.concatenate(walls)


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------

def test_se2_algebra_round_trips():
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-np.pi, np.pi, 20)])
    b = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-np.pi, np.pi, 20)])
    np.testing.assert_allclose(se2_compose(a, se2_between(a, b)), b, atol=1e-12)
    np.testing.assert_allclose(integrate_motions(a[0], relative_motions(a)), a, atol=1e-12)
    # Same convention as gtsam: between(a, b) = a^-1 * b.
    ga, gb = gtsam.Pose2(*a[3]), gtsam.Pose2(*b[3])
    g = ga.between(gb)
    np.testing.assert_allclose(se2_between(a[3], b[3]), [g.x(), g.y(), g.theta()], atol=1e-12)


def test_ate_of_a_rigidly_moved_trajectory_is_zero_after_alignment():
    rng = np.random.default_rng(1)
    steps = np.column_stack([rng.uniform(0.2, 0.5, 200), rng.normal(0, 0.05, 200), rng.normal(0, 0.2, 200)])
    truth = integrate_motions(np.array([1.0, -2.0, 0.3]), steps)
    moved = apply_se2(np.array([5.0, 3.0, 2.0]), truth)
    assert ate_rmse(moved, truth, align=False) > 3.0
    assert ate_rmse(moved, truth) < 1e-9
    # The alignment found is the inverse of the applied motion.
    np.testing.assert_allclose(apply_se2(align_se2(moved, truth), moved), truth, atol=1e-9)


def test_ate_is_the_rms_position_error_when_nothing_can_be_aligned_away():
    truth = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    est = truth.copy()
    est[:, 1] = [0.1, -0.1, -0.1, 0.1]   # zero mean and uncorrelated with x: no rigid motion helps
    assert ate_rmse(est, truth) == pytest.approx(0.1, abs=1e-6)


def test_rpe_hand_examples():
    truth = np.array([[i * 1.0, 0.0, 0.0] for i in range(5)])
    longer = np.array([[i * 1.1, 0.0, 0.0] for i in range(5)])
    assert rpe(longer, truth, 1) == pytest.approx((0.1, 0.0), abs=1e-12)
    assert rpe(longer, truth, 2) == pytest.approx((0.2, 0.0), abs=1e-12)
    # Turning in place 0.1 rad per step more than the truth: rotation error only.
    turning = truth.copy()
    turning[:, 2] = 0.1 * np.arange(5)
    spun = integrate_motions(turning[0], np.tile([1.0, 0.0, 0.1], (4, 1)))
    trans, rot = rpe(spun, integrate_motions(truth[0], np.tile([1.0, 0.0, 0.0], (4, 1))), 1)
    assert trans == pytest.approx(0.0, abs=1e-12) and rot == pytest.approx(0.1, abs=1e-12)
    # Errors of +0.2 and 0 m over two steps: RMSE sqrt(0.02).
    mixed = np.array([[0.0, 0, 0], [1.2, 0, 0], [2.2, 0, 0]])
    assert rpe(mixed, truth[:3], 1)[0] == pytest.approx(math.sqrt(0.02), abs=1e-12)


def test_metrics_reject_bad_input():
    with pytest.raises(UserError, match="one length"):
        ate_rmse(np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(UserError, match="delta"):
        rpe(np.zeros((3, 3)), np.zeros((3, 3)), 3)
    with pytest.raises(UserError, match="NaN"):
        ate_rmse(np.full((3, 3), np.nan), np.zeros((3, 3)))


# ----------------------------------------------------------------------------------------------
# 2-D registration
# ----------------------------------------------------------------------------------------------

def test_icp_recovers_a_known_motion():
    target = room_points()
    true = np.array([0.25, -0.15, math.radians(6.0)])
    # Source = the room seen from `true`: points in the target frame moved into the source frame.
    source = se2_compose(se2_between(true[None, :], np.column_stack([target, np.zeros(len(target))])),
                         np.zeros(3))[:, :2]
    reg = icp_2d(source, build_grid(target, 0.25), np.zeros(3), radii=(1.0, 0.5, 0.25, 0.1))
    np.testing.assert_allclose(reg.pose[:2], true[:2], atol=5e-3)
    assert reg.pose[2] == pytest.approx(true[2], abs=2e-3)
    assert reg.fitness > 0.99
    # Point-to-point alone stalls a few cm off with every point "matched" (evenly spaced wall
    # points pair up one sample off): the point-to-line stage is what makes it exact.
    stuck = icp_2d(source, build_grid(target, 0.25), np.zeros(3), radii=(1.0, 0.5, 0.25, 0.1), line_radius=0.0)
    assert np.hypot(*(stuck.pose[:2] - true[:2])) > 0.02 and stuck.fitness > 0.99


def test_translation_observability_tells_corridors_from_rooms():
    room = room_points()
    assert translation_observability(translation_information(room, np.zeros(3), build_grid(room, 0.25), 0.1)) > 0.3
    x = np.arange(0.0, 10.0, 0.05)
    corridor = np.concatenate([np.column_stack([x, np.zeros_like(x)]), np.column_stack([x, np.full_like(x, 2.0)])])
    info = translation_information(corridor, np.zeros(3), build_grid(corridor, 0.25), 0.1)
    assert translation_observability(info) < 0.01
    # The free direction is along the corridor (x), in the source frame.
    lam, vec = np.linalg.eigh(info)
    assert abs(vec[0, 0]) > 0.99


# ----------------------------------------------------------------------------------------------
# gtsam values
# ----------------------------------------------------------------------------------------------

def test_values_round_trip_and_user_values():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5], [-1.0, 3.0, -2.0]])
    np.testing.assert_allclose(values_to_array(array_to_values(poses), 3), poses)
    np.testing.assert_allclose(poses_from_values(array_to_values(poses), 3), poses)
    plain = gtsam.Values()
    for i, p in enumerate(poses):
        plain.insert(i, gtsam.Pose2(*p))
    plain.insert(gtsam.symbol("l", 0), gtsam.Point2(1.0, 1.0))   # a landmark is ignored
    np.testing.assert_allclose(poses_from_values(plain, 3), poses)


def test_user_values_mistakes_raise_user_errors():
    poses = np.zeros((3, 3))
    with pytest.raises(UserError, match="no pose for scan 3"):
        poses_from_values(array_to_values(poses), 4)
    with pytest.raises(UserError, match="only 2 scans"):
        poses_from_values(array_to_values(poses), 2)
    wrong = gtsam.Values()
    wrong.insert(gtsam.symbol("x", 0), gtsam.Point2(1.0, 1.0))
    with pytest.raises(UserError, match="no Pose2"):
        poses_from_values(wrong, 1)
    with pytest.raises(UserError, match="gtsam.Values"):
        poses_from_values(poses, 3)
    with pytest.raises(UserError, match="empty"):
        poses_from_values(gtsam.Values(), 3)


def test_bad_settings_raise_user_errors():
    with pytest.raises(UserError, match="voxel_size"):
        OdometryConfig(voxel_size=-0.1)
    with pytest.raises(UserError, match="robust kernel"):
        PoseGraphConfig(robust="l1")
    with pytest.raises(UserError, match="loop_sigmas"):
        PoseGraphConfig(loop_sigmas=(0.05, 0.0))


# ----------------------------------------------------------------------------------------------
# The estimator
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cave_run() -> LaserScans:
    # The paper's 2-minute cave wander (1500 scans); odometry drifts 5 % and 2 deg per metre.
    return simulate("cave", seconds=120.0, seed=0, progress=False)


def test_estimate_beats_the_drifting_odometry_on_a_simulated_run(cave_run):
    ev = evaluate_on_log(cave_run, 0)
    # Measured: odometry ATE 0.385 m, pose graph 0.0055 m, ~90 closures.
    assert ev.ate_odometry > 0.2
    assert ev.ate_estimate < 0.02
    assert ev.ate_estimate < 0.1 * ev.ate_odometry
    assert ev.rpe_estimate[1] < ev.rpe_odometry[1]
    assert ev.n_loop_closures > 0
    est = ev.estimate
    assert est.poses.shape == (cave_run.n_scans, 3)
    np.testing.assert_allclose(est.poses[0], cave_run.truth[0], atol=1e-3)   # anchored at the first pose
    np.testing.assert_allclose(poses_from_values(est.values, cave_run.n_scans), est.poses)


def test_estimate_ignores_logged_poses_and_survives_empty_scans(cave_run):
    ranges = np.where(cave_run.valid, cave_run.ranges, np.nan)
    ranges[100:104] = cave_run.max_range        # nothing seen for four scans
    ranges[0] = cave_run.max_range              # nor at the very start
    garbage = cave_run.odometry + np.array([0.0, 0.0, 0.0])
    garbage[1:] += np.random.default_rng(3).normal(0.0, 5.0, (cave_run.n_scans - 1, 3))
    scans = LaserScans(poses=garbage, ranges=ranges, angles=cave_run.angles, max_range=cave_run.max_range,
                       odometry=cave_run.odometry, truth=cave_run.truth)
    cfg = PoseEstimationConfig(graph=PoseGraphConfig(loop_candidates=0))
    est = estimate_poses(scans.subset(slice(0, 300)), config=cfg, progress=False)
    assert np.all(np.isfinite(est.poses))
    assert ate_rmse(est.poses, cave_run.truth[:300]) < ate_rmse(cave_run.odometry[:300], cave_run.truth[:300])


def test_key_frame_log_with_noisy_odometry():
    path = require_data("radish", "intel-corrected.log.gz")
    from slam_ogm.io.carmen.reader import read_carmen
    scans = read_carmen(path, progress=False).scans.subset(slice(0, 200))
    ev = evaluate_on_log(scans, 0)
    # Measured: odometry ATE 2.78 m, laser odometry 0.057 m, pose graph 0.042 m (first 200 scans).
    assert ev.ate_estimate < 0.15 < ev.ate_odometry
    assert ev.ate_estimate < ev.ate_laser_odometry
    # Key scans are 0.5-1 m and 10-20 degrees apart: without the wheel-odometry prediction
    # (constant velocity instead) the registration loses track (measured: 13.8 m).
    blind = PoseEstimationConfig(odometry=OdometryConfig(use_wheel_odometry=False),
                                 graph=PoseGraphConfig(loop_candidates=0))
    assert evaluate_on_log(scans, 0, config=blind).ate_laser_odometry > 1.0


def test_grid_nearest_neighbour_is_the_brute_force_one():
    from slam_ogm.poses.icp2d import _nearest_one
    rng = np.random.default_rng(5)
    points = np.concatenate([room_points(), rng.uniform(-1, 7, (300, 2))])
    for cell in (0.1, 0.25, 1.0):
        g = build_grid(points, cell)
        for q in rng.uniform(-2, 8, (300, 2)):
            for radius in (0.05, 0.3, 2.0):
                k, d2 = _nearest_one(q[0], q[1], g.points, g.x0, g.y0, g.cell, g.nx, g.ny, g.start, g.order, radius)
                d = np.hypot(*(points - q).T)
                if d.min() > radius:
                    assert k == -1
                else:
                    assert k >= 0 and math.sqrt(d2) == pytest.approx(d.min(), abs=1e-12)


def test_drift_distances_stopping_at_the_targets_match_a_full_search():
    from slam_ogm.poses.loop_closure import DriftDistances
    rng = np.random.default_rng(2)
    drift = DriftDistances(0.5)
    for k in range(300):
        drift.add_key(None if k == 0 else float(rng.uniform(0.2, 0.4)))
        if k > 20 and rng.uniform() < 0.2:
            drift.add_closure(int(rng.integers(0, k - 10)), k)
    full = drift.from_key(299, 60.0)
    targets = [int(t) for t in rng.choice(299, 6, replace=False)]
    part = drift.from_key(299, 60.0, targets)
    for t in targets:
        assert part.get(t, math.inf) == full.get(t, math.inf)


def test_an_unsolvable_pose_graph_is_a_one_line_user_error():
    from slam_ogm.poses.posegraph import KeyScanGraph

    class Indeterminate:
        def update(self, *args):
            raise RuntimeError("\nIndeterminate linear system detected while working near variable x1.\nmore")

    graph = KeyScanGraph(PoseGraphConfig(loop_candidates=0), np.zeros(3))
    graph.isam = Indeterminate()
    with pytest.raises(UserError, match=r"key scan 0 \(Indeterminate linear system.*lost track") as e:
        graph.add(room_points(), 0.0, None)
    assert "\n" not in str(e.value)
