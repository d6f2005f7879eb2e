"""CARMEN / Radish laser logs read into LaserScans (carmen_writer.py writes them).

Message formats (one message per line, fields separated by blanks):

    FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_timestamp host logger_timestamp
    RLASER        (same as FLASER, rear laser)
    ROBOTLASER1   laser_type start_angle fov angular_res max_range accuracy remission_mode
                  n r1..rn n_rem rem1..rem_n_rem laser_x laser_y laser_theta robot_x robot_y robot_theta
                  tv rv forward_safety side_safety turn_axis timestamp host logger_timestamp
    RAWLASER1..4  laser_type start_angle fov angular_res max_range accuracy remission_mode
                  n r1..rn n_rem rem1..rem_n_rem timestamp host logger_timestamp   (no pose)
    ODOM          x y theta tv rv accel timestamp host logger_timestamp
    TRUEPOS       true_x true_y true_theta odom_x odom_y odom_theta timestamp host logger_timestamp
    PARAM         name value ...
    # comment

FLASER/RLASER poses are robot poses; the laser sits `robot_frontlaser_offset` metres ahead
of the robot along its heading. LaserScans stores laser (sensor) poses, so every robot pose
read here is moved to the laser.
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core import limits
from ...core.errors import UserError
from ...core.progress import reading_bar
from ...core.scans import LaserScans
from ..inputs import is_number, read_input_maybe_gzip
from .no_return import find_no_return_cluster
from .summary import CarmenSummary

log = logging.getLogger(__name__)

LASERS = ("front", "rear")
ANGLE_SPACINGS = ("auto", "n", "n-1")
MALFORMED_KEPT = 10
_UNKNOWN_NAMES_KEPT = 20

# Preferred message first: ROBOTLASER carries the laser pose itself, FLASER the robot pose,
# RAWLASER no pose at all. A logger often writes the same scan as several of these.
_LASER_MESSAGES = {"front": ("ROBOTLASER1", "FLASER", "RAWLASER1"),
                   "rear": ("ROBOTLASER2", "RLASER", "RAWLASER2")}
_KNOWN_MESSAGES = frozenset({"FLASER", "RLASER", "ROBOTLASER1", "ROBOTLASER2", "RAWLASER1", "RAWLASER2",
                             "RAWLASER3", "RAWLASER4", "ODOM", "TRUEPOS", "PARAM"})
_MAX_RANGE_PARAMS = {"front": ("laser_front_laser_max_range", "robot_front_laser_max"),
                     "rear": ("laser_rear_laser_max_range", "robot_rear_laser_max")}
_OFFSET_PARAMS = {"front": ("robot_frontlaser_offset", "robot_frontlaser_side_offset",
                            "robot_frontlaser_angular_offset"),
                  "rear": ("robot_rearlaser_offset", "robot_rearlaser_side_offset",
                           "robot_rearlaser_angular_offset")}
# Written by carmen_writer.write_carmen so that any beam geometry survives a round trip through FLASER.
_START_ANGLE_PARAM = "slam_ogm_{laser}_laser_start_angle"
_RESOLUTION_PARAM = "slam_ogm_{laser}_laser_angular_resolution"
_WRITER_HOST = "slam_ogm"


@dataclass
class CarmenLog:
    """A parsed CARMEN log.

    scans:         the laser scans (sensor poses, odometry and truth moved to the laser).
    summary:       counts of what was read and skipped.
    params:        every PARAM (numbers as float, anything else as str); the last value wins.
    odom_messages: (T, 3) laser pose from the most recent ODOM message before each scan, or None
                   when some scan has none. In Radish corrected logs the FLASER odometry fields
                   repeat the corrected pose, and these ODOM poses are the only other trajectory.
    """

    scans: LaserScans
    summary: CarmenSummary
    params: dict[str, float | str]
    odom_messages: np.ndarray | None = None


class _BadLine(Exception):
    """A line that cannot be parsed; the message says why (no file/line: the caller adds them)."""


class _Problems:
    """Collects malformed lines, or raises at the first one in strict mode."""

    def __init__(self, path: Path, strict: bool, summary: CarmenSummary) -> None:
        self.path, self.strict, self.summary = path, strict, summary
        self.kept: list[tuple[int, str]] = []

    def malformed(self, lineno: int, reason: str) -> None:
        if self.strict:
            raise UserError(f"{self.path}:{lineno}: {reason}")
        self.summary.n_malformed += 1
        self.kept.append((lineno, reason))
        # Lines arrive from two passes; keep the earliest ones, bounded.
        if len(self.kept) > 4 * MALFORMED_KEPT:
            self.kept = sorted(self.kept)[:MALFORMED_KEPT]

    def finish(self) -> None:
        first = sorted(self.kept)[:MALFORMED_KEPT]
        self.summary.malformed_lines = [n for n, _ in first]
        self.summary.malformed = [f"{n}: {why}" for n, why in first]


@dataclass
class _LaserLine:
    lineno: int
    fields: list[str]
    n_odom: int  # ODOM messages seen before this line
    n_true: int  # TRUEPOS messages seen before this line


@dataclass
class _Parsed:
    """Scans of one message type, before they become LaserScans."""

    ranges: list[np.ndarray] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)       # robot or laser pose, see pose_is_laser
    odometry: list[np.ndarray] = field(default_factory=list)    # FLASER only
    stamps: list[float] = field(default_factory=list)
    n_odom: list[int] = field(default_factory=list)
    n_true: list[int] = field(default_factory=list)
    start_angle: float | None = None
    resolution: float | None = None
    message_max_range: float | None = None
    pose_is_laser: bool = False


def read_carmen(path: str | os.PathLike, *, strict: bool = False, max_range: float | None = None,
                min_range: float = 0.0, laser: str = "front", angle_spacing: str = "auto",
                laser_offset: float | None = None, progress: bool = True) -> CarmenLog:
    """Read a CARMEN log (plain or gzip, told by its first bytes) into LaserScans.

    strict:        raise UserError at the first malformed line instead of skipping it.
    max_range:     no-return threshold; default: the message's max_range (ROBOTLASER/RAWLASER),
                   else the PARAM (`laser_front_laser_max_range`, `robot_front_laser_max`) unless a
                   no-return cluster in the data lies below it, else that cluster (see
                   find_no_return_cluster), else just above the longest reading.
    laser:         "front" (ROBOTLASER1, FLASER, RAWLASER1) or "rear" (ROBOTLASER2, RLASER, RAWLASER2).
    angle_spacing: FLASER/RLASER beams cover 180 degrees from -90: "n" spaces them 180/n degrees,
                   "n-1" 180/(n-1); "auto" uses "n" for 180 and 360 beams and "n-1" otherwise
                   (on the Radish logs these give the best scan-to-scan overlap).
    laser_offset:  metres from the robot origin to the laser along the heading, for FLASER/RLASER
                   and ODOM/TRUEPOS poses; default the PARAM robot_frontlaser_offset (or rear), else 0.
                   A corrected log (odometry fields equal to its poses, as in Radish's) holds laser
                   poses already: its default is 0.
    progress:      show a progress bar on long logs.
    Every problem with the file or the options raises UserError; nothing else escapes.
    """
    path = Path(path)
    _check_options(max_range, min_range, laser, angle_spacing, laser_offset)
    summary = CarmenSummary(path=str(path))
    problems = _Problems(path, strict, summary)
    data, truncation = read_input_maybe_gzip(path, "log file")
    if b"\x00" in data[:65536]:
        raise UserError(f"{path}: binary data, not a CARMEN text log")
    lines = data.decode("latin-1").split("\n")
    if truncation is not None:
        summary.truncated = True
        # The last piece of a cut-off stream is an incomplete line: never trust it.
        cut = lines.pop()
        where = len(lines) + 1
        if strict:
            raise UserError(f"{path}:{where}: {truncation}")
        summary.notes.append(f"{truncation} at line {where}; read the {len(lines)} lines before it")
        if cut.strip():
            problems.malformed(where, "line cut off by the end of the gzip data")
    summary.n_lines = len(lines)

    params: dict[str, float | str] = {}
    odom: list[tuple[float, float, float]] = []
    true: list[tuple[float, float, float]] = []
    laser_lines: dict[str, list[_LaserLine]] = {m: [] for m in _LASER_MESSAGES[laser]}
    _first_pass(lines, path, problems, summary, params, odom, true, laser_lines, progress)

    message = next((m for m in _LASER_MESSAGES[laser] if laser_lines[m]), None)
    if message is None:
        found = ", ".join(f"{k} {v}" for k, v in sorted(summary.messages.items())) or "none"
        raise UserError(f"{path}: no {laser} laser messages ({'/'.join(_LASER_MESSAGES[laser])}) in the log; "
                        f"messages found: {found}")
    summary.laser_message = message
    parsed = _parse_laser_lines(message, laser_lines[message], problems, summary)
    problems.finish()
    if not parsed.ranges:
        raise UserError(f"{path}: none of the {len(laser_lines[message])} {message} messages could be read "
                        f"(first problem: line {summary.malformed[0] if summary.malformed else '?'})")
    return _assemble(path, parsed, params, odom, true, summary, laser=laser, max_range=max_range,
                     min_range=min_range, angle_spacing=angle_spacing, laser_offset=laser_offset)


def _check_options(max_range: float | None, min_range: float, laser: str, angle_spacing: str,
                   laser_offset: float | None) -> None:
    if laser_offset is not None:
        limits.LASER_OFFSET.check(laser_offset, "laser_offset")
    if laser not in LASERS:
        raise UserError(f"laser must be one of {', '.join(LASERS)}, got '{laser}'")
    if angle_spacing not in ANGLE_SPACINGS:
        raise UserError(f"angle_spacing must be one of {', '.join(ANGLE_SPACINGS)}, got '{angle_spacing}'")
    if max_range is not None:
        limits.RANGE.check(max_range, "max_range")
    limits.Bounds(0.0, limits.RANGE.hi, "m").check(min_range, "min_range")
    if max_range is not None and min_range >= max_range:
        raise UserError(f"min_range ({min_range}) must be below max_range ({max_range})")


# PARAMs whose numbers are used, and what they must be.
_PARAM_BOUNDS = {
    **{name: limits.RANGE for names in _MAX_RANGE_PARAMS.values() for name in names},
    **{name: (limits.ANGLE if "angular" in name else limits.LASER_OFFSET)
       for names in _OFFSET_PARAMS.values() for name in names},
    **{_START_ANGLE_PARAM.format(laser=laser): limits.ANGLE for laser in LASERS},
    **{_RESOLUTION_PARAM.format(laser=laser): limits.BEAM_STEP for laser in LASERS},
}


def _first_pass(lines: list[str], path: Path, problems: _Problems, summary: CarmenSummary,
                params: dict[str, float | str], odom: list, true: list,
                laser_lines: dict[str, list[_LaserLine]], progress: bool) -> None:
    """Sort lines by message: PARAM/ODOM/TRUEPOS are parsed here, laser lines kept for later."""
    messages: Counter[str] = Counter()
    unknown: Counter[str] = Counter()
    bar = reading_bar(len(lines), path.name, "line", enabled=progress, min_total=1 << 16)
    step = 1 << 15
    for i, line in enumerate(lines):
        if bar is not None and i % step == 0 and i:
            bar.update(step)
        fields = line.split()
        if not fields:
            continue
        tag = fields[0]
        if tag.startswith("#"):
            summary.n_comments += 1
            continue
        lineno = i + 1
        if tag not in _KNOWN_MESSAGES:
            summary.n_unknown += 1
            name = tag[:24]
            if name in unknown or len(unknown) < _UNKNOWN_NAMES_KEPT:
                unknown[name] += 1
            continue
        if tag in laser_lines:
            laser_lines[tag].append(_LaserLine(lineno, fields, len(odom), len(true)))
            messages[tag] += 1
            continue
        try:
            if tag == "PARAM":
                if len(fields) < 3:
                    raise _BadLine("PARAM needs a name and a value")
                params[fields[1]] = _param_value(fields[1], fields[2], f"{path}:{lineno}")
            elif tag in ("ODOM", "TRUEPOS"):
                if len(fields) < 7:
                    raise _BadLine(f"{tag} needs at least 6 numbers, got {len(fields) - 1} fields")
                pose = _pose(fields, 1, tag, "pose")
                (odom if tag == "ODOM" else true).append(tuple(pose))
            messages[tag] += 1  # other RAWLASERs: known, counted, not used
        except _BadLine as exc:
            problems.malformed(lineno, str(exc))
    if bar is not None:
        bar.close()
    summary.messages = dict(messages)
    summary.unknown = dict(unknown)
    summary.n_params = len(params)


def _param_value(name: str, text: str, where: str) -> float | str:
    """A PARAM's number (or text). A number the reader uses (max range, laser mounting, beam
    geometry) that is surely wrong is an error even when not strict: skipping it would
    quietly give another map."""
    try:
        value = float(text)
    except ValueError:
        return text
    bounds = _PARAM_BOUNDS.get(name)
    why = None if bounds is None else bounds.problem(value)
    if why is not None:
        raise UserError(f"{where}: PARAM {name} {why}")
    return value


def _pose(fields: list[str], start: int, tag: str, what: str) -> np.ndarray:
    """x y theta at fields[start:start+3], finite and within the world's bounds."""
    values = _finite_numbers(fields, start, start + 3, tag)
    for v, name, bounds in zip(values.tolist(), ("x", "y", "theta"),
                               (limits.COORDINATE, limits.COORDINATE, limits.HEADING)):
        why = bounds.problem(v)
        if why is not None:
            raise _BadLine(f"{tag}: {what} {name} {why}")
    return values


