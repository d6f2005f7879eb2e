"""The few fields the bag reader needs, read straight from ROS 2 (little-endian CDR) message bytes.

rosbags' deserialiser builds every nested message object (an Odometry is 8 of them, with two
36-number covariances); reading a pose or a scan this way costs a few struct calls instead.
Offsets follow CDR's rules: each primitive aligned to its size, counted from the end of the
4-byte encapsulation header; strings are a uint32 length (with the NUL) and the bytes.
Anything else (big-endian, ROS 1) goes through rosbags; a message that does not fit raises
ValueError or struct.error, and the caller falls back to rosbags too.
"""

from __future__ import annotations

import struct

import numpy as np

_CDR_LE = b"\x00\x01"
_HEADER = struct.Struct("<iII")     # stamp.sec, stamp.nanosec, frame_id length
_U32 = struct.Struct("<I")
_SCAN = struct.Struct("<7fI")       # angle_min .. range_max, len(ranges)
_POSE = struct.Struct("<7d")        # position x y z, orientation x y z w


def is_fast(raw) -> bool:
    return bytes(raw[:2]) == _CDR_LE


def _align(pos: int, size: int) -> int:
    return pos + (-(pos - 4)) % size


def _string(raw, pos: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(raw, pos)
    end = pos + 4 + n
    if n == 0 or end > len(raw):
        raise ValueError("string runs past the message")
    return bytes(raw[pos + 4:end - 1]).decode("utf-8", "replace"), end


def _header(raw) -> tuple[int, str, int]:
    sec, nanosec, _ = _HEADER.unpack_from(raw, 4)
    frame, end = _string(raw, 12)
    return sec * 1_000_000_000 + nanosec, frame, end


def laser_scan(raw) -> tuple[int, str, tuple[float, float, float, float], np.ndarray]:
    """(stamp ns, frame_id, (angle_min, angle_increment, range_min, range_max), ranges) of a LaserScan."""
    stamp, frame, pos = _header(raw)
    pos = _align(pos, 4)
    a_min, _, inc, _, _, r_min, r_max, n = _SCAN.unpack_from(raw, pos)
    pos += _SCAN.size
    if pos + 4 * n > len(raw):
        raise ValueError("ranges run past the message")
    return stamp, frame, (a_min, inc, r_min, r_max), np.frombuffer(raw, dtype="<f4", count=n, offset=pos)


def pose(raw, odometry: bool) -> tuple[int, str, tuple[float, ...]]:
    """(stamp ns, child_frame_id or '', (x, y, qx, qy, qz, qw)) of an Odometry, PoseStamped or
    PoseWithCovarianceStamped (the pose comes first after the header in all three)."""
    stamp, _, pos = _header(raw)
    child = ""
    if odometry:
        child, pos = _string(raw, _align(pos, 4))
    x, y, _, qx, qy, qz, qw = _POSE.unpack_from(raw, _align(pos, 8))
    return stamp, child, (x, y, qx, qy, qz, qw)
