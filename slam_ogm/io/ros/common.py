"""The ROS side shared by bag readers and writers: message types, stamps, yaw <-> quaternion, bag output.

Built on the pure-Python `rosbags` library (no ROS install). Bags are told by their path:

    NAME.mcap   ROS 2, MCAP storage (one file; Foxglove opens it, `ros2 bag play` replays it)
    NAME.db3    ROS 2, sqlite3 storage (one file)
    NAME.bag    ROS 1
    NAME/       a ROS 2 bag folder (metadata.yaml beside its storage files); written as MCAP

`BagOutput` writes any of these atomically: rosbags writes into a staging folder beside the
target, and only a complete bag is renamed into place.
"""

from __future__ import annotations

import heapq
import os
import shutil
from pathlib import Path

import numpy as np

from ...core.errors import UserError
from ..atomic import publish_staged, staging_folder

BAG_SUFFIXES = (".mcap", ".db3", ".bag")
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
PATH = "nav_msgs/msg/Path"
POSE_TYPES = (ODOMETRY, POSE_STAMPED, POSE_COVARIANCE)

# ROS 1's typestore in rosbags lacks tf2_msgs; its definition is one line.
_TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"
_NS = 1_000_000_000


def is_bag(path: str | os.PathLike) -> bool:
    """True for a path that names a ROS bag (by suffix, or a folder holding metadata.yaml)."""
    path = Path(path)
    return path.suffix.lower() in BAG_SUFFIXES or (path.is_dir() and (path / "metadata.yaml").exists())


def typestore(ros1: bool = False):
    """The message types of ROS 2 Humble, or of ROS 1 Noetic (with tf2_msgs added)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(_TF_MESSAGE_MSG, TF_MESSAGE))
    return store


def stamps_to_ns(seconds: np.ndarray) -> np.ndarray:
    """Seconds (float64) to whole nanoseconds, rounded: microsecond stamps survive exactly."""
    return np.round(np.asarray(seconds, dtype=np.float64) * _NS).astype(np.int64)


def ns_to_seconds(ns: np.ndarray) -> np.ndarray:
    """Nanoseconds to float64 seconds, whole seconds first so large epochs keep their microseconds."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // _NS).astype(np.float64) + (ns % _NS).astype(np.float64) / _NS


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by `yaw` about z."""
    return 0.0, 0.0, float(np.sin(0.5 * yaw)), float(np.cos(0.5 * yaw))


class BagOutput:
    """A bag being written; published complete on a clean exit, never half-written.

        with BagOutput(path) as bag:
            bag.write("/scan", LASER_SCAN, stamp_ns, message)

    `bag.types` holds the message classes of the bag's ROS version; `bag.header(ns, frame)`
    and `bag.time(ns)` build headers and stamps for either version.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        self.kind = {".mcap": "mcap", ".db3": "sqlite3", ".bag": "ros1"}.get(suffix, "folder")
        self.ros1 = self.kind == "ros1"
        if self.path.exists() and not (self.kind == "folder" and is_bag(self.path)) \
                and not (self.kind != "folder" and self.path.is_file()):
            raise UserError(f"{self.path}: exists and is not a bag this would replace; choose another name")
        self.store = typestore(self.ros1)
        self.types = self.store.types
        self._has_seq = "seq" in self.types["std_msgs/msg/Header"].__dataclass_fields__
        self._connections: dict[tuple[str, str], object] = {}
        self._serialize = self.store.serialize_ros1 if self.ros1 else self.store.serialize_cdr
        self._writer = None
        self._staging = None

    # ---------------------------------------------------------------- message helpers
    def time(self, ns: int):
        ns = int(ns)
        return self.types["builtin_interfaces/msg/Time"](sec=ns // _NS, nanosec=ns % _NS)

    def header(self, ns: int, frame_id: str):
        header = self.types["std_msgs/msg/Header"]
        if self._has_seq:
            return header(seq=0, stamp=self.time(ns), frame_id=frame_id)
        return header(stamp=self.time(ns), frame_id=frame_id)

    def pose(self, x: float, y: float, yaw: float):
        t = self.types
        qx, qy, qz, qw = yaw_to_quaternion(yaw)
        return t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                           orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))

    def transform(self, ns: int, parent: str, child: str, x: float, y: float, yaw: float):
        t = self.types
        qx, qy, qz, qw = yaw_to_quaternion(yaw)
        return t["geometry_msgs/msg/TransformStamped"](
            header=self.header(ns, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=0.0),
                rotation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))

    # ---------------------------------------------------------------- writing
    def write(self, topic: str, msgtype: str, ns: int, message) -> None:
        key = (topic, msgtype)
        conn = self._connections.get(key)
        if conn is None:
            extra = {"latching": 1} if self.ros1 and topic == "/tf_static" else {}
            if not self.ros1 and topic == "/tf_static":
                extra = {"offered_qos_profiles": [_latched_qos()]}
            conn = self._connections[key] = self._writer.add_connection(topic, msgtype, typestore=self.store,
                                                                        **extra)
        self._writer.write(conn, int(ns), self._serialize(message, msgtype))

    def write_in_time_order(self, *streams) -> dict[str, int]:
        """Write message streams, each yielding (ns, topic, msgtype, message) in time order, merged as a
        recorder would have written them; returns the count per topic (in order of first appearance)."""
        counts: dict[str, int] = {}
        for ns, topic, msgtype, message in heapq.merge(*streams, key=lambda m: m[0]):
            self.write(topic, msgtype, ns, message)
            counts[topic] = counts.get(topic, 0) + 1
        return counts

    def __enter__(self) -> "BagOutput":
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        self._staging = staging_folder(self.path)
        name = self.path.stem if self.kind != "folder" else self.path.name
        try:
            if self.ros1:
                self._writer = Writer1(self._staging / f"{name}.bag")
            else:
                plugin = StoragePlugin.SQLITE3 if self.kind == "sqlite3" else StoragePlugin.MCAP
                self._writer = Writer2(self._staging / name, version=Writer2.VERSION_LATEST, storage_plugin=plugin)
            self._writer.open()
        except BaseException:
            shutil.rmtree(self._staging, ignore_errors=True)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        staging, self._staging = self._staging, None
        try:
            if exc_type is not None:
                self._writer.abort()
                return
            try:
                self._writer.close()
            except OSError as e:
                raise UserError(f"cannot write {self.path}: {e.strerror or e}") from None
            name = self.path.stem if self.kind != "folder" else self.path.name
            if self.ros1:
                built = staging / f"{name}.bag"
            elif self.kind == "folder":
                built = staging / name
            else:
                built = staging / name / f"{name}{'.db3' if self.kind == 'sqlite3' else '.mcap'}"
            publish_staged(built, self.path)
        finally:
            shutil.rmtree(staging, ignore_errors=True)


def _latched_qos():
    """Transient-local durability, as robot_state_publisher offers /tf_static, so late subscribers get it."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=zero, lifespan=zero,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=zero,
               avoid_ros_namespace_conventions=False)
