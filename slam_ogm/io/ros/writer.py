"""LaserScans written as a ROS bag (converted logs, simulated runs); rosbag.py reads them back.

Topics (the names a ROS 2 robot uses):

    /scan             sensor_msgs/LaserScan in frame `laser`; every reading as it is (no-return
                      readings keep their value at or above range_max), dropped readings as NaN
    /odom             nav_msgs/Odometry of base_link in `odom`: the wheel odometry (or the poses
                      when the scans have none), and the same as /tf odom -> base_link
    /slam_ogm/poses   geometry_msgs/PoseStamped in `map`: the log's own poses (a simulated run's
                      true poses, a corrected log's); read_bag takes them as the scan poses
    /ground_truth     nav_msgs/Odometry: ground truth, when the scans have it
    /tf_static        base_link -> laser: the laser mount

Poses are robot (base_link) poses in the bag: LaserScans' laser poses composed with the inverse mount.
"""

from __future__ import annotations

import os

import numpy as np

from ...core.errors import UserError
from ...core.scans import LaserScans
from ...core.se2 import robot_poses
from .common import LASER_SCAN, ODOMETRY, POSE_STAMPED, TF_MESSAGE, BagOutput, stamps_to_ns
from .reader import LOG_POSES_TOPIC, TRUTH_TOPICS

SCAN_TOPIC = "/scan"
ODOM_TOPIC = "/odom"
TRUTH_TOPIC = TRUTH_TOPICS[0]
LASER_FRAME = "laser"
BASE_FRAME = "base_link"
_SYNTHETIC_RATE_HZ = 10.0
_NUDGE_NS = 1000


def scan_stamps_ns(scans: LaserScans) -> tuple[np.ndarray, str]:
    """Strictly increasing nanosecond stamps of the scans, and what had to be changed ('' if nothing).

    Bag readers skip scans whose stamps go backwards, so a stamp at or before an earlier one is
    moved just after it (1 us); scans without stamps are stamped at 10 Hz from 0, and scans with
    mostly repeated ones (printed with too few digits) at 10 Hz from their first stamp.
    """
    t = scans.timestamps
    n = scans.n_scans
    if t is None or len(np.unique(t)) < 0.5 * n:
        start = 0.0 if t is None else float(t[0])
        why = "no timestamps" if t is None else "mostly repeated timestamps"
        return (stamps_to_ns(start + np.arange(n) / _SYNTHETIC_RATE_HZ),
                f"{why}: stamped at 10 Hz from {start:.6f} s")
    ns = stamps_to_ns(t)
    step = np.arange(n, dtype=np.int64) * _NUDGE_NS
    fixed = np.maximum.accumulate(ns - step) + step  # the least stamps >= the originals, 1 us apart
    moved = int(np.count_nonzero(fixed != ns))
    return fixed, (f"{moved} stamps at or before an earlier one moved just after it" if moved else "")


def write_bag(path: str | os.PathLike, scans: LaserScans, *, mount=(0.0, 0.0, 0.0),
              odometry: np.ndarray | None = None) -> dict:
    """Write scans as a ROS bag at `path` (.mcap, .db3, .bag or a folder; see slam_ogm.io.ros.common). Atomic.

    mount:    (x, y, yaw) of the laser on the robot (the CARMEN laser offset); the bag's poses are
              the robot's, the laser mount goes to /tf_static.
    odometry: (T, 3) laser poses for /odom, overriding scans.odometry.
    Returns {"topics": {topic: count}, "stamps": what was done to the stamps ('' if nothing)}.
    """
    stamps, stamp_note = scan_stamps_ns(scans)
    odometry = scans.odometry if odometry is None else np.asarray(odometry, dtype=np.float64)
    if odometry is not None and (odometry.shape != (scans.n_scans, 3) or not np.all(np.isfinite(odometry))):
        raise UserError(f"{path}: odometry must be ({scans.n_scans}, 3) finite poses")
    odom = scans.poses if odometry is None else odometry
    with BagOutput(path) as bag:
        odom_robot = robot_poses(odom, mount)
        streams = [mount_messages(bag, stamps[0], mount), scan_messages(bag, scans, stamps),
                   pose_messages(bag, ODOM_TOPIC, ODOMETRY, stamps, odom_robot, "odom"),
                   tf_messages(bag, stamps, odom_robot, "odom"),
                   # Always, even when they equal the odometry: a corrected log's odometry fields repeat
                   # its poses, and read back without this topic they would pass for a real motion prior.
                   pose_messages(bag, LOG_POSES_TOPIC, POSE_STAMPED, stamps, robot_poses(scans.poses, mount), "map")]
        if scans.truth is not None:
            streams.append(pose_messages(bag, TRUTH_TOPIC, ODOMETRY, stamps, robot_poses(scans.truth, mount), "map"))
        counts = bag.write_in_time_order(*streams)
    return {"topics": counts, "stamps": stamp_note}


