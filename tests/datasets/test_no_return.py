"""No-return detection on the patterns real loggers write, and its bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.io.carmen.no_return import find_no_return_cluster
from slam_ogm.io.carmen.reader import read_carmen
from tests.datasets.no_return_logs import (PATTERNS, noisy_continuum_log, noisy_continuum_ranges, pattern_log,
                                          pattern_scans, write_pattern_log)


def wall_below_no_return(seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """An 8 m sensor (no-return written as 8.191 or 8.192) that faced a wall 7.80-7.95 m away for a while:
    the wall's readings are dense, 0.24-0.39 m below the no-return values. Also the no-return mask."""
    rng = np.random.default_rng(seed)
    ranges = np.minimum(np.round(rng.gamma(2.0, 1.2, (300, 100)), 2), 7.5)
    ranges[100:130, 40:60] = np.round(rng.uniform(7.80, 7.95, (30, 20)), 2)
    no_return = rng.random(ranges.shape) < 0.07
    ranges[no_return] = rng.choice([8.191, 8.192], int(no_return.sum()))
    return ranges, no_return


def test_a_wall_just_below_the_no_return_value_stays_hits(tmp_path):
    from slam_ogm.core.scans import LaserScans

    ranges, no_return = wall_below_no_return()
    got = find_no_return_cluster(ranges)
    # the cluster is the two values 0.001 m apart, not the wall 0.24 m below it
    assert got.low == pytest.approx(8.191, abs=1e-4) and got.high == pytest.approx(8.192, abs=1e-4)
    assert got.count == no_return.sum()
    scans = LaserScans(poses=np.zeros((len(ranges), 3)), ranges=ranges, angles=np.linspace(-np.pi / 2, np.pi / 2, 100),
                       max_range=100.0)
    log = read_carmen(write_pattern_log(tmp_path / "wall.log", scans))
    np.testing.assert_array_equal(log.scans.hit, ~no_return)



def test_a_cluster_is_five_times_denser_than_the_metre_below_it():
    # hits at every centimetre from 0.30 to 4.99 m, 20 readings each: 2000 in the metre below 5 m. On top, the
    # values 5.00 / 5.01 / 5.02 m n times each, 0.02 m wide (counted as 0.05 m): 3 n / 0.05 = 60 n per metre,
    # 0.03 n times the metre below. A wall the robot faced sits on such a continuum; a logger's value stands apart.
    hits = np.repeat(np.round(np.arange(0.30, 4.995, 0.01), 2), 20)
    for n, separated in ((100, False), (150, False), (200, True), (600, True)):  # 3x, 4.5x, 6x, 18x
        top = np.repeat([5.00, 5.01, 5.02], n)
        got = find_no_return_cluster(np.r_[hits, top])
        assert (got is not None) == separated, n
        if separated:
            assert got.low == pytest.approx(5.0, abs=1e-4) and got.count == 3 * n

@pytest.mark.parametrize("name", sorted(PATTERNS))
def test_each_logger_pattern_is_read_as_no_return(tmp_path, name):
    path, no_return = pattern_log(tmp_path / f"{name}.log", name)
    got = read_carmen(path)
    values = PATTERNS[name][0]
    assert got.scans.max_range == pytest.approx(min(values), abs=1e-4)
    np.testing.assert_array_equal(got.scans.hit, ~no_return)   # every cluster reading, and only those
    assert got.summary.n_no_return == no_return.sum()
    head = got.summary.headline()
    assert "no-return cluster" in head and f"{no_return.sum()} no-return readings" in head
    if name == "rare-81.9":
        assert 0.002 < no_return.mean() < 0.004


def test_param_at_or_below_the_cluster_wins(tmp_path):
    path, no_return = pattern_log(tmp_path / "a.log", "sick-mm-32.76", param=20.0)
    got = read_carmen(path)
    assert got.scans.max_range == 20.0 and got.summary.max_range_source == "PARAM robot_front_laser_max"
    np.testing.assert_array_equal(got.scans.hit, ~no_return)
    assert got.summary.no_return_cluster.low == pytest.approx(32.759, abs=1e-4)


