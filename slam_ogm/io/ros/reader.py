"""ROS bags read into LaserScans, as the CARMEN reader does for logs (rosbag_writer.py writes them).

ROS 1 `.bag`, ROS 2 `.db3` (sqlite3) and `.mcap` files and ROS 2 bag folders are read with the
pure-Python `rosbags` library. What becomes of each topic:

    sensor_msgs/LaserScan   the scans: angle_min + angle_increment * k is the beam fan; readings
                            at or above range_max and +inf are no-return beams (free space up to
                            the max range); -inf ("too close"), NaN and readings below range_min
                            are dropped, as REP 117 defines them.
    nav_msgs/Odometry       the wheel odometry (a motion prior), interpolated to each scan's stamp.
    a pose topic            the log's poses (geometry_msgs/PoseStamped, PoseWithCovarianceStamped or
                            nav_msgs/Odometry, e.g. from another SLAM system), interpolated likewise;
                            without one the poses are the odometry. Bags slam_ogm writes carry their
                            log's poses on /slam_ogm/poses, which is used when present.
    /ground_truth           (or /base_pose_ground_truth, Stage's) ground truth for scoring.
    /tf_static              the laser's mount: the transform from the odometry's child frame (default
                            base_link) to the scan's frame_id. Poses and odometry are robot poses
                            in the bag and laser poses in LaserScans.

Topics are found by type when there is one of each; several candidates are an error that lists
them. Scans whose beam fan differs from the first scan's, whose stamps go backwards, that lie
outside the time span of the poses, or that cannot be decoded are skipped and counted
(`strict` raises at the first). Every problem raises UserError; nothing else escapes.
"""

from __future__ import annotations

import logging
import math
import os
import struct
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.errors import UserError
from ...core.progress import reading_bar
from ...core.scans import LaserScans
from ...core.se2 import se2_compose, wrap_angle
from ..trajectory import yaw_from_quaternion
from . import cdr
from .common import LASER_SCAN, ODOMETRY, POSE_TYPES, TF_MESSAGE, is_bag, ns_to_seconds, typestore

log = logging.getLogger(__name__)

LOG_POSES_TOPIC = "/slam_ogm/poses"
TRUTH_TOPICS = ("/ground_truth", "/base_pose_ground_truth")
DEFAULT_BASE_FRAME = "base_link"
_END_SLACK = 0.05  # seconds
_FAN_TOLERANCE = 1e-6  # radians: a beam fan that moves less than this is the same fan


@dataclass
class BagSummary:
    """What read_bag found in a bag, and what it had to skip."""

    path: str
    topics: dict[str, str] = field(default_factory=dict)   # topic -> message type
    scan_topic: str = ""
    odom_topic: str | None = None
    pose_topic: str | None = None
    truth_topic: str | None = None
    pose_source: str = ""            # what the scan poses are: a pose topic, the odometry, or "" (none)
    frame_id: str = ""
    base_frame: str = ""
    laser_mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_source: str = ""
    n_scan_messages: int = 0
    n_scans: int = 0
    n_beams: int = 0
    angle_min: float = 0.0
    angle_increment: float = 0.0
    range_min: float = 0.0
    range_max: float = 0.0
    n_skipped_geometry: int = 0
    n_skipped_backwards: int = 0
    n_skipped_no_pose: int = 0
    n_undecodable: int = 0
    truncated: str = ""              # why the file was read only up to some point ('' if whole)
    n_pose_backwards: int = 0
    n_no_return: int = 0
    n_too_close: int = 0
    n_nan: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def n_skipped(self) -> int:
        return self.n_skipped_geometry + self.n_skipped_backwards + self.n_skipped_no_pose + self.n_undecodable

    def headline(self) -> str:
        """One line: what was read, from which topics, and how many scans were skipped."""
        share = 100.0 * self.n_no_return / max(1, self.n_scans * self.n_beams)
        extra = f"; skipped {self.n_skipped} of {self.n_scan_messages} scans" if self.n_skipped else ""
        extra += "; truncated" if self.truncated else ""
        return (f"{Path(self.path).name}: {self.n_scans} scans x {self.n_beams} beams from {self.scan_topic}; "
                f"poses: {self.pose_source or 'none'}; max range {self.range_max:g} m: {self.n_no_return} no-return "
                f"readings ({share:.2g} %); laser mount {tuple(round(v, 4) for v in self.laser_mount)}{extra}")

    def describe(self) -> str:
        """A few human-readable lines for logs and the CLI."""
        lines = [f"{self.path}: {self.n_scans} scans of {self.n_beams} beams from {self.scan_topic} "
                 f"({self.n_scan_messages} messages); poses: {self.pose_source or 'none'}; "
                 f"odometry: {self.odom_topic or 'none'}; truth: {self.truth_topic or 'none'}",
                 f"  beams from {self.angle_min:.6g} rad every {self.angle_increment:.6g} rad, range "
                 f"{self.range_min:g}..{self.range_max:g} m; {self.n_no_return} no-return, {self.n_too_close} "
                 f"too close, {self.n_nan} NaN readings; laser mount {self.laser_mount} ({self.mount_source})"]
        for count, what in ((self.n_skipped_geometry, "with a beam fan other than the first scan's"),
                            (self.n_skipped_backwards, "whose stamps go backwards"),
                            (self.n_skipped_no_pose, "outside the time span of the poses"),
                            (self.n_undecodable, "that could not be decoded")):
            if count:
                lines.append(f"  skipped {count} scans {what}")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