def _stamp(fields: list[str], index: int, tag: str) -> float:
    value = float(_finite_numbers(fields, index, index + 1, tag)[0])
    why = limits.TIMESTAMP.problem(value)
    if why is not None:
        raise _BadLine(f"{tag}: timestamp {why}")
    return value


def _numbers(fields: list[str], start: int, stop: int, tag: str) -> np.ndarray:
    try:
        return np.array(fields[start:stop], dtype=np.float64)
    except ValueError:
        bad = next((f for f in fields[start:stop] if not is_number(f)), "?")
        raise _BadLine(f"{tag}: '{bad[:24]}' is not a number") from None


def _finite_numbers(fields: list[str], start: int, stop: int, tag: str) -> np.ndarray:
    values = _numbers(fields, start, stop, tag)
    if not all(map(math.isfinite, values.tolist())):
        raise _BadLine(f"{tag}: NaN or inf where a finite number is needed")
    return values


def _count(fields: list[str], index: int, tag: str, what: str) -> int:
    if index >= len(fields):
        raise _BadLine(f"{tag}: line ends before {what}")
    try:
        n = int(fields[index])
    except ValueError:
        raise _BadLine(f"{tag}: {what} '{fields[index][:24]}' is not a whole number") from None
    if n < 0 or n > 1_000_000:
        raise _BadLine(f"{tag}: {what} {n} is out of range")
    return n


