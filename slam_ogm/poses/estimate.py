"""Sensor poses estimated from the scans: laser odometry, then a pose graph with loop closures.

`estimate_poses` is what `slam-ogm map LOG --poses estimate` calls; `poses_from_values`
takes a user's own gtsam solution instead; `evaluate_on_log` scores the estimator against
reference poses (ground truth, or a corrected log's poses) from seeded noisy odometry.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..core.se2 import se2_between, se2_compose
from ..sim.simulator import simulate_odometry
from .config import PoseEstimationConfig
from .metrics import ate_rmse, rpe
from .odometry import OdometryResult, run_odometry
from .posegraph import LoopClosure, optimize_pose_graph, values_to_array


@dataclass
class PoseEstimate:
    """Estimated sensor poses and how they were obtained.

    poses:      (T, 3) optimised poses, in the frame of the log's first pose.
    values:     the same as gtsam.Values of Pose2 keyed gtsam.symbol('x', i).
    odometry:   the laser odometry alone (before loop closures).
    keyframes:  the scans that were pose-graph nodes (the others follow them rigidly).
    closures:   every loop-closure registration tried, accepted or not (scan indices).
    timings:    seconds spent in "odometry", "pose_graph" and "total".
    chain:      the pose graph's factors but the closures, over the key scans X(k) (`PoseGraphResult.chain`).
    """

    poses: np.ndarray
    values: gtsam.Values
    odometry: OdometryResult
    n_loop_closures: int
    n_loop_rejected: int
    keyframes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    closures: list[LoopClosure] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    chain: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)


def estimate_poses(scans: LaserScans, *, config: PoseEstimationConfig = PoseEstimationConfig(),
                   progress: bool = True) -> PoseEstimate:
    """Estimate every scan's sensor pose from the readings (and the wheel odometry, if any).

    Only the first of scans.poses is read, to anchor the result in the log's frame, so
    maps built from logged and from estimated poses overlay.
    """
    t0 = time.perf_counter()
    odo = run_odometry(scans, config.odometry, progress=progress)
    t1 = time.perf_counter()
    graph = optimize_pose_graph(scans, odo, config.graph, max_range=config.odometry.range_limit(scans),
                                min_range=config.odometry.min_range, progress=progress)
    t2 = time.perf_counter()
    poses = poses_from_values(graph.values, scans.n_scans)
    return PoseEstimate(poses=poses, values=graph.values, odometry=odo, n_loop_closures=graph.n_accepted,
                        n_loop_rejected=graph.n_rejected, keyframes=graph.keyframes, closures=graph.closures,
                        timings={"odometry": t1 - t0, "pose_graph": t2 - t1, "total": t2 - t0}, chain=graph.chain)


def poses_from_values(values: gtsam.Values, n_scans: int) -> np.ndarray:
    """(n_scans, 3) sensor poses from a user's own gtsam.Values of Pose2, one per scan.

    Keys may be gtsam.symbol('x', i), as estimate_poses writes them, or the plain integers
    0..n_scans-1; other variables (landmarks...) are ignored. UserError if a scan has no
    Pose2, the Values has a pose beyond the last scan, or a pose is not finite.
    """
    if not isinstance(values, gtsam.Values):
        raise UserError(f"pose values must be a gtsam.Values, got {type(values).__name__}")
    if values.size() == 0:
        raise UserError("pose values are empty")
    poses = values_to_array(values, n_scans)
    if not np.all(np.isfinite(poses)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(poses), axis=1))[0])
        raise UserError(f"pose values: pose of scan {bad} is not finite")
    return poses


# ----------------------------------------------------------------------------------------------
# Evaluation against reference poses
# ----------------------------------------------------------------------------------------------

@dataclass
class PoseEvaluation:
    """Errors (m, rad) of the input odometry, the laser odometry and the full estimate.

    RPE values are (translation RMSE m, rotation RMSE rad) over `rpe_delta` scans.
    """

    ate_odometry: float
    ate_laser_odometry: float
    ate_estimate: float
    rpe_odometry: tuple[float, float]
    rpe_estimate: tuple[float, float]
    rpe_delta: int
    n_loop_closures: int
    n_loop_rejected: int
    timings: dict[str, float]
    estimate: PoseEstimate = field(repr=False)

    def describe(self) -> str:
        return (f"ATE RMSE: odometry {self.ate_odometry:.3f} m, laser odometry {self.ate_laser_odometry:.3f} m, "
                f"pose graph {self.ate_estimate:.3f} m; RPE({self.rpe_delta}) estimate {self.rpe_estimate[0]:.3f} m "
                f"{math.degrees(self.rpe_estimate[1]):.2f} deg (odometry {self.rpe_odometry[0]:.3f} m "
                f"{math.degrees(self.rpe_odometry[1]):.2f} deg); loop closures {self.n_loop_closures} kept, "
                f"{self.n_loop_rejected} rejected; {self.timings['total']:.1f} s")


def evaluate_on_log(scans: LaserScans, seed: int = 0, *, odometry: str = "auto", rpe_delta: int = 1,
                    config: PoseEstimationConfig = PoseEstimationConfig(), progress: bool = False) -> PoseEvaluation:
    """Estimate poses from the readings and score them against the reference poses.

    The reference and the odometry the estimator sees are `blind_log`'s (seed, odometry):
    the estimator sees the readings, that odometry and the first reference pose, nothing
    else of the reference. RPE is over `rpe_delta` scans.
    """
    blind, reference = blind_log(scans, seed, odometry=odometry)
    odo = blind.odometry
    est = estimate_poses(blind, config=config, progress=progress)
    return PoseEvaluation(ate_odometry=ate_rmse(odo, reference),
                          ate_laser_odometry=ate_rmse(est.odometry.poses, reference),
                          ate_estimate=ate_rmse(est.poses, reference),
                          rpe_odometry=rpe(odo, reference, rpe_delta),
                          rpe_estimate=rpe(est.poses, reference, rpe_delta),
                          rpe_delta=rpe_delta, n_loop_closures=est.n_loop_closures,
                          n_loop_rejected=est.n_loop_rejected, timings=est.timings, estimate=est)


def blind_log(scans: LaserScans, seed: int = 0, *, odometry: str = "auto") -> tuple[LaserScans, np.ndarray]:
    """(scans as an estimator may see them, reference poses) for scoring a pose estimator.

    The reference is scans.truth when present, else scans.poses (e.g. a corrected Radish
    log). odometry: "log" uses scans.odometry; "synthetic" composes the reference's relative
    motions with seeded noise (`simulate_odometry`: 5 % of distance, 2 deg per metre, 2 % of
    turning); "auto" takes the log's when the scans have ground truth (a simulation's
    drifting odometry) and synthesises it otherwise. The blind scans carry the readings, that
    odometry, and as poses the odometry moved to start at the first reference pose.
    """
    reference = scans.truth if scans.truth is not None else scans.poses
    if odometry not in ("auto", "log", "synthetic"):
        raise UserError(f"odometry must be auto, log or synthetic, got '{odometry}'")
    use_log = odometry == "log" or (odometry == "auto" and scans.has_independent_odometry)
    if use_log and scans.odometry is None:
        raise UserError(f"{scans.name or 'scans'}: no odometry in the log to evaluate with")
    # The simulator's noise model, so that logs and simulations are scored alike.
    odo = scans.odometry if use_log else simulate_odometry(reference, seed)
    blind_poses = se2_compose(reference[:1], se2_between(odo[:1], odo))
    blind = LaserScans(poses=blind_poses, ranges=np.where(scans.valid, scans.ranges, np.nan), angles=scans.angles,
                       max_range=scans.max_range, min_range=scans.min_range, timestamps=scans.timestamps,
                       odometry=odo, name=scans.name, _derived=True)
    return blind, reference