@dataclass
class BagLog:
    """A read bag: the scans (laser poses, odometry and truth at the scan stamps) and what was found."""

    scans: LaserScans
    summary: BagSummary


class _Problems:
    def __init__(self, path: Path, strict: bool) -> None:
        self.path, self.strict = path, strict

    def skip(self, count: int, what: str) -> int:
        if count and self.strict:
            raise UserError(f"{self.path}: {count} {what} (strict)")
        return count


@dataclass
class _Poses:
    """Pose messages of one topic, in arrival order: stamps (ns) and robot poses."""

    stamps: list[int] = field(default_factory=list)
    rows: list[tuple[float, ...]] = field(default_factory=list)  # x, y, qx, qy, qz, qw
    child_frame: str = ""

    def add(self, fields, bag_ns: int) -> None:
        stamp, child, row = fields
        self.stamps.append(stamp if stamp else bag_ns)
        self.rows.append(row)
        if child and not self.child_frame:
            self.child_frame = _frame(child)


def read_bag(path: str | os.PathLike, *, scan_topic: str | None = None, odom_topic: str | None = None,
             pose_topic: str | None = None, truth_topic: str | None = None, strict: bool = False,
             max_range: float | None = None, min_range: float | None = None, base_frame: str | None = None,
             progress: bool = True) -> BagLog:
    """Read a ROS bag into LaserScans (see the module doc for what each topic becomes).

    scan_topic, odom_topic, pose_topic, truth_topic: topic names; default: found by type.
    max_range, min_range: override the LaserScan's range_max / range_min.
    base_frame: the robot frame the laser mount is looked up from (default: the odometry's
                child_frame_id, else base_link).
    strict: raise at the first skipped scan or pose message instead of counting it.
    """
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such bag")
    if not is_bag(path):
        raise UserError(f"{path}: not a ROS bag (expected .bag, .db3, .mcap or a bag folder with metadata.yaml)")
    for name, value in (("max_range", max_range), ("min_range", min_range)):
        if value is not None and not (math.isfinite(value) and value >= 0 and (name == "min_range" or value > 0)):
            raise UserError(f"{name} must be a positive number, got {value}")
    summary = BagSummary(path=str(path))
    problems = _Problems(path, strict)
    options = dict(scan_topic=scan_topic, odom_topic=odom_topic, pose_topic=pose_topic, truth_topic=truth_topic,
                   max_range=max_range, min_range=min_range, base_frame=base_frame, progress=progress)
    try:
        return _read_file(path, path, summary, problems, options)
    except _Unreadable as exc:
        if strict or not exc.truncated or path.suffix.lower() != ".mcap" or not path.is_file():
            raise UserError(f"{path}: not a readable bag ({exc.reason})") from None
    # A recording cut short (the robot lost power): read the records before the damage.
    with _mcap_cut_at_damage(path, summary) as copy:
        try:
            return _read_file(copy, path, summary, problems, options)
        except (_Unreadable, UserError) as exc:
            why = exc.reason if isinstance(exc, _Unreadable) else str(exc).removeprefix(f"{path}: ")
            raise UserError(f"{path}: {summary.truncated}, and the records before it give no scans ({why})") from None