def _check_length(fields: list[str], expected: int, tag: str) -> None:
    if len(fields) != expected:
        raise _BadLine(f"{tag}: expected {expected - 1} fields after the message name, got {len(fields) - 1}")


def _parse_laser_lines(tag: str, lines: list[_LaserLine], problems: _Problems, summary: CarmenSummary) -> _Parsed:
    """Parse one message type; keep the scans of the most common beam layout (the first on a tie),
    so that one odd scan at the start cannot discard the rest."""
    parse = _parse_flaser if tag in ("FLASER", "RLASER") else _parse_new_laser
    items: list[tuple[_LaserLine, dict, tuple]] = []
    for line in lines:
        try:
            item = parse(line.fields, tag)
        except _BadLine as exc:
            problems.malformed(line.lineno, str(exc))
            continue
        layout = (len(item["ranges"]), round(item.get("start_angle", 0.0), 9), round(item.get("resolution", 0.0), 12))
        items.append((line, item, layout))
    out = _Parsed(pose_is_laser=tag.startswith("ROBOTLASER"))
    if not items:
        return out
    layout = Counter(lay for _, _, lay in items).most_common(1)[0][0]
    for line, item, lay in items:
        if lay[0] != layout[0]:
            summary.n_skipped_beam_count += 1
            continue
        if lay != layout:
            summary.n_skipped_geometry += 1
            continue
        if out.start_angle is None and "start_angle" in item:
            out.start_angle, out.resolution = item["start_angle"], item["resolution"]
            out.message_max_range = item["max_range"]
        out.ranges.append(item["ranges"])
        out.stamps.append(item["stamp"])
        out.n_odom.append(line.n_odom)
        out.n_true.append(line.n_true)
        if "pose" in item:
            out.poses.append(item["pose"])
        if "odometry" in item:
            out.odometry.append(item["odometry"])
    return out


