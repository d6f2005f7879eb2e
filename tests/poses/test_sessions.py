"""Several sessions in one pose graph: a simulated run cut in two, the second half moved, placed back from a
rough guess and joined in gtsam; a session of another world, or one given a wild guess, reported and left out."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.core.se2 import se2_between, se2_compose, se2_inverse, wrap_angle
from slam_ogm.poses.estimate import estimate_poses
from slam_ogm.poses.sessions import SessionConfig, in_frame, join_sessions
from slam_ogm.sim.simulator import simulate

MOVE = np.array([0.8, -0.5, math.radians(12.0)])  # where the second half's log frame is moved to
TRUTH = se2_inverse(MOVE)                          # so its frame lies here in the first half's


@pytest.fixture(scope="module")
def halves():
    run = simulate("cave", seconds=40.0, seed=0, progress=False)
    h = run.n_scans // 2
    first, second = run.subset(np.arange(h)), run.subset(np.arange(h, run.n_scans))
    first.name, second.name = "first", "second"
    moved = in_frame(second, MOVE)
    other = simulate("office", seconds=15.0, seed=1, progress=False)
    other.name = "office"
    estimates = {s.name: estimate_poses(s, progress=False) for s in (first, moved, other)}
    return first, second, moved, other, estimates


def _guess(dx, dy, ddeg):
    """The true placement, off by (dx, dy) m and ddeg degrees."""
    return se2_compose(np.array([dx, dy, math.radians(ddeg)]), TRUTH)


@pytest.mark.parametrize("error", [(0.3, 0.0, 5.0), (-0.21, -0.21, -5.0)])
def test_the_moved_half_is_placed_within_5_cm_and_1_degree(halves, error):
    first, second, moved, _, estimates = halves
    joint = join_sessions([first, moved], [_guess(*error)], estimates=[estimates["first"], estimates["second"]])
    placement = joint.placements[1]
    assert placement.placed, placement.reason
    # every scan of the second half lands where the first half's frame (the truth's) has it
    err = np.hypot(*(joint.poses[1][:, :2] - second.truth[:, :2]).T)
    turn = np.degrees(np.abs(wrap_angle(joint.poses[1][:, 2] - second.truth[:, 2])))
    assert np.median(err) < 0.05 and np.median(turn) < 1.0, (np.median(err), np.median(turn))
    assert np.hypot(*(joint.poses[0][:, :2] - first.truth[:, :2]).T).max() < 0.05
    # the placement itself, at the session's middle
    mid = moved.poses[len(moved.poses) // 2]
    off = se2_between(se2_compose(TRUTH, mid), se2_compose(placement.transform, mid))
    assert math.hypot(off[0], off[1]) < 0.05 and abs(math.degrees(off[2])) < 1.0, off
    # joined in gtsam: one Values over both sessions' key scans, and closures between them
    assert joint.values.size() == joint.offsets[1] + len(estimates["second"].keyframes)
    assert placement.closures >= 3 and placement.agree >= SessionConfig().min_agree


def test_a_session_that_cannot_be_placed_is_reported_by_name_and_the_others_are_mapped(halves):
    first, second, moved, other, estimates = halves
    # another world, given as its guess the first half's own frame
    joint = join_sessions([first, other, moved], [None, _guess(0.3, 0.0, 5.0)],
                          estimates=[estimates["first"], estimates["office"], estimates["second"]])
    office, placed = joint.placements[1], joint.placements[2]
    assert not office.placed and joint.poses[1] is None
    assert office.describe().startswith("office: not placed: ") and "\n" not in office.describe()
    assert placed.placed and np.median(np.hypot(*(joint.poses[2][:, :2] - second.truth[:, :2]).T)) < 0.05
    # the right session under a wildly wrong guess: 5 m and 90 degrees off
    wild = join_sessions([first, moved], [_guess(5.0, 3.0, 90.0)],
                         estimates=[estimates["first"], estimates["second"]])
    assert not wild.placements[1].placed and wild.poses[1] is None and wild.poses[0] is not None
    assert wild.placed == [0]


def test_guesses_are_checked(halves):
    first, _, moved, _, estimates = halves
    with pytest.raises(UserError, match="one for each session after the first"):
        join_sessions([first, moved], [None, None], estimates=[estimates["first"], estimates["second"]])
    with pytest.raises(UserError, match="three finite numbers"):
        join_sessions([first, moved], [(0.0, math.nan, 0.0)], estimates=[estimates["first"], estimates["second"]])