class _Unreadable(Exception):
    def __init__(self, exc: BaseException) -> None:
        self.reason = _reason(exc)
        self.truncated = self.reason.endswith("truncated or damaged")


def _read_file(open_path: Path, path: Path, summary: BagSummary, problems: _Problems, options: dict) -> BagLog:
    """read_bag's work on `open_path` (the bag, or a repaired copy of it); the errors of rosbags as _Unreadable."""
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([open_path], default_typestore=typestore())
        with reader:
            return _read(reader, path, summary, problems, **options)
    except UserError:
        raise
    except (OSError, EOFError, struct.error, ValueError, KeyError, IndexError, AssertionError, TypeError) as exc:
        raise _Unreadable(exc) from None
    except Exception as exc:  # rosbags' own error classes (reader, serde, typesys) have no common base
        if type(exc).__module__.startswith("rosbags"):
            raise _Unreadable(exc) from None
        raise


_MCAP_MAGIC = b"\x89MCAP0\r\n"


@contextmanager
def _mcap_cut_at_damage(path: Path, summary: BagSummary):
    """A temporary copy of a damaged MCAP file ending after its last complete record, closed properly.

    An MCAP file is a magic, then records (opcode byte, uint64 length, body), then a footer
    and the magic again. The copy keeps the whole records and adds an empty DataEnd, a footer
    without a summary (readers then scan the records) and the magic.
    """
    size = path.stat().st_size
    with open(path, "rb") as f:
        if f.read(8) != _MCAP_MAGIC:
            raise UserError(f"{path}: not a readable bag (not an MCAP file: its first bytes are not the MCAP magic)")
        pos = 8
        while pos + 9 <= size:
            f.seek(pos)
            head = f.read(9)
            op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
            if op in (0x0F, 0x02) or pos + 9 + length > size:  # DataEnd/Footer: the data ends here
                break
            pos += 9 + length
        if pos <= 8:
            raise UserError(f"{path}: not a readable bag (the MCAP file is cut off before its first record)")
        with tempfile.TemporaryDirectory(prefix="slam_ogm_mcap_") as tmp:
            copy = Path(tmp) / "repaired.mcap"
            with open(copy, "wb") as out:
                f.seek(0)
                remaining = pos
                while remaining:
                    block = f.read(min(remaining, 1 << 24))
                    out.write(block)
                    remaining -= len(block)
                out.write(b"\x0f" + struct.pack("<QI", 4, 0))                  # DataEnd, no CRC
                out.write(b"\x02" + struct.pack("<QQQI", 20, 0, 0, 0))         # Footer, no summary
                out.write(_MCAP_MAGIC)
            summary.truncated = f"the MCAP file is truncated or damaged after byte {pos} of {size}"
            summary.notes.append(summary.truncated + ": read the records before it")
            log.warning("%s: %s; reading the %d bytes before it", path, summary.truncated, pos)
            yield copy


def _reason(exc: BaseException) -> str:
    text = " ".join(str(a) for a in exc.args) or type(exc).__name__
    text = text.strip().rstrip(".").replace("\n", " ")
    if "magic" in text.lower() or "footer" in text.lower() or isinstance(exc, (EOFError, struct.error)):
        text += ": the file is truncated or damaged"
    return text[:300]