def test_cluster_below_a_param_is_still_no_return_and_said_so(tmp_path):
    path, no_return = pattern_log(tmp_path / "a.log", "cluster-51", param=81.9)
    got = read_carmen(path)
    assert got.scans.max_range == pytest.approx(51.01, abs=1e-4)
    assert "below PARAM robot_front_laser_max 81.9" in got.summary.max_range_source
    np.testing.assert_array_equal(got.scans.hit, ~no_return)
    assert any("--max-range 81.9" in n for n in got.summary.notes)


def test_max_range_option_overrides_everything(tmp_path):
    path, no_return = pattern_log(tmp_path / "a.log", "cluster-51", param=81.9)
    got = read_carmen(path, max_range=51.12)
    assert got.scans.max_range == pytest.approx(51.12) and got.summary.max_range_source == "--max-range"
    assert got.scans.hit.sum() > (~no_return).sum()  # 51.01-51.10 are hits now, as asked


def wall_ranges(seed: int = 3) -> np.ndarray:
    """A robot wandering for 4 minutes among walls up to 5 m away, then facing a wall 5.0 m ahead
    for a minute: the wall's readings are the tight top of the range, but they sit on a continuum
    of nearer readings of the same kind of surface."""
    rng = np.random.default_rng(seed)
    wander = np.round(rng.uniform(0.3, 5.0, (3000, 181)), 2)
    facing = np.round(rng.uniform(0.3, 5.0, (750, 181)), 2)
    facing[:, 75:106] = np.round(5.0 + rng.normal(0, 0.01, (750, 31)), 2)
    return np.concatenate([wander, facing])


def test_a_real_wall_at_the_top_of_the_range_is_not_a_no_return():
    ranges = wall_ranges()
    top = ranges >= 4.97
    assert top.mean() > 0.03  # the wall is a big, tight cluster at the top ...
    assert find_no_return_cluster(ranges) is None  # ... but not separated from the readings below it


def test_wall_log_maps_every_reading_as_a_hit(tmp_path):
    from slam_ogm.core.scans import LaserScans

    ranges = wall_ranges()
    scans = LaserScans(poses=np.zeros((len(ranges), 3)), ranges=ranges, angles=np.linspace(-np.pi / 2, np.pi / 2, 181),
                       max_range=100.0)
    got = read_carmen(write_pattern_log(tmp_path / "wall.log", scans))
    assert got.summary.no_return_cluster is None and got.scans.hit.all()


def test_cluster_detection_needs_separation_not_rarity():
    rng = np.random.default_rng(5)
    hits = np.round(rng.gamma(2.0, 3.0, 100_000), 2)
    hits = hits[hits < 30]
    for share in (0.003, 0.01, 0.2):
        n = int(share * hits.size)
        cluster = rng.choice([32.759, 32.763, 32.767], n)
        got = find_no_return_cluster(np.r_[hits, cluster])
        assert got is not None and got.low == pytest.approx(32.759, abs=1e-4) and got.count == n
    # The same cluster where hits go on through it and beyond: no cluster at the top.
    more = np.round(rng.uniform(0, 40, 50_000), 2)
    assert find_no_return_cluster(np.r_[more, rng.choice([32.759, 32.767], 300)]) is None


def test_every_reading_a_no_return(tmp_path):
    from slam_ogm.app.cli import main

    scans, _ = pattern_scans((81.91,), (1.0,), 8.0, seconds=2.0)
    everything = scans.ranges.copy()
    everything[:] = 81.91
    from slam_ogm.core.scans import LaserScans

    path = write_pattern_log(tmp_path / "none.log", LaserScans(poses=scans.poses, ranges=everything,
                                                                 angles=scans.angles, max_range=1000.0,
                                                                 odometry=scans.odometry))
    got = read_carmen(path)
    assert got.scans.max_range == pytest.approx(81.91) and not got.scans.hit.any()
    assert main(["map", str(path), "--poses", "log", "--out", str(tmp_path / "m")]) == 2
    assert not list(tmp_path.glob("m.*"))


