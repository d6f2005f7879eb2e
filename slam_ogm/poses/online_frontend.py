"""The online front end: KISS-ICP odometry frame by frame, key scans into gtsam iSAM2.

Scan by scan, `OnlineFrontEnd.add_scan` registers the scan with the planar KISS-ICP
odometry (`odometry.PlanarOdometry`); when the scan is a key scan (`posegraph.KeyScanSelector`)
it goes into iSAM2 with a `BetweenFactorPose2` from the laser odometry (and one from the
wheel odometry when there is one), and loop closures against earlier visits are searched,
verified and added as they are found - the very `KeyScanGraph` the batch estimator runs,
so closures are verified alike. Each key scan comes back as a `KeyScan`: its gtsam key,
its points, the current iSAM2 estimate and the closures it confirmed.

    from slam_ogm.poses.online_frontend import online_key_scans

    for ks in online_key_scans(scans):               # scans: LaserScans (a log, a simulation)
        mapper.add_scan(ks.key, ks.ranges, ks.angles)
        if ks.number % 10 == 0 or ks.closures:
            mapper.update(ks.estimate)               # gtsam.Values: Pose2 under X(0..k)

Keys are `gtsam.symbol_shorthand.X(k)` for key scan k = 0, 1, ...; `KeyScan.index` is the
scan's index in the log. Scans between key scans are not graph nodes: they ride on the key
scan before them (`OnlineFrontEnd.trajectory()` places every scan so far). Unlike the batch
`estimate_poses`, nothing is solved again at the end: the trajectory is iSAM2's estimate
(`finish(solve=True)` adds the batch's final Levenberg-Marquardt solve with pruning).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from tqdm import tqdm

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..core.se2 import se2_between, se2_compose
from .config import PoseEstimationConfig
from .icp2d import scan_points_2d
from .loop_closure import LoopClosure
from .odometry import PlanarOdometry
from .posegraph import KeyScanGraph, KeyScanSelector, all_scan_poses, odometry_edge


@dataclass
class KeyScan:
    """One key scan as it entered the pose graph.

    key:       its gtsam key, X(number).
    number:    key-scan number k (0, 1, ...).
    index:     the scan's index among the scans given to the front end.
    points:    (M, 2) hit points used for registration, in the sensor frame.
    pose:      (3,) its current estimate (x, y, theta).
    estimate:  iSAM2's estimate of every key scan so far (gtsam.Values, Pose2 under X(0..k)),
               worked out when first read (it costs O(key scans), so a loop that maps every
               N key scans pays for it only then); read it before the next scan goes in.
    closures:  loop closures confirmed at this step (key-scan numbering: closure.j, closure.i);
               a closure may confirm pending ones of earlier key scans, so the list can hold several.
    n_closures: closures accepted so far in total.
    ranges, angles: the scan's readings when it came from a LaserScans (`online_key_scans`),
               else None (ranges as in LaserScans.ranges; invalid readings NaN).
    """

    key: int
    number: int
    index: int
    points: np.ndarray
    pose: np.ndarray
    closures: list[LoopClosure] = field(default_factory=list)
    n_closures: int = 0
    ranges: np.ndarray | None = None
    angles: np.ndarray | None = None
    _graph: KeyScanGraph | None = field(default=None, repr=False)
    _estimate: gtsam.Values | None = field(default=None, repr=False)

    @property
    def estimate(self) -> gtsam.Values:
        if self._estimate is None:
            self._estimate = self._graph.values()
        return self._estimate


class OnlineFrontEnd:
    """KISS-ICP odometry and an iSAM2 pose graph fed one scan at a time.

    max_range, min_range: hits used for registration (see `OdometryConfig.range_limit`);
    start: pose of the first scan (the result is in its frame).
    """

    def __init__(self, config: PoseEstimationConfig = PoseEstimationConfig(), *, max_range: float,
                 min_range: float | None = None, start=(0.0, 0.0, 0.0)) -> None:
        self.config = config
        self.max_range = float(max_range)
        self.min_range = float(config.odometry.min_range if min_range is None else min_range)
        if self.max_range <= self.min_range:
            raise UserError(f"odometry max_range {self.max_range:g} m must exceed min_range {self.min_range:g} m")
        self.start = np.asarray(start, dtype=np.float64).reshape(3)
        self.odometry = PlanarOdometry(config.odometry, self.max_range)
        g = config.graph
        self.selector = KeyScanSelector(g.keyframe_travel, g.keyframe_turn)
        self.graph = KeyScanGraph(g, self.start)
        self._laser: list[np.ndarray] = []      # every scan's laser-odometry pose, in the start's frame
        self._keys: list[int] = []
        self._travel = 0.0
        # Per-scan odometry since the last key scan (its own entry first): what the next edge needs.
        self._since: list[tuple[np.ndarray, float, np.ndarray, np.ndarray | None]] = []
        self._last_wheel: np.ndarray | None = None
        self.n_accepted = 0

    @property
    def n_scans(self) -> int:
        return len(self._laser)

    def add_scan(self, points: np.ndarray, odometry=None) -> KeyScan | None:
        """Register one scan's (M, 2) hit points (sensor frame); returns a KeyScan if it became one.

        odometry: the scan's wheel-odometry pose (x, y, theta) in the odometry's own frame, or
        None; its increments predict the motion (config.odometry.use_wheel_odometry) and give
        the wheel edges (config.graph.wheel_sigmas). Give it for every scan or for none.
        """
        wheel = None if odometry is None else np.asarray(odometry, dtype=np.float64).reshape(3)
        first = not self._laser
        if not first and (wheel is None) != (self._last_wheel is None):
            raise UserError(f"scan {self.n_scans}: wheel odometry must be given for every scan or for none")
        use_wheel = wheel is not None and not first and self.config.odometry.use_wheel_odometry
        prediction = se2_between(self._last_wheel, wheel) if use_wheel else None
        self._last_wheel = wheel
        reg = self.odometry.register(points, prediction)
        pose = se2_compose(self.start, reg.pose)
        motion = None if first else se2_between(self._laser[-1], pose)
        self._laser.append(pose)
        if motion is not None:
            self._travel += float(np.hypot(motion[0], motion[1]))
        self._since.append((pose, reg.fitness, reg.information, wheel))
        if not self.selector.step(motion):
            return None
        edge = None
        if not first:
            laser, fitness, information, wheels = zip(*self._since)
            use = wheel is not None and self.config.graph.wheel_sigmas is not None
            edge = odometry_edge(np.array(laser), np.array(fitness[1:]), np.array(information[1:]),
                                 np.array(wheels) if use else None)
        self._since = self._since[-1:]
        confirmed = self.graph.add(np.asarray(points, dtype=np.float64), self._travel, edge)
        self.n_accepted += len(confirmed)
        self._keys.append(self.n_scans - 1)
        k = self.graph.n - 1
        p = self.graph.isam.calculateEstimatePose2(X(k))
        return KeyScan(key=X(k), number=k, index=self.n_scans - 1, points=points,
                       pose=np.array([p.x(), p.y(), p.theta()]), closures=confirmed, n_closures=self.n_accepted,
                       _graph=self.graph)

    def laser_pose(self, index: int = -1) -> np.ndarray:
        """The laser-odometry pose of scan `index` (default the last one given), in the start's frame:
        where a non-key scan sits relative to its key scan (se2_between of the two)."""
        return self._laser[index].copy()

    @property
    def keyframes(self) -> np.ndarray:
        """Scan indices of the key scans so far."""
        return np.asarray(self._keys, dtype=np.int64)

    def key_poses(self) -> np.ndarray:
        """(K, 3) iSAM2's current estimate of the key scans."""
        return gtsam.utilities.extractPose2(self.graph.values())

    def trajectory(self, key_poses: np.ndarray | None = None) -> np.ndarray:
        """(T, 3) every scan so far, each placed on the key scan before it by the laser odometry."""
        key_poses = self.key_poses() if key_poses is None else key_poses
        return all_scan_poses(key_poses, self.keyframes, np.asarray(self._laser))

    def finish(self, solve: bool = False) -> np.ndarray:
        """The final (T, 3) trajectory: iSAM2's estimate, or with solve=True the batch's final
        Levenberg-Marquardt solve with pruning of inconsistent closures."""
        if not solve:
            return self.trajectory()
        return self.trajectory(gtsam.utilities.extractPose2(self.graph.solve()))

    @property
    def closures(self) -> list[LoopClosure]:
        """Every closure tried so far (key-scan numbering), accepted or not."""
        return self.graph.closures