def _read(reader, path: Path, summary: BagSummary, problems: _Problems, *, scan_topic, odom_topic, pose_topic,
          truth_topic, max_range, min_range, base_frame, progress) -> BagLog:
    topics = reader.topics
    summary.topics = {name: info.msgtype or "mixed types" for name, info in topics.items()}
    scan_conns, summary.scan_topic = _pick_topic(path, topics, scan_topic, (LASER_SCAN,), "--scan-topic",
                                                  required=True)
    if pose_topic is None and LOG_POSES_TOPIC in topics:
        pose_topic = LOG_POSES_TOPIC
    pose_conns, summary.pose_topic = _pick_topic(path, topics, pose_topic, POSE_TYPES, "--pose-topic",
                                                  required=False, auto=False)
    if truth_topic is None:  # a conventional name, used only when it carries poses
        truth_topic = next((t for t in TRUTH_TOPICS if t in topics
                            and any(c.msgtype in POSE_TYPES for c in topics[t].connections)), None)
    truth_conns, summary.truth_topic = _pick_topic(path, topics, truth_topic, POSE_TYPES, "--truth-topic",
                                                    required=False, auto=False)
    taken = {summary.pose_topic, summary.truth_topic}
    odom_conns, summary.odom_topic = _pick_topic(path, topics, odom_topic, (ODOMETRY,), "--odom-topic",
                                                  required=False, exclude=taken)
    tf_conns = [c for c in topics["/tf_static"].connections if c.msgtype == TF_MESSAGE] \
        if "/tf_static" in topics else []

    roles = {}  # topic -> what its messages become (each topic has one role)
    for role, conns in (("scan", scan_conns), ("pose", pose_conns), ("truth", truth_conns),
                        ("odom", odom_conns), ("tf", tf_conns)):
        for c in conns:
            roles.setdefault(c.topic, role)
    scan = _ScanColumns()
    poses = {"pose": _Poses(), "truth": _Poses(), "odom": _Poses()}
    transforms: dict[str, tuple[str, tuple, tuple]] = {}
    n_scan = sum(c.msgcount for c in scan_conns)
    summary.n_scan_messages = n_scan
    bar = reading_bar(n_scan, path.name, "scan", enabled=progress)
    deserialize = reader.deserialize
    conns = [c for group in (scan_conns, pose_conns, truth_conns, odom_conns, tf_conns) for c in group]
    for conn, bag_ns, raw in reader.messages(connections=conns):
        role = roles[conn.topic]
        try:
            fast = reader.is2 and cdr.is_fast(raw) and role != "tf"
            if fast:
                try:
                    fields = cdr.laser_scan(raw) if role == "scan" else cdr.pose(raw, conn.msgtype == ODOMETRY)
                except (ValueError, struct.error):
                    fast = False  # let rosbags decode it, or say why it cannot
            if not fast:
                msg = deserialize(raw, conn.msgtype)
                fields = _scan_fields(msg) if role == "scan" else None if role == "tf" else \
                    _pose_fields(msg, conn.msgtype)
        except Exception as exc:  # a corrupt message: rosbags raises its own errors
            if role == "scan":
                summary.n_undecodable += problems.skip(1, f"scan message at {bag_ns} ns cannot be decoded "
                                                          f"({_reason(exc)})")
                continue
            if problems.strict:
                raise UserError(f"{path}: a {conn.topic} message cannot be decoded ({_reason(exc)})") from None
            continue
        if role == "scan":
            scan.add(fields, bag_ns)
            if bar is not None and len(scan.stamps) % 4096 == 0:
                bar.update(4096)
        elif role == "tf":
            for tr in msg.transforms:
                t, q = tr.transform.translation, tr.transform.rotation
                transforms[_frame(tr.child_frame_id)] = (_frame(tr.header.frame_id), (t.x, t.y, t.z),
                                                         (q.x, q.y, q.z, q.w))
        else:
            poses[role].add(fields, bag_ns)
    if bar is not None:
        bar.close()
    if not scan.stamps:
        raise UserError(f"{path}: topic {summary.scan_topic} holds no readable LaserScan messages")
    return _assemble(path, summary, problems, scan, poses, transforms, max_range=max_range, min_range=min_range,
                     base_frame=base_frame)


def _pick_topic(path: Path, topics: dict, name: str | None, types: tuple[str, ...], option: str, *,
                required: bool, auto: bool = True, exclude=()) -> tuple[list, str | None]:
    """The connections of the named topic (checked for type), or of the one topic of a type."""
    wanted = " or ".join(t.replace("/msg/", "/") for t in types)
    if name is not None:
        if name not in topics:
            raise UserError(f"{path}: no topic {name}; topics: {_list_topics(topics)}")
        conns = [c for c in topics[name].connections if c.msgtype in types]
        if not conns:
            have = ", ".join(sorted({c.msgtype.replace('/msg/', '/') for c in topics[name].connections}))
            raise UserError(f"{path}: topic {name} carries {have}, not {wanted} ({option})")
        return conns, name
    if not auto:
        return [], None
    candidates = sorted(t for t, info in topics.items() if t not in exclude
                        and any(c.msgtype in types for c in info.connections))
    if len(candidates) > 1:
        raise UserError(f"{path}: {len(candidates)} {wanted} topics ({', '.join(candidates)}): choose one "
                        f"with {option}")
    if not candidates:
        if required:
            raise UserError(f"{path}: no {wanted} topic; topics: {_list_topics(topics)}")
        return [], None
    return [c for c in topics[candidates[0]].connections if c.msgtype in types], candidates[0]


