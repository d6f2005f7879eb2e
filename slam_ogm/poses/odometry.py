"""Laser odometry: every scan registered against a local map with KISS-ICP, kept in the plane.

KISS-ICP (Vizzo et al., RA-L 2023) is a 3-D point-to-map ICP; a 2-D scan becomes a flat
point cloud (z = 0). `PlanarOdometry` composes the pieces KISS-ICP's own `KissICP` class
composes (its public factories: preprocessor, voxel downsampling, adaptive threshold,
registration, voxel-hash local map) with three changes for planar robots with wheel odometry:

* the constant-velocity prediction is replaced by the wheel-odometry increment when the
  log has one: key-frame logs move 0.5-1 m and 10-20 degrees between scans, far beyond
  what constant velocity predicts;
* a coarse planar ICP against the local map (`icp2d.icp_2d`) refines that prediction
  first: KISS-ICP looks for correspondences only in the neighbouring voxels, so with
  indoor-sized voxels (0.1 m) it cannot pull in a prediction a few degrees off (2 degrees
  move a wall 5 m away 17 cm);
* every registered pose is projected to SE(2) before it enters the map, so z, roll and
  pitch (unobservable or weakly observable from a flat scan) cannot drift.

It takes one scan at a time (`PlanarOdometry.register`), so the online front end and the
batch `run_odometry` share it. Needs kiss-icp >= 1.2 (the preprocessor factory).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.mapping import get_voxel_hash_map
from kiss_icp.preprocess import get_preprocessor
from kiss_icp.registration import get_registration
from kiss_icp.threshold import get_threshold_estimator
from kiss_icp.voxelization import voxel_down_sample
from tqdm import tqdm

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..core.se2 import integrate_motions, relative_motions
from .config import OdometryConfig
from .icp2d import build_grid, icp_2d, inlier_fitness, scan_points_2d, translation_information

# ----------------------------------------------------------------------------------------------
# Configuration and result
# ----------------------------------------------------------------------------------------------


@dataclass
class OdometryResult:
    """Per-scan output of the laser odometry.

    poses:     (T, 3) sensor poses, anchored at `start` (scan 0's pose).
    relative:  (T-1, 3) registered motion from scan t to scan t+1, in scan t's frame.
    fitness:   (T,) fraction of each scan's registration points with a local-map point within
               `fitness_distance`; 0 where there was nothing to register (scan 0, empty scans).
    n_points:  (T,) points each registration used.
    residual:  (T,) RMS distance (m) of those inliers to the local map (NaN for scan 0).
    information: (T, 2, 2) `translation_information` of each registration in its scan's frame:
               how well the walls it matched pin the position, per direction.
    prior:     "wheel odometry" or "constant velocity".
    """

    poses: np.ndarray
    relative: np.ndarray
    fitness: np.ndarray
    n_points: np.ndarray
    residual: np.ndarray
    information: np.ndarray
    prior: str


# ----------------------------------------------------------------------------------------------
# SE(2) <-> homogeneous 4x4
# ----------------------------------------------------------------------------------------------

def se2_to_matrix(pose) -> np.ndarray:
    """4x4 homogeneous transform of a planar pose (x, y, theta)."""
    x, y, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    m = np.eye(4)
    m[0, 0], m[0, 1], m[1, 0], m[1, 1] = c, -s, s, c
    m[0, 3], m[1, 3] = x, y
    return m


def matrix_to_se2(m: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of a 4x4 transform; z, roll and pitch are dropped."""
    return np.array([m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0])])


def lift_to_3d(points_2d: np.ndarray) -> np.ndarray:
    """(M, 3) float64 copy with z = 0, the layout KISS-ICP takes."""
    out = np.zeros((len(points_2d), 3))
    out[:, :2] = points_2d
    return out


# ----------------------------------------------------------------------------------------------
# KISS-ICP in the plane
# ----------------------------------------------------------------------------------------------

def kiss_config(config: OdometryConfig, max_range: float) -> KISSConfig:
    """The KISS-ICP configuration for 2-D scans (no deskewing: a laser sweep is one instant here)."""
    kc = KISSConfig()
    kc.data.max_range = float(max_range)
    kc.data.min_range = float(config.min_range)
    kc.data.deskew = False
    kc.mapping.voxel_size = float(config.voxel_size)
    kc.mapping.max_points_per_voxel = int(config.max_points_per_voxel)
    kc.adaptive_threshold.initial_threshold = float(config.initial_threshold)
    kc.adaptive_threshold.min_motion_th = float(config.min_motion_th)
    kc.adaptive_threshold.fixed_threshold = config.fixed_threshold
    kc.registration.max_num_iterations = int(config.max_iterations)
    kc.registration.convergence_criterion = float(config.convergence)
    kc.registration.max_num_threads = int(config.threads)
    return kc


@dataclass(frozen=True)
class FrameRegistration:
    """One scan registered by `PlanarOdometry`.

    pose:        (x, y, theta) of the scan in the odometry frame (the first scan at the origin).
    fitness:     fraction of the registration points with a local-map point within
                 `fitness_distance`; 0 where there was nothing to register against.
    residual:    RMS distance (m) of those inliers (NaN where there was nothing to register).
    information: (2, 2) `translation_information` in the scan's own axes.
    n_points:    points the registration used.
    """

    pose: np.ndarray
    fitness: float
    residual: float
    information: np.ndarray
    n_points: int


