"""CARMEN logs that reproduce the no-return patterns of real loggers, built from a
simulated cave run: hits printed to the centimetre, every no-return beam written as one of a
small cluster of values, and no max-range PARAM unless asked."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_ogm.core.scans import LaserScans
from slam_ogm.io.carmen.writer import write_carmen
from slam_ogm.sim.simulator import LaserConfig, simulate

# name: (cluster values, their weights, simulated sensor reach in m)
PATTERNS = {
    "sick-mm-32.76": ((32.759, 32.761, 32.763, 32.765, 32.767), (0.05, 0.05, 0.1, 0.2, 0.6), 8.0),
    "cluster-51": ((51.01, 51.05, 51.10, 51.15, 51.16), (0.1, 0.1, 0.2, 0.4, 0.2), 8.0),
    "rare-81.9": ((81.87, 81.89, 81.91), (0.2, 0.3, 0.5), 9.3),   # about 0.3 % of the readings
    "sick-8m-8.19": ((8.191, 8.192), (0.5, 0.5), 8.0),           # just above hits that reach 8 m
}


def pattern_scans(values, weights, reach: float, *, seconds: float = 20.0, seed: int = 1) -> tuple[LaserScans, np.ndarray]:
    """Scans whose no-return readings are drawn from `values`; also the (T, K) no-return mask."""
    sim = simulate("cave", seconds=seconds, seed=seed, laser=LaserConfig(max_range=reach, noise_sigma=0.01),
                   progress=False)
    rng = np.random.default_rng(seed)
    no_return = ~sim.hit
    ranges = np.round(sim.ranges.astype(np.float64), 2)
    ranges[no_return] = rng.choice(values, int(no_return.sum()), p=np.asarray(weights) / np.sum(weights))
    scans = LaserScans(poses=sim.poses, ranges=ranges, angles=sim.angles, max_range=1000.0,
                       timestamps=sim.timestamps, odometry=sim.odometry, name=sim.name)
    return scans, no_return


def write_pattern_log(path: Path, scans: LaserScans, *, param: float | None = None) -> Path:
    """`scans` as a CARMEN log without its max-range PARAM (or with `param` instead)."""
    write_carmen(path, scans)
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("PARAM robot_front_laser_max")]
    if param is not None:
        lines.insert(3, f"PARAM robot_front_laser_max {param:g} nohost 0")
    path.write_text("\n".join(lines) + "\n")
    return path


def pattern_log(path: Path, name: str, *, param: float | None = None) -> tuple[Path, np.ndarray]:
    values, weights, reach = PATTERNS[name]
    scans, no_return = pattern_scans(values, weights, reach)
    return write_pattern_log(path, scans, param=param), no_return
