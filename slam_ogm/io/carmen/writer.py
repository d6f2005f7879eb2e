"""CARMEN FLASER logs written from LaserScans (simulated runs, converted data); reader.py reads them."""

from __future__ import annotations

import gzip
import os

import numpy as np

from ...core.errors import UserError
from ...core.scans import LaserScans
from ...core.se2 import robot_poses
from ..atomic import atomic_output
from .reader import _RESOLUTION_PARAM, _START_ANGLE_PARAM, _WRITER_HOST


def write_carmen(path: str | os.PathLike, scans: LaserScans, *, odometry: np.ndarray | None = None,
                 mount=(0.0, 0.0, 0.0)) -> None:
    """Write scans as a CARMEN FLASER log that read_carmen reads back to within 0.1 mm / 1e-8 rad.

    mount: the laser's (forward, left, yaw) on the robot, written as the robot_frontlaser_*
    PARAMs; the FLASER, odometry and TRUEPOS poses are the robot's (with the default, the
    laser is at the robot origin and they are the sensor poses).
    `odometry` (T, 3) overrides scans.odometry; without either, the poses fill the
    odometry fields. Ground truth, when present, goes into a TRUEPOS line before each scan.
    The beam geometry is recorded in slam_ogm PARAMs, so any evenly spaced fan survives.
    A path ending in .gz is gzip-compressed. The write is atomic.
    """
    n_scans, n_beams = scans.n_scans, scans.n_beams
    angles = scans.angles
    step = float((angles[-1] - angles[0]) / (n_beams - 1)) if n_beams > 1 else 0.0
    if n_beams > 1 and np.max(np.abs(np.diff(angles) - step)) > 1e-9:
        raise UserError(f"{path}: CARMEN logs need evenly spaced beams; these angles are not")
    if odometry is None:
        odometry = scans.odometry if scans.odometry is not None else scans.poses
    odometry = np.asarray(odometry, dtype=np.float64)
    if odometry.shape != (n_scans, 3) or not np.all(np.isfinite(odometry)):
        raise UserError(f"{path}: odometry must be ({n_scans}, 3) finite poses, got shape {odometry.shape}")
    stamps = scans.timestamps if scans.timestamps is not None else np.zeros(n_scans)
    dx, dy, dth = (float(v) for v in mount)
    if not all(np.isfinite((dx, dy, dth))):
        raise UserError(f"{path}: the laser mount must be finite, got {mount}")
    poses, odometry = robot_poses(scans.poses, mount), robot_poses(odometry, mount)
    truth = None if scans.truth is None else robot_poses(scans.truth, mount)

    head = [f"# CARMEN log written by slam_ogm: {scans.name or 'scans'}, {n_scans} scans of {n_beams} beams",
            "# message formats defined: PARAM TRUEPOS FLASER",
            "# FLASER num_readings [range_readings] x y theta odom_x odom_y odom_theta "
            "ipc_timestamp ipc_hostname logger_timestamp",
            f"PARAM robot_frontlaser_offset {dx!r} nohost 0",
            f"PARAM robot_frontlaser_side_offset {dy!r} nohost 0",
            f"PARAM robot_frontlaser_angular_offset {dth!r} nohost 0",
            f"PARAM robot_front_laser_max {scans.max_range!r} nohost 0",
            f"PARAM {_START_ANGLE_PARAM.format(laser='front')} {float(angles[0])!r} nohost 0",
            f"PARAM {_RESOLUTION_PARAM.format(laser='front')} {step!r} nohost 0"]
    ranges = np.where(scans.valid, scans.ranges.astype(np.float64), np.nan)
    range_fmt = f"FLASER {n_beams} " + "%.4f " * n_beams
    pose_fmt = "%.6f %.6f %.9f %.6f %.6f %.9f %.6f " + _WRITER_HOST + " %.6f"
    true_fmt = "TRUEPOS %.6f %.6f %.9f %.6f %.6f %.9f %.6f " + _WRITER_HOST + " %.6f"
    body = []
    for t in range(n_scans):
        p, o, ts = poses[t], odometry[t], float(stamps[t])
        if truth is not None:
            g = truth[t]
            body.append(true_fmt % (g[0], g[1], g[2], o[0], o[1], o[2], ts, ts))
        body.append(range_fmt % tuple(ranges[t].tolist())
                    + pose_fmt % (p[0], p[1], p[2], o[0], o[1], o[2], ts, ts))
    data = ("\n".join(head + body) + "\n").encode("ascii")
    if str(path).endswith(".gz"):
        data = gzip.compress(data, compresslevel=6, mtime=0)
    with atomic_output(path, "wb") as fh:
        fh.write(data)
