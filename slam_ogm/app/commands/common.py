"""What several sub-commands do alike: read a log with the command's options, load a world, write
a recording, a map or a map bag, and sum a solve up in one line."""

from __future__ import annotations

import math
import sys
from dataclasses import replace

from ...core.errors import UserError
from ...io.atomic import published
from ...io.carmen.writer import write_carmen
from ...io.recorded import read_recording
from ...io.ros.common import is_bag
from ...io.ros.writer import write_bag
from ...io.trajectory import read_trajectory
from ...maps.bag import MapUpdate, write_map_bag
from ...maps.files import save_map
from ...sim.worlds import load_world


def load_world_arg(name, size):
    return load_world(name, size=None if size is None else tuple(size))


def write_recording(path, scans, mount=(0.0, 0.0, 0.0)) -> str:
    """Write scans as a ROS bag or a CARMEN log, told by the path; returns a note for the user ('' if none)."""
    if is_bag(path) or path.suffix.lower() in (".mcap", ".db3", ".bag"):
        info = write_bag(path, scans, mount=mount)
        return (f"; {info['stamps']}" if info["stamps"] else "") + \
            " (topics " + ", ".join(f"{t} {n}" for t, n in info["topics"].items()) + ")"
    write_carmen(path, scans, mount=mount)
    return ""


def read_recording_arg(args, path):
    """The Recording (CARMEN log or ROS bag) at `path`, read with the command's options."""
    rec = read_recording(path, strict=getattr(args, "strict", False), max_range=getattr(args, "max_range", None),
                         laser_offset=getattr(args, "laser_offset", None), scan_topic=getattr(args, "scan_topic", None),
                         odom_topic=getattr(args, "odom_topic", None), pose_topic=getattr(args, "pose_topic", None))
    print(rec.summary.headline())
    if rec.problems:
        print(rec.summary.describe())
    return rec


def load_scans(args, rec=None):
    """The log's scans, with the poses that --poses asks for."""
    rec = read_recording_arg(args, args.log) if rec is None else rec
    scans = rec.scans
    if args.poses == "log":
        if rec.is_bag and not rec.summary.pose_source:
            raise UserError(f"{args.log}: the bag has no odometry or pose topic, so it has no poses to map with: "
                            "use --poses estimate, --poses FILE or --pose-topic")
        return scans
    if args.poses == "estimate":
        from ...poses.estimate import estimate_poses  # kiss-icp and gtsam: only when poses are estimated

        if scans.odometry is not None and not scans.has_independent_odometry and not rec.poses_are_odometry:
            raise UserError(f"{args.log}: its odometry fields repeat its (corrected) poses, so there is no "
                            "independent motion prior to estimate from: use --poses log, or 'slam-ogm run LOG "
                            "--odometry synthetic' to estimate from noisy odometry and score against these poses")
        est = estimate_poses(scans)
        print(f"estimated {scans.n_scans} poses with kiss-icp + gtsam "
              f"({est.n_loop_closures} loop closures)")
        return scans.with_poses(est.poses)
    poses, _ = read_trajectory(args.poses, n_scans=scans.n_scans)
    return scans.with_poses(poses)


def summarise(result, graph) -> str:
    parts = [f"{result.method}: energy {result.energy:.6g}"]
    if not math.isnan(result.bound):
        parts.append(f"bound {result.bound:.6g}")
        parts.append(f"gap {100 * result.gap:.4g} %")
    wall = float(result.trace[-1, 1]) if len(result.trace) else 0.0
    stopped = result.info.get("stopped_by")
    parts.append(f"{graph.n_rays} rays, {graph.n_edges} edges, {wall:.2f} s ({result.cpu_seconds:.2f} CPU s)"
                 + (f", stopped by {stopped}" if stopped else ""))
    return ", ".join(parts)


def publish_map(prefix, *args, **kwargs) -> dict:
    """save_map as a command's last act: an interrupt that arrives while the map is published
    (held until the set is whole) or after it does not turn a complete map into a failure."""
    try:
        paths = save_map(prefix, *args, **kwargs)
    except KeyboardInterrupt as exc:
        if published(exc) is None:
            raise  # came before the commit: nothing was published, the temp files are gone
        print(f"note: the interrupt came after {prefix}.* had been written whole; kept it", file=sys.stderr)
        paths = {p.suffix[1:]: p for p in published(exc)}
    return paths


def write_map_bag_arg(path, maps, scans, mount, trajectory=None, *, values: str | None = None) -> None:
    """Maps (MapUpdates, or one (grid, labels, marginals, observed) stamped at the last scan), their trajectory
    (default the scan poses) and the scans as a ROS bag.

    values (`map --values`): "trinary" writes the labels (0 / 100, -1 unknown) even where there are marginals;
    "probability" the marginals in percent (the labels as 100 / 0 where there are none); None: the marginals
    where the update has them, else the labels (what `run` writes)."""
    if values not in (None, "trinary", "probability"):
        raise UserError(f"--values must be trinary or probability, got {values!r}")
    updates = maps if isinstance(maps, list) else [MapUpdate(None, *maps)]
    if values == "trinary":
        updates = [replace(u, probabilities=None) if u.occupancy is None else u for u in updates]
    counts = write_map_bag(path, updates, trajectory=trajectory, scans=scans, mount=mount)
    print(f"wrote {path}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))
