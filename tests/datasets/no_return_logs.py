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


def noisy_continuum_ranges(max_range: float = 8.0, sigma: float = 0.02, *, beyond: float = 1.25, n_scans: int = 750,
                           n_beams: int = 181, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Readings like `slam-ogm simulate --noise SIGMA`'s: surfaces at distances uniform up to `beyond` x the
    max range (a continuum of hits right up to it), each hit plus N(0, sigma) and printed to 0.1 mm, below
    the max range; beams that hit nothing (farther than max_range) read exactly max_range, and so do the few
    hits that noise pushes to it (the simulator clips them just below it, printed as max_range). Also the
    (T, K) no-return mask: the readings at max_range."""
    rng = np.random.default_rng(seed)
    true = rng.uniform(0.3, beyond * max_range, (n_scans, n_beams))
    ranges = np.clip(np.round(true + rng.normal(0.0, sigma, true.shape), 4), 0.0, None)
    no_return = (true >= max_range) | (ranges >= max_range)
    ranges[no_return] = max_range
    return ranges, no_return


def noisy_continuum_log(path: Path, max_range: float = 8.0, sigma: float = 0.02, *,
                        seed: int = 0) -> tuple[Path, np.ndarray]:
    """noisy_continuum_ranges written as a CARMEN log with PARAM robot_front_laser_max = max_range."""
    ranges, no_return = noisy_continuum_ranges(max_range, sigma, seed=seed)
    scans = LaserScans(poses=np.zeros((len(ranges), 3)), ranges=ranges,
                       angles=np.linspace(-np.pi / 2, np.pi / 2, ranges.shape[1]), max_range=1000.0)
    return write_pattern_log(path, scans, param=max_range), no_return