def _list_topics(topics: dict) -> str:
    if not topics:
        return "none"
    return ", ".join(f"{t} ({(info.msgtype or 'mixed').replace('/msg/', '/')})" for t, info in sorted(topics.items()))


def _frame(name: str) -> str:
    return name.lstrip("/")  # ROS 1 frames may carry a leading slash


class _ScanColumns:
    """LaserScan fields gathered per message: the only per-message Python of the reader."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.bag_stamps: list[int] = []
        self.fan: list[tuple[float, float, float, float]] = []
        self.ranges: list[np.ndarray] = []
        self.frames: list[str] = []

    def add(self, fields, bag_ns: int) -> None:
        stamp, frame, fan, ranges = fields
        self.stamps.append(stamp)
        self.bag_stamps.append(bag_ns)
        self.fan.append(fan)
        self.ranges.append(ranges)
        self.frames.append(frame)


def _scan_fields(msg):
    """What cdr.laser_scan reads, from a message rosbags decoded."""
    s = msg.header.stamp
    return (s.sec * 1_000_000_000 + s.nanosec, msg.header.frame_id,
            (msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max), msg.ranges)


def _pose_fields(msg, msgtype: str):
    """What cdr.pose reads, from a message rosbags decoded."""
    child = ""
    if msgtype == ODOMETRY:
        pose, child = msg.pose.pose, msg.child_frame_id
    elif msgtype.endswith("PoseWithCovarianceStamped"):
        pose = msg.pose.pose
    else:
        pose = msg.pose
    s = msg.header.stamp
    p, q = pose.position, pose.orientation
    return s.sec * 1_000_000_000 + s.nanosec, child, (p.x, p.y, q.x, q.y, q.z, q.w)


def _later_than_all_before(stamps: np.ndarray) -> np.ndarray:
    """Mask of the stamps later than every earlier one (the first always is): what a time-ordered
    stream keeps when stamps go backwards."""
    later = np.ones(len(stamps), dtype=bool)
    later[1:] = stamps[1:] > np.maximum.accumulate(stamps)[:-1]
    return later


def _assemble(path: Path, summary: BagSummary, problems: _Problems, scan: _ScanColumns, poses: dict,
              transforms: dict, *, max_range, min_range, base_frame) -> BagLog:
    stamps = np.array(scan.stamps, dtype=np.int64)
    if not stamps.any():
        stamps = np.array(scan.bag_stamps, dtype=np.int64)
        summary.notes.append("scan header stamps are all zero: used the bag's receive times")
    fan = np.array(scan.fan, dtype=np.float64)
    idx, k0 = _scans_of_one_fan_in_time(path, summary, problems, scan, fan, stamps)
    times = ns_to_seconds(stamps[idx])
    odom, truth, source, inside = _poses_at_scans(path, summary, problems, poses, times)
    keep = idx[inside]
    times = times[inside]

    # Laser mount, from /tf_static.
    odom_child = poses["odom"].child_frame or poses["pose"].child_frame
    summary.base_frame = _frame(base_frame) if base_frame else (odom_child or DEFAULT_BASE_FRAME)
    summary.frame_id = _frame(scan.frames[keep[0]])
    if len(set(scan.frames)) > 1:
        summary.notes.append("the scans name several frame_ids: the first one's mount is used for all")
    mount, mirrored, summary.mount_source = _laser_mount(transforms, summary.base_frame, summary.frame_id)
    summary.laser_mount = tuple(float(v) for v in mount)

    kept = scan.ranges if len(keep) == len(scan.ranges) else [scan.ranges[i] for i in keep]
    ranges = np.array(kept, dtype=np.float32).reshape(len(keep), k0)
    chosen_min, chosen_max = _range_limits(path, summary, fan[keep], max_range, min_range)
    ranges = _apply_no_return_rule(ranges, chosen_max, chosen_min, summary)

    a0, inc0 = fan[0, 0], fan[0, 1]
    angles = a0 + inc0 * np.arange(k0)
    if mirrored:
        angles = -angles  # the laser is mounted upside down: its beams sweep clockwise seen from above
    summary.angle_min, summary.angle_increment, summary.n_beams = float(a0), float(inc0), k0
    summary.n_scans = len(keep)

    def laser(found):
        return None if found is None else se2_compose(found[0][inside], mount)

    odometry, truth_poses = laser(odom), laser(truth)
    scan_poses = laser(source) if source is not None else np.zeros((len(keep), 3))
    scans = LaserScans(poses=scan_poses, ranges=ranges, angles=angles, max_range=chosen_max, min_range=chosen_min,
                       timestamps=times, odometry=odometry, truth=truth_poses, name=_bag_name(path))
    for note in summary.notes:
        log.info("%s: %s", path, note)
    if summary.n_skipped:
        log.warning("%s: skipped %d of %d scans (see the summary)", path, summary.n_skipped, summary.n_scan_messages)
    return BagLog(scans=scans, summary=summary)


def _scans_of_one_fan_in_time(path: Path, summary: BagSummary, problems: _Problems, scan: _ScanColumns,
                              fan: np.ndarray, stamps: np.ndarray) -> tuple[np.ndarray, int]:
    """Indices of the scans kept: those with the first scan's beam fan (others are skipped), whose stamps
    increase (a scan at or before the latest one kept so far is skipped); and the fan's beam count."""
    n_beams = np.fromiter(map(len, scan.ranges), dtype=np.int64, count=len(scan.ranges))
    a0, inc0 = fan[0, 0], fan[0, 1]
    k0 = int(n_beams[0])
    if k0 == 0:
        raise UserError(f"{path}: the first LaserScan on {summary.scan_topic} has no ranges")
    same_fan = ((n_beams == k0) & (np.abs(fan[:, 0] - a0) <= _FAN_TOLERANCE)
                & (np.abs(fan[:, 1] - inc0) * max(k0, 1) <= _FAN_TOLERANCE))
    summary.n_skipped_geometry = problems.skip(int(np.count_nonzero(~same_fan)),
                                               f"LaserScans on {summary.scan_topic} change their beam count, "
                                               f"angle_min or angle_increment from the first scan's")
    idx = np.flatnonzero(same_fan)
    later = _later_than_all_before(stamps[idx])
    summary.n_skipped_backwards = problems.skip(int(np.count_nonzero(~later)),
                                                f"LaserScans on {summary.scan_topic} have stamps that go backwards")
    return idx[later], k0


