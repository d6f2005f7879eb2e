"""The bench's reading section: CARMEN logs and ROS bags of the same scans read and written."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from ...core.scans import LaserScans
from ...io.carmen.reader import read_carmen
from ...io.carmen.writer import write_carmen
from ...io.ros.reader import read_bag
from ...io.ros.writer import write_bag
from ...sim.simulator import simulate
from .common import cave_world, median_time


def bench_bag_reading(n_scans: int, repeats: int) -> dict:
    """Seconds to read the same n_scans scans (with odometry and truth) from a CARMEN log and from an MCAP bag.

    A 120 s cave run repeated, moved on in time, until it has n_scans scans; both files are
    written once into a temporary folder, then each is read `repeats` times (medians).
    """


    base = simulate(cave_world(), seconds=120.0, seed=1, progress=False)
    reps = -(-n_scans // base.n_scans)
    tile = lambda a: np.concatenate([a] * reps)[:n_scans]  # noqa: E731
    period = base.timestamps[-1] + base.timestamps[1]
    stamps = (base.timestamps[None, :] + period * np.arange(reps)[:, None]).reshape(-1)[:n_scans]
    scans = LaserScans(poses=tile(base.poses), ranges=tile(np.where(base.valid, base.ranges, np.nan)),
                       angles=base.angles, max_range=base.max_range, timestamps=stamps,
                       odometry=tile(base.odometry), truth=tile(base.truth), name="bench", _derived=True)
    with tempfile.TemporaryDirectory() as tmp:
        log_path, bag_path = Path(tmp) / "bench.log", Path(tmp) / "bench.mcap"
        write_carmen(log_path, scans)
        write_bag(bag_path, scans)
        t_log = median_time(lambda: read_carmen(log_path, progress=False), repeats)
        t_bag = median_time(lambda: read_bag(bag_path, progress=False), repeats)
        sizes = {"log_mb": log_path.stat().st_size / 1e6, "bag_mb": bag_path.stat().st_size / 1e6}
    return {"scans": n_scans, "beams": scans.n_beams, "carmen_seconds": t_log, "bag_seconds": t_bag,
            "bag_over_carmen": t_bag / t_log, "bag_microseconds_per_scan": 1e6 * t_bag / n_scans, **sizes}