def _parse_flaser(fields: list[str], tag: str) -> dict:
    n = _count(fields, 1, tag, "beam count")
    if n == 0:
        raise _BadLine(f"{tag}: no beams")
    # ranges, pose, odometry, ipc_timestamp, host, logger_timestamp: a short line is a cut-off one.
    _check_length(fields, n + 11, tag)
    ranges = _numbers(fields, 2, n + 2, tag)
    return {"ranges": ranges, "pose": _pose(fields, n + 2, tag, "pose"),
            "odometry": _pose(fields, n + 5, tag, "odometry"), "stamp": _stamp(fields, n + 8, tag)}


def _parse_new_laser(fields: list[str], tag: str) -> dict:
    """ROBOTLASER1/2 (with laser and robot pose) and RAWLASER1..4 (without)."""
    header = _finite_numbers(fields, 1, 8, tag) if len(fields) >= 9 else None
    if header is None:
        raise _BadLine(f"{tag}: line ends inside the laser configuration")
    for value, what, bounds in ((header[1], "start angle", limits.ANGLE), (header[3], "angular resolution",
                                 limits.BEAM_STEP), (header[4], "max range", limits.Bounds(-math.inf, limits.RANGE.hi))):
        why = bounds.problem(float(value))
        if why is not None:
            raise _BadLine(f"{tag}: {what} {why}")
    n = _count(fields, 8, tag, "beam count")
    if n == 0:
        raise _BadLine(f"{tag}: no beams")
    n_rem = _count(fields, 9 + n, tag, "remission count")
    tail = 10 + n + n_rem
    robot = tag.startswith("ROBOTLASER")
    # ROBOTLASER: 11 pose/velocity numbers; then timestamp host logger_timestamp.
    fixed = 11 if robot else 0
    _check_length(fields, tail + fixed + 3, tag)
    ranges = _numbers(fields, 9, 9 + n, tag)
    item = {"ranges": ranges, "start_angle": float(header[1]), "resolution": float(header[3]),
            "max_range": float(header[4])}
    if robot:
        item["pose"] = _pose(fields, tail, tag, "laser pose")
    item["stamp"] = _stamp(fields, tail + fixed, tag)
    return item