class PlanarOdometry:
    """KISS-ICP in the plane, one scan at a time, built from kiss-icp's public factories.

    `register(points, predicted_motion)` registers one scan's (M, 2) hit points (sensor
    frame) against the local map of the scans before it; predicted_motion (x, y, theta),
    e.g. the wheel-odometry increment since the previous scan, replaces KISS-ICP's
    constant-velocity guess.
    """

    def __init__(self, config: OdometryConfig, max_range: float) -> None:
        self.config = config
        kc = kiss_config(config, max_range)
        self.preprocessor = get_preprocessor(kc)
        self.registration = get_registration(kc)
        self.local_map = get_voxel_hash_map(kc)
        if config.threshold_range is not None and config.fixed_threshold is None:
            # The adaptive threshold turns rotation errors into distances with this lever arm.
            kc = kc.model_copy(deep=True)
            kc.data.max_range = float(config.threshold_range)
        self.adaptive_threshold = get_threshold_estimator(kc)
        self.last_pose = np.eye(4)
        self.last_delta = np.eye(4)

    def register(self, points_2d: np.ndarray, predicted_motion=None) -> FrameRegistration:
        cfg = self.config
        delta = self.last_delta if predicted_motion is None else se2_to_matrix(predicted_motion)
        frame = self.preprocessor.preprocess(lift_to_3d(points_2d), np.zeros(len(points_2d)), delta)
        frame_downsample = voxel_down_sample(frame, 0.5 * cfg.voxel_size)
        source = voxel_down_sample(frame_downsample, 1.5 * cfg.voxel_size)
        sigma = self.adaptive_threshold.get_threshold()
        initial_guess = self.last_pose @ delta
        # Nothing to register against (first scan, or an empty map or scan): the pose is just
        # the prediction, which fitness 0 tells the pose graph.
        fitness, residual = 0.0, math.nan
        information = 0.5 * np.eye(2)
        grid = None
        if not self.local_map.empty() and len(source):
            # Cells a few inlier distances wide: fine queries scan few points, coarse ones more cells.
            grid = build_grid(self.local_map.point_cloud()[:, :2], 2.5 * cfg.fitness_distance)
        if grid is not None and len(cfg.prealign_radii):
            reg = icp_2d(frame_downsample[:, :2], grid, matrix_to_se2(initial_guess), cfg.prealign_radii)
            initial_guess = se2_to_matrix(reg.pose)
        if grid is None:
            new_pose = initial_guess
        else:
            new_pose = self.registration.align_points_to_map(
                points=source, voxel_map=self.local_map, initial_guess=initial_guess,
                max_correspondance_distance=3.0 * sigma, kernel=sigma)
        pose2 = matrix_to_se2(new_pose)
        new_pose = se2_to_matrix(pose2)
        if grid is not None:
            # Scored against the map before this frame joins it, or every scan would fit itself.
            fitness, residual = inlier_fitness(source[:, :2], pose2, grid, cfg.fitness_distance)
            information = translation_information(frame_downsample[:, :2], pose2, grid, cfg.fitness_distance,
                                                  2.5 * cfg.fitness_distance)
        self.adaptive_threshold.update_model_deviation(np.linalg.inv(initial_guess) @ new_pose)
        self.local_map.update(frame_downsample, new_pose)
        self.last_delta = np.linalg.inv(self.last_pose) @ new_pose
        self.last_pose = new_pose
        return FrameRegistration(pose2, fitness, residual, information, len(source))


def run_odometry(scans: LaserScans, config: OdometryConfig = OdometryConfig(), *, start=None,
                 progress: bool = True) -> OdometryResult:
    """Register every scan in order with planar KISS-ICP.

    start: pose of scan 0 (default scans.poses[0], so the result shares the log's frame);
    scans.poses is not used otherwise.
    """
    max_range = config.range_limit(scans)
    if max_range <= config.min_range:
        raise UserError(f"odometry max_range {max_range:g} m must exceed min_range {config.min_range:g} m")
    start = scans.poses[0] if start is None else np.asarray(start, dtype=np.float64).reshape(3)
    odometry = scans.odometry if config.use_wheel_odometry else None
    wheel = None if odometry is None else relative_motions(odometry)
    icp = PlanarOdometry(config, max_range)
    t = scans.n_scans
    body = np.empty((t, 3))
    fitness = np.zeros(t)
    n_points = np.zeros(t, np.int64)
    information = np.empty((t, 2, 2))
    residual = np.full(t, math.nan)
    for i in tqdm(range(t), desc="laser odometry", unit="scan", disable=not progress, leave=False):
        reg = icp.register(scan_points_2d(scans, i, max_range, config.min_range),
                           None if (wheel is None or i == 0) else wheel[i - 1])
        body[i], fitness[i], residual[i], information[i], n_points[i] = (
            reg.pose, reg.fitness, reg.residual, reg.information, reg.n_points)
    relative = relative_motions(body)
    poses = integrate_motions(start, relative)
    return OdometryResult(poses=poses, relative=relative, fitness=fitness, n_points=n_points,
                          residual=residual, information=information,
                          prior="constant velocity" if wheel is None else "wheel odometry")