def mount_messages(bag: BagOutput, stamp_ns: int, mount, base_frame: str = BASE_FRAME):
    """/tf_static base_link -> laser: one message, latched."""
    tf = bag.types[TF_MESSAGE](transforms=[bag.transform(stamp_ns, base_frame, LASER_FRAME, *mount)])
    yield int(stamp_ns), "/tf_static", TF_MESSAGE, tf


def scan_messages(bag: BagOutput, scans: LaserScans, stamps: np.ndarray, topic: str = SCAN_TOPIC):
    """One sensor_msgs/LaserScan per scan, in frame `laser`."""
    angles = scans.angles
    k = scans.n_beams
    step = float((angles[-1] - angles[0]) / (k - 1)) if k > 1 else 0.0
    if k > 1 and np.max(np.abs(np.diff(angles) - step)) > 1e-9:
        raise UserError(f"{bag.path}: LaserScan messages need evenly spaced beams; these angles are not")
    ranges = np.where(scans.valid, scans.ranges, np.float32(np.nan)).astype(np.float32)
    period = float(np.median(np.diff(stamps))) / 1e9 if len(stamps) > 1 else 0.0
    msg_type = bag.types[LASER_SCAN]
    no_intensities = np.zeros(0, dtype=np.float32)
    fixed = dict(angle_min=float(angles[0]), angle_max=float(angles[-1]), angle_increment=step,
                 time_increment=0.0, scan_time=period, range_min=float(scans.min_range),
                 range_max=float(scans.max_range), intensities=no_intensities)
    for t in range(scans.n_scans):
        ns = int(stamps[t])
        yield ns, topic, LASER_SCAN, msg_type(header=bag.header(ns, LASER_FRAME), ranges=ranges[t], **fixed)


def pose_messages(bag: BagOutput, topic: str, msgtype: str, stamps: np.ndarray, robot: np.ndarray,
                  frame: str, child: str = BASE_FRAME):
    """One nav_msgs/Odometry or geometry_msgs/PoseStamped per pose."""
    t = bag.types
    if msgtype == ODOMETRY:
        zero6 = np.zeros(36, dtype=np.float64)
        vec = t["geometry_msgs/msg/Vector3"]
        still = t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=vec(x=0.0, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=0.0)),
            covariance=zero6)

        def build(ns, pose):
            return t[ODOMETRY](header=bag.header(ns, frame), child_frame_id=child,
                               pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=zero6),
                               twist=still)
    else:
        def build(ns, pose):
            return t[POSE_STAMPED](header=bag.header(ns, frame), pose=pose)
    for i, (x, y, yaw) in enumerate(robot.tolist()):
        ns = int(stamps[i])
        yield ns, topic, msgtype, build(ns, bag.pose(x, y, yaw))


def tf_messages(bag: BagOutput, stamps: np.ndarray, robot: np.ndarray, parent: str, child: str = BASE_FRAME):
    """/tf parent -> base_link at every stamp, so viewers place the scans."""
    tf = bag.types[TF_MESSAGE]
    for i, (x, y, yaw) in enumerate(robot.tolist()):
        ns = int(stamps[i])
        yield ns, "/tf", TF_MESSAGE, tf(transforms=[bag.transform(ns, parent, child, x, y, yaw)])