def _mount(robot: np.ndarray, offset: tuple[float, float, float]) -> np.ndarray:
    """Laser poses of a laser mounted at `offset` (forward, left, angle) on robots at `robot`."""
    dx, dy, dth = offset
    c, s = np.cos(robot[:, 2]), np.sin(robot[:, 2])
    return np.column_stack([robot[:, 0] + dx * c - dy * s, robot[:, 1] + dx * s + dy * c, robot[:, 2] + dth])


def _laser_offset(params: dict, laser: str, summary: CarmenSummary, forward: float | None,
                  corrected: bool) -> tuple[float, float, float]:
    """(forward, left, angle) of the laser on the robot.

    A corrected log (FLASER odometry fields equal to its poses: Radish's scan-matched logs) holds
    laser poses already: its mounting PARAMs describe the robot it was recorded on, not these
    poses, so the offset is 0 unless the option says otherwise.
    """
    if corrected and forward is None:
        summary.laser_offset_source = "0 for a corrected log: its poses are laser poses"
        names = [n for n in _OFFSET_PARAMS[laser] if isinstance(params.get(n), float) and params[n] != 0.0]
        if names:
            summary.notes.append(f"a corrected log (odometry fields repeat the poses): ignored PARAM "
                                 f"{', '.join(names)}; pass --laser-offset to apply one")
        return 0.0, 0.0, (np.pi if laser == "rear" else 0.0)
    values = []
    for i, name in enumerate(_OFFSET_PARAMS[laser]):
        if i == 0 and forward is not None:
            values.append(float(forward))
            continue
        v = params.get(name, 0.0)
        if not isinstance(v, float) or not np.isfinite(v):
            summary.notes.append(f"PARAM {name} '{v}' is not a number; used 0")
            v = 0.0
        values.append(v)
    summary.laser_offset_source = ("--laser-offset" if forward is not None else
                                   f"PARAM {_OFFSET_PARAMS[laser][0]}" if _OFFSET_PARAMS[laser][0] in params
                                   else "no PARAM: 0")
    # The rear laser looks backwards.
    return values[0], values[1], values[2] + (np.pi if laser == "rear" else 0.0)