def _poses_at_scans(path: Path, summary: BagSummary, problems: _Problems, poses: dict, times: np.ndarray):
    """(odom, truth, source, inside): each topic's poses at the scan times (None: no such topic), the one
    the scans are placed by (the pose topic, else odometry), and which scans lie within every topic's span."""
    odom = _poses_at(poses["odom"], summary.odom_topic, times, summary, problems)
    pose = _poses_at(poses["pose"], summary.pose_topic, times, summary, problems)
    truth = _poses_at(poses["truth"], summary.truth_topic, times, summary, problems)
    source = pose if pose is not None else odom
    if source is None:
        summary.notes.append("no odometry or pose topic: every scan is at the origin (use --poses estimate "
                             "or a trajectory file)")
        return odom, truth, None, np.ones(len(times), dtype=bool)
    summary.pose_source = f"{'pose topic' if pose is not None else 'odometry'} {summary.pose_topic or summary.odom_topic}"
    inside = source[1]
    for other in (odom, truth):
        if other is not None and other is not source:
            inside = inside & other[1]
    summary.n_skipped_no_pose = problems.skip(int(np.count_nonzero(~inside)),
                                              "LaserScans lie outside the time span of the poses")
    if not inside.any():
        raise UserError(f"{path}: no scan on {summary.scan_topic} lies within the time span of "
                        f"{summary.pose_source}")
    return odom, truth, source, inside


def _range_limits(path: Path, summary: BagSummary, kept_fan: np.ndarray, max_range, min_range) -> tuple[float, float]:
    """(min, max) range of the kept scans: the options, else the first kept scan's range_min/range_max."""
    summary.range_min, summary.range_max = float(kept_fan[0, 2]), float(kept_fan[0, 3])
    if np.ptp(kept_fan[:, 3]) > 0 or np.ptp(kept_fan[:, 2]) > 0:
        summary.notes.append(f"range_min/range_max vary between scans: used the first scan's "
                             f"({summary.range_min:g}, {summary.range_max:g} m)")
    chosen_max = float(np.float32(max_range if max_range is not None else summary.range_max))
    chosen_min = float(min_range if min_range is not None else max(0.0, summary.range_min))
    if not (math.isfinite(chosen_max) and chosen_max > 0):
        raise UserError(f"{path}: range_max of the scans is {summary.range_max}: pass --max-range")
    if chosen_min >= chosen_max:
        raise UserError(f"{path}: range_min {chosen_min:g} is not below the max range {chosen_max:g}")
    return chosen_min, chosen_max