def online_key_scans(scans: LaserScans, config: PoseEstimationConfig = PoseEstimationConfig(), *,
                     front_end: OnlineFrontEnd | None = None, progress: bool = False) -> Iterator[KeyScan]:
    """Feed a log's scans one by one to an OnlineFrontEnd and yield each key scan.

    Only the first of scans.poses is read (the start pose, as in `estimate_poses`); the wheel
    odometry is scans.odometry when present. Pass `front_end` (made with
    `front_end_for(scans, config)`) to read its trajectory afterwards.
    """
    fe = front_end_for(scans, config) if front_end is None else front_end
    odometry = scans.odometry
    bar = tqdm(total=scans.n_scans, desc="online front end", unit="scan", disable=not progress, leave=False)
    ranges = np.where(scans.valid, scans.ranges, np.nan)
    try:
        for i in range(scans.n_scans):
            ks = fe.add_scan(scan_points_2d(scans, i, fe.max_range, fe.min_range),
                             None if odometry is None else odometry[i])
            bar.update(1)
            if ks is not None:
                bar.set_postfix(keys=ks.number + 1, closures=ks.n_closures, refresh=False)
                ks.ranges, ks.angles = ranges[i], scans.angles
                yield ks
    finally:
        bar.close()


def front_end_for(scans: LaserScans, config: PoseEstimationConfig = PoseEstimationConfig()) -> OnlineFrontEnd:
    """An OnlineFrontEnd with the batch estimator's settings for these scans (range limit, start pose)."""
    return OnlineFrontEnd(config, max_range=config.odometry.range_limit(scans), start=scans.poses[0])