def _beam_angles(parsed: _Parsed, n: int, params: dict, laser: str, spacing: str,
                 summary: CarmenSummary) -> np.ndarray:
    if parsed.start_angle is not None:
        summary.angle_spacing = "from the messages"
        return parsed.start_angle + parsed.resolution * np.arange(n)
    start = params.get(_START_ANGLE_PARAM.format(laser=laser))
    step = params.get(_RESOLUTION_PARAM.format(laser=laser))
    if spacing == "auto" and isinstance(start, float) and isinstance(step, float):
        summary.angle_spacing = "from slam_ogm PARAMs"
        return start + step * np.arange(n)
    if spacing == "auto":
        spacing = "n" if n in (180, 360) else "n-1"
    summary.angle_spacing = spacing
    divisions = n if spacing == "n" or n == 1 else n - 1
    return -0.5 * np.pi + (np.pi / divisions) * np.arange(n)


def _choose_max_range(option: float | None, parsed: _Parsed, params: dict, laser: str,
                      ranges: np.ndarray, summary: CarmenSummary) -> float:
    """Readings at or above the chosen max range are no-returns.

    Order: the max_range option; a ROBOTLASER/RAWLASER message's max_range field; a PARAM maximum
    range, unless a no-return cluster lies below it with hits below the cluster (then the logger
    clipped there: the cluster wins, and the summary says so); the no-return cluster in the data; else just above the longest
    reading (every reading a hit).
    """
    cluster = find_no_return_cluster(ranges)
    summary.no_return_value = None if cluster is None else cluster.value
    summary.no_return_cluster = cluster
    param_name = next((p for p in _MAX_RANGE_PARAMS[laser] if isinstance(params.get(p), float)
                       and np.isfinite(params[p]) and params[p] > 0), None)
    message_max = parsed.message_max_range
    if message_max is not None and not (np.isfinite(message_max) and message_max > 0):
        message_max = None
    if option is not None:
        chosen, source = option, "--max-range"
    elif message_max is not None:
        chosen, source = message_max, f"{summary.laser_message} max_range field"
    elif param_name is not None and (cluster is None or cluster.low >= params[param_name]
                                     or cluster.count >= np.count_nonzero(np.isfinite(ranges) & (ranges > 0))):
        # With nothing below it, a "cluster" is no evidence of clipping: the PARAM stands.
        chosen, source = float(params[param_name]), f"PARAM {param_name}"
    elif cluster is not None:
        chosen, source = cluster.low, cluster.describe()
        if param_name is not None:
            source += f", below PARAM {param_name} {params[param_name]:g}"
            summary.notes.append(f"the data's {cluster.describe()} lies below PARAM {param_name} "
                                 f"{params[param_name]:g}: took the cluster as no-return (pass "
                                 f"--max-range {params[param_name]:g} to map it as hits)")
    else:
        finite = ranges[np.isfinite(ranges)]
        if finite.size == 0 or finite.max() <= 0:
            raise UserError(f"{summary.path}: no positive range readings, so no max range can be inferred; "
                            f"pass max_range")
        # Every reading is a hit: put the threshold just above the longest one.
        chosen = float(np.nextafter(np.float32(finite.max()), np.float32(np.inf)))
        source = "just above the longest reading (no no-return cluster in the data)"
    # Ranges are float32: a reading printed as the max range must compare as equal to it.
    with np.errstate(over="ignore"):  # beyond float32 becomes inf, which LaserScans rejects
        chosen = float(np.float32(chosen))
    if cluster is not None and cluster.low < chosen:
        summary.notes.append(f"{cluster.count} readings form a {cluster.describe()}, below max range "
                             f"{chosen:g} ({source}): pass --max-range {cluster.low:g} if they mean no return")
    summary.max_range, summary.max_range_source = chosen, source
    return chosen