def test_max_range_below_every_reading_is_one_line(tmp_path, capsys):
    from slam_ogm.app.cli import main

    path, _ = pattern_log(tmp_path / "a.log", "sick-mm-32.76")
    assert main(["map", str(path), "--poses", "log", "--max-range", "0.01", "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no-return" in err


@pytest.mark.parametrize("name", sorted(PATTERNS))
def test_pattern_logs_map_with_no_flags(tmp_path, name, capsys):
    """`map LOG --poses log` sizes the grid to the 16 m cave, not to the no-return values."""
    from slam_ogm.app.cli import main
    from slam_ogm.maps.files import grid_from_yaml

    path, _ = pattern_log(tmp_path / f"{name}.log", name)
    assert main(["map", str(path), "--poses", "log", "--out", str(tmp_path / "m")]) == 0
    grid = grid_from_yaml(tmp_path / "m.yaml")
    assert grid.nx * grid.resolution < 16 + 2.5 and grid.ny * grid.resolution < 16 + 2.5
    assert "no-return cluster" in capsys.readouterr().out



@pytest.mark.parametrize("beyond", [1.05, 1.25])
@pytest.mark.parametrize("sigma", [0.01, 0.02, 0.05])
def test_noisy_hits_just_below_the_max_range_are_not_the_cluster(sigma, beyond):
    # Hits with additive noise run on right up to the max range, printed to 0.1 mm (counts of 1-3 per value);
    # the no-returns (5 % or 20 % of the readings) read exactly 8.0. A chain followed down from 8.0 meets only
    # that continuum: it stops there.
    for seed in range(3):
        ranges, no_return = noisy_continuum_ranges(8.0, sigma, beyond=beyond, seed=seed)
        got = find_no_return_cluster(ranges)
        assert got is not None and got.low == got.high == 8.0 and got.count == no_return.sum(), (seed, got)


def test_noisy_simulator_like_log_keeps_its_hits_below_the_max_range(tmp_path):
    path, no_return = noisy_continuum_log(tmp_path / "noisy.log", 8.0, 0.02)
    got = read_carmen(path)
    assert got.scans.max_range == 8.0 and got.summary.max_range_source == "PARAM robot_front_laser_max"
    near = (got.scans.ranges >= 8.0 - 0.3) & (got.scans.ranges < 8.0)
    assert near.sum() > 1000 and got.scans.hit[near].all()   # the hits between 7.7 and 8 m stay hits
    np.testing.assert_array_equal(got.scans.hit, ~no_return)
    assert got.summary.n_no_return == no_return.sum()


def test_simulated_noisy_log_keeps_its_param_max_range(tmp_path):
    """`slam-ogm simulate --noise 0.02`: hits up to 8 m with additive noise, no-returns at exactly 8.0."""
    from slam_ogm.io.carmen.writer import write_carmen
    from slam_ogm.sim.simulator import LaserConfig, simulate

    sim = simulate("cave", seconds=20.0, seed=1, laser=LaserConfig(max_range=8.0, noise_sigma=0.02), progress=False)
    write_carmen(tmp_path / "sim.log", sim)
    got = read_carmen(tmp_path / "sim.log")
    assert got.scans.max_range == 8.0 and got.summary.max_range_source == "PARAM robot_front_laser_max"
    near = (got.scans.ranges >= 8.0 - 0.3) & (got.scans.ranges < 8.0)
    assert near.sum() > 100 and got.scans.hit[near].all()
    assert got.summary.no_return_cluster.low == 8.0
