"""The online front end: the batch estimator's pipeline fed scan by scan, with iSAM2's estimate."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_ogm.core.errors import UserError
from slam_ogm.poses import PoseEstimationConfig, ate_rmse, estimate_poses
from slam_ogm.poses.estimate import blind_log
from slam_ogm.poses.online_frontend import OnlineFrontEnd, front_end_for, online_key_scans
from slam_ogm.sim.simulator import simulate
from tests.data import require_data


def online_and_batch(scans):
    blind, reference = blind_log(scans, 0)
    batch = estimate_poses(blind, progress=False)
    fe = front_end_for(blind)
    steps = []
    for s in online_key_scans(blind, front_end=fe):
        s.estimate   # read now: the estimate at this step, not a later one
        steps.append(s)
    return blind, reference, batch, fe, steps


@pytest.fixture(scope="module")
def cave():
    # The paper's 2-minute cave wander (built-in world): odometry drifts 0.4 m, ~90 closures.
    return online_and_batch(simulate("cave", seconds=120.0, seed=0, progress=False))


def test_online_trajectory_is_as_good_as_the_batch_one(cave):
    blind, reference, batch, fe, steps = cave
    online = fe.finish()
    # Measured: wheel odometry 0.385 m, batch 0.0055 m, online (iSAM2 only) 0.0054 m.
    assert ate_rmse(online, reference) <= 1.2 * ate_rmse(batch.poses, reference)
    assert ate_rmse(online, reference) < 0.05 * ate_rmse(blind.odometry, reference)
    # The same key scans as the batch graph, so the final solve gives the batch answer.
    np.testing.assert_array_equal(fe.keyframes, batch.keyframes)
    np.testing.assert_allclose(fe.finish(solve=True), batch.poses, atol=1e-6)


def test_each_key_scan_carries_its_key_and_the_current_estimate(cave):
    blind, reference, batch, fe, steps = cave
    assert [s.number for s in steps] == list(range(len(steps)))
    assert [s.index for s in steps] == list(fe.keyframes)
    for s in steps[::17]:
        assert s.key == X(s.number)
        assert isinstance(s.estimate, gtsam.Values) and s.estimate.size() == s.number + 1
        p = s.estimate.atPose2(s.key)
        np.testing.assert_allclose(s.pose, [p.x(), p.y(), p.theta()])
        assert s.ranges.shape == (blind.n_beams,) and s.angles is blind.angles
    # Closures arrive as they are found, and the totals add up.
    with_closures = [s for s in steps if s.closures]
    assert len(with_closures) > 5
    assert steps[-1].n_closures == sum(len(s.closures) for s in steps)
    assert all(c.accepted and c.i <= s.number and c.j < c.i for s in with_closures for c in s.closures)


def test_a_closure_moves_earlier_poses_in_the_estimate(cave):
    _, _, _, _, steps = cave
    s = next(s for s in steps[1:] if s.closures and s.number > 20)
    before = gtsam.utilities.extractPose2(steps[s.number - 1].estimate)
    after = gtsam.utilities.extractPose2(s.estimate)[: len(before)]
    assert np.max(np.hypot(*(after - before)[:, :2].T)) > 1e-3


def test_key_frame_log_online_matches_batch():
    path = require_data("radish", "intel-corrected.log.gz")
    from slam_ogm.io.carmen.reader import read_carmen
    blind, reference, batch, fe, steps = online_and_batch(read_carmen(path, progress=False).scans.subset(slice(0, 300)))
    # Measured (first 300 scans): odometry 3.25 m, batch 0.0433 m, online 0.0435 m.
    assert ate_rmse(fe.finish(), reference) <= 1.2 * ate_rmse(batch.poses, reference)


def test_front_end_mistakes_are_user_errors():
    with pytest.raises(UserError, match="max_range"):
        OnlineFrontEnd(max_range=0.05)
    fe = OnlineFrontEnd(PoseEstimationConfig(), max_range=10.0)
    pts = np.column_stack([np.linspace(1, 3, 50), np.full(50, 2.0)])
    assert fe.add_scan(pts, odometry=(0.0, 0.0, 0.0)).key == X(0)
    with pytest.raises(UserError, match="every scan or for none"):
        fe.add_scan(pts)


def test_laser_poses_place_the_scans_between_key_scans(cave):
    blind, reference, batch, fe, steps = cave
    np.testing.assert_allclose(fe.laser_pose(), fe._laser[-1])
    np.testing.assert_allclose(fe.laser_pose(7), batch.odometry.poses[7], atol=1e-9)