def _assemble(path: Path, parsed: _Parsed, params: dict, odom: list, true: list, summary: CarmenSummary, *,
              laser: str, max_range: float | None, min_range: float, angle_spacing: str,
              laser_offset: float | None) -> CarmenLog:
    # float32 like LaserScans, so that counts against the max range agree with its `hit` mask.
    with np.errstate(over="ignore"):  # absurd readings become inf, which LaserScans drops
        ranges = np.array(parsed.ranges, dtype=np.float32)
    n_odom = np.array(parsed.n_odom)
    n_true = np.array(parsed.n_true)
    stamps = np.array(parsed.stamps, dtype=np.float64)
    corrected = bool(parsed.odometry) and not parsed.pose_is_laser and \
        np.array_equal(np.array(parsed.odometry), np.array(parsed.poses))
    offset = _laser_offset(params, laser, summary, laser_offset, corrected)
    summary.laser_offset = tuple(float(v) for v in offset)
    odom_arr = np.array(odom, dtype=np.float64).reshape(-1, 3)
    true_arr = np.array(true, dtype=np.float64).reshape(-1, 3)

    keep = np.ones(len(ranges), dtype=bool)
    odometry = None
    if parsed.poses and parsed.pose_is_laser:
        poses = np.array(parsed.poses)
    elif parsed.poses:
        poses = _mount(np.array(parsed.poses), offset)
        odometry = _mount(np.array(parsed.odometry), offset)
    else:
        # RAWLASER: place each scan at the latest odometry (or simulator) pose before it.
        source, counts = (odom_arr, n_odom) if len(odom_arr) else (true_arr, n_true)
        keep = counts > 0
        summary.n_skipped_no_pose = int(np.count_nonzero(~keep))
        if not keep.any():
            raise UserError(f"{path}: the {len(ranges)} {summary.laser_message} scans have no pose and the log "
                            f"has no ODOM or TRUEPOS message before them to place them")
        poses = _mount(source[counts[keep] - 1], offset)
        odometry = poses.copy() if source is odom_arr else None
        summary.notes.append(f"{summary.laser_message} has no pose: used the latest "
                             f"{'ODOM' if source is odom_arr else 'TRUEPOS'} pose before each scan")
        ranges, stamps, n_odom, n_true = ranges[keep], stamps[keep], n_odom[keep], n_true[keep]

    truth = _latest_per_scan(true_arr, n_true, fresh=True)
    if truth is not None:
        truth = _mount(truth, offset)
    elif len(true_arr):
        summary.notes.append("TRUEPOS messages do not precede every scan: no ground truth kept")
    odom_messages = _latest_per_scan(odom_arr, n_odom, fresh=False)
    if odom_messages is not None:
        odom_messages = _mount(odom_messages, offset)
    if parsed.odometry and np.array_equal(odometry, poses):
        summary.odometry_equals_poses = True
        summary.notes.append("odometry fields equal the scan poses (a corrected log): they are no motion prior")

    timestamps = _usable_timestamps(stamps, summary)
    angles = _beam_angles(parsed, ranges.shape[1], params, laser, angle_spacing, summary)
    chosen_max = _choose_max_range(max_range, parsed, params, laser, ranges, summary)
    if min_range >= chosen_max:
        raise UserError(f"{path}: min_range {min_range} is not below the max range {chosen_max:g} "
                        f"({summary.max_range_source})")
    summary.n_no_return = int(np.count_nonzero(ranges >= np.float32(chosen_max)))
    readings = np.isfinite(ranges) & (ranges > min_range)
    if max_range is not None and readings.any() and not np.any(readings & (ranges < np.float32(chosen_max))):
        raise UserError(f"{path}: max_range {max_range:g} m makes every reading a no-return (the shortest is "
                        f"{float(ranges[readings].min()):g} m); the sensor's max range is the value it reports "
                        f"when nothing is hit")
    summary.n_readings = int(np.count_nonzero(np.isfinite(ranges)))
    summary.n_scans, summary.n_beams = ranges.shape
    scans = LaserScans(poses=poses, ranges=ranges, angles=angles, max_range=chosen_max, min_range=min_range,
                       timestamps=timestamps, odometry=odometry, truth=truth, name=_log_name(path))
    for note in summary.notes:
        log.info("%s: %s", path, note)
    if summary.n_malformed or summary.n_skipped_beam_count or summary.n_skipped_geometry:
        log.warning("%s: skipped %d malformed lines and %d scans of another beam layout", path,
                    summary.n_malformed, summary.n_skipped_beam_count + summary.n_skipped_geometry)
    return CarmenLog(scans=scans, summary=summary, params=params, odom_messages=odom_messages)


def _latest_per_scan(poses: np.ndarray, seen_before: np.ndarray, *, fresh: bool) -> np.ndarray | None:
    """The latest pose message before each scan; None unless every scan has one (a new one if `fresh`)."""
    if len(poses) == 0 or seen_before.min() == 0:
        return None
    if fresh and np.any(np.diff(seen_before) == 0):
        return None
    return poses[seen_before - 1]


def _usable_timestamps(stamps: np.ndarray, summary: CarmenSummary) -> np.ndarray | None:
    if np.isnan(stamps).any() or not np.any(stamps):
        return None  # missing, or all zero (the writer had no clock)
    if np.any(np.diff(stamps) < 0):
        summary.notes.append("timestamps go backwards in places")
    distinct = len(np.unique(stamps))
    if distinct < 0.5 * len(stamps):
        summary.notes.append(f"only {distinct} distinct timestamps for {len(stamps)} scans "
                             f"(printed with too few digits?)")
    return stamps


def _log_name(path: Path) -> str:
    name = path.name
    for suffix in (".gz", ".log", ".clf", ".txt"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
    return name