def _apply_no_return_rule(ranges: np.ndarray, max_range: float, min_range: float, summary: BagSummary) -> np.ndarray:
    """REP 117: +inf = nothing within range (a no-return beam), -inf = too close, NaN = no measurement."""
    pos_inf = np.isposinf(ranges)
    neg_inf = np.isneginf(ranges)
    nan = np.isnan(ranges)
    with np.errstate(invalid="ignore"):
        summary.n_no_return = int(np.count_nonzero(pos_inf | (ranges >= np.float32(max_range))))
        summary.n_too_close = int(np.count_nonzero(neg_inf | (ranges < min_range)))
    summary.n_nan = int(np.count_nonzero(nan))
    if pos_inf.any():
        ranges[pos_inf] = np.float32(max_range)
    if neg_inf.any():
        ranges[neg_inf] = np.nan  # LaserScans drops it, like every reading below min_range
    return ranges


def _poses_at(found: _Poses, topic: str | None, times: np.ndarray, summary: BagSummary,
                 problems: _Problems) -> tuple[np.ndarray, np.ndarray] | None:
    """Robot poses interpolated to `times` (s), and which times lie inside the messages' span."""
    if topic is None:
        return None
    if not found.stamps:
        raise UserError(f"{summary.path}: topic {topic} holds no readable pose messages")
    stamps = np.array(found.stamps, dtype=np.int64)
    rows = np.array(found.rows, dtype=np.float64)
    later = _later_than_all_before(stamps)
    n_back = int(np.count_nonzero(~later))
    summary.n_pose_backwards += problems.skip(n_back, f"messages on {topic} have stamps that go backwards")
    if n_back:
        summary.notes.append(f"skipped {n_back} messages on {topic} whose stamps go backwards")
    stamps, rows = stamps[later], rows[later]
    ok = np.all(np.isfinite(rows), axis=1)
    if not ok.all():
        bad = int(np.count_nonzero(~ok))
        summary.notes.append(f"skipped {bad} messages on {topic} with NaN or inf poses")
        stamps, rows = stamps[ok], rows[ok]
        if not len(stamps):
            raise UserError(f"{summary.path}: every pose on {topic} is NaN or inf")
    t = ns_to_seconds(stamps)
    yaw = np.unwrap(yaw_from_quaternion(rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5]))
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    slack = min(0.5 * period, _END_SLACK) + 1e-6  # a scan just beyond the ends takes the end pose
    inside = (times >= t[0] - slack) & (times <= t[-1] + slack)
    out = np.column_stack([np.interp(times, t, rows[:, 0]), np.interp(times, t, rows[:, 1]),
                           np.interp(times, t, yaw)])
    out[:, 2] = wrap_angle(out[:, 2])
    return out, inside


def _laser_mount(transforms: dict, base: str, frame: str) -> tuple[np.ndarray, bool, str]:
    """(x, y, yaw) of `frame` in `base` from the static transforms, and whether the laser is upside down."""
    if not frame or frame == base:
        return np.zeros(3), False, "scan frame is the robot frame" if frame else "scans name no frame"
    chain = []
    node = frame
    while node != base:
        if node not in transforms or len(chain) > 64:
            where = "no /tf_static in the bag" if not transforms else f"/tf_static has no path from {base} to {frame}"
            return np.zeros(3), False, f"{where}: laser at the robot origin"
        parent, t, q = transforms[node]
        chain.append((t, q))
        node = parent
    m = np.eye(4)
    for t, q in reversed(chain):  # base -> ... -> frame
        m = m @ _matrix(t, q)
    mirrored = bool(m[2, 2] < 0)
    yaw = math.atan2(m[1, 0], m[0, 0])
    return np.array([m[0, 3], m[1, 3], yaw]), mirrored, f"/tf_static {base} -> {frame}"


def _matrix(t, q) -> np.ndarray:
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = t
    return m


def _bag_name(path: Path) -> str:
    name = path.name.rstrip("/")
    for suffix in (".mcap", ".db3", ".bag"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name
