"""One entry for recorded data: a CARMEN log or a ROS bag, told by the path, read into LaserScans."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..core.errors import UserError
from ..core.scans import LaserScans
from .carmen.reader import read_carmen
from .ros.common import is_bag
from .ros.reader import read_bag


@dataclass
class Recording:
    """scans: laser poses, odometry and truth; mount: the laser's (x, y, yaw) on the robot;
    summary: the reader's CarmenSummary or BagSummary; poses_are_odometry: the poses are the
    wheel odometry itself (a bag without a pose topic), not corrected or true poses."""

    scans: LaserScans
    mount: tuple[float, float, float]
    summary: object
    is_bag: bool
    poses_are_odometry: bool = False

    @property
    def problems(self) -> bool:
        """Whether the reader skipped anything the user should hear about."""
        s = self.summary
        if self.is_bag:
            return bool(s.n_skipped or s.n_pose_backwards or s.truncated)
        return bool(s.n_malformed or s.truncated)


def read_recording(path: str | os.PathLike, *, strict: bool = False, max_range: float | None = None,
                   laser_offset: float | None = None, scan_topic: str | None = None, odom_topic: str | None = None,
                   pose_topic: str | None = None, progress: bool = True) -> Recording:
    """Read a CARMEN log (laser_offset applies) or a ROS bag (the topic options apply)."""
    path = Path(path)
    if is_bag(path):
        if laser_offset is not None:
            raise UserError(f"{path}: --laser-offset is for CARMEN logs; a bag's laser mount comes from /tf_static")
        bag = read_bag(path, scan_topic=scan_topic, odom_topic=odom_topic, pose_topic=pose_topic, strict=strict,
                       max_range=max_range, progress=progress)
        s = bag.summary
        return Recording(bag.scans, s.laser_mount, s, True, poses_are_odometry=s.pose_source.startswith("odometry"))
    for option, value in (("--scan-topic", scan_topic), ("--odom-topic", odom_topic), ("--pose-topic", pose_topic)):
        if value is not None:
            raise UserError(f"{path}: {option} is for ROS bags (.bag, .db3, .mcap), not CARMEN logs")

    log = read_carmen(path, strict=strict, max_range=max_range, laser_offset=laser_offset, progress=progress)
    return Recording(log.scans, log.summary.laser_offset, log.summary, False)
