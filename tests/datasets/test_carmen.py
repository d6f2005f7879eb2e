"""CARMEN log reading and writing: round trips, message types, damaged files, the Radish logs."""

from __future__ import annotations

import gzip
import re
import time
from pathlib import Path

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.core.scans import LaserScans
from slam_ogm.io.carmen.no_return import find_no_return_value
from slam_ogm.io.carmen.reader import CarmenLog, read_carmen
from slam_ogm.io.carmen.writer import write_carmen
from tests.data import require_data


def random_scans(seed: int = 0, n_scans: int = 25, n_beams: int = 181, *, truth: bool = True,
                 angles: np.ndarray | None = None) -> LaserScans:
    rng = np.random.default_rng(seed)
    ranges = rng.uniform(0.1, 7.9, size=(n_scans, n_beams))
    ranges[rng.random(ranges.shape) < 0.1] = 8.0  # no-return readings
    poses = np.column_stack([rng.uniform(-20, 20, n_scans), rng.uniform(-20, 20, n_scans),
                             rng.uniform(-np.pi, np.pi, n_scans)])
    odometry = poses + rng.normal(0, 0.05, poses.shape)
    if angles is None:
        angles = np.linspace(-np.pi / 2, np.pi / 2, n_beams)
    return LaserScans(poses=poses, ranges=ranges, angles=angles, max_range=8.0,
                      timestamps=np.cumsum(rng.uniform(0.1, 0.3, n_scans)) + 1e5, odometry=odometry,
                      truth=poses + rng.normal(0, 0.02, poses.shape) if truth else None, name="sim")


def flaser(ranges, pose=(0.0, 0.0, 0.0), odom=None, stamp=1.0, tag="FLASER") -> str:
    odom = pose if odom is None else odom
    nums = " ".join(f"{r:g}" for r in ranges)
    return f"{tag} {len(ranges)} {nums} {' '.join(map(str, pose))} {' '.join(map(str, odom))} {stamp} host {stamp}"


def write_lines(path: Path, lines: list[str], compress: bool = False) -> Path:
    data = ("\n".join(lines) + "\n").encode()
    path.write_bytes(gzip.compress(data) if compress else data)
    return path


def good_log(n: int = 6, beams: int = 180) -> list[str]:
    rng = np.random.default_rng(1)
    lines = ["# test log", "PARAM robot_front_laser_max 8.0 nohost 0"]
    for t in range(n):
        lines.append(f"ODOM {t * 0.1} 0 0 0 0 0 {t} host {t}")
        lines.append(flaser(np.round(rng.uniform(0.5, 7.5, beams), 2), (t * 0.1, 0.0, 0.01 * t), stamp=t + 0.5))
    return lines


def assert_scans_match(got: LaserScans, want: LaserScans) -> None:
    assert got.ranges.shape == want.ranges.shape
    np.testing.assert_allclose(got.ranges, want.ranges, atol=1e-3)
    np.testing.assert_array_equal(got.hit, want.hit)
    np.testing.assert_allclose(got.poses, want.poses, atol=1e-6)
    np.testing.assert_allclose(got.angles, want.angles, atol=1e-6)
    np.testing.assert_allclose(got.max_range, want.max_range, rtol=1e-6)


# --- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["sim.log", "sim.log.gz"])
def test_round_trip_is_exact_to_a_millimetre(tmp_path, name):
    scans = random_scans(seed=3)
    path = tmp_path / name
    write_carmen(path, scans)
    assert (path.read_bytes()[:2] == b"\x1f\x8b") == name.endswith(".gz")
    got = read_carmen(path).scans
    assert_scans_match(got, scans)
    np.testing.assert_allclose(got.odometry, scans.odometry, atol=1e-6)
    np.testing.assert_allclose(got.truth, scans.truth, atol=1e-6)
    np.testing.assert_allclose(got.timestamps, scans.timestamps, atol=1e-6)
    assert not list(tmp_path.glob(".*tmp")), "temporary file left behind"


def test_round_trip_keeps_any_even_fan_and_explicit_odometry(tmp_path):
    scans = random_scans(seed=4, n_beams=100, truth=False, angles=np.linspace(-1.0, 1.2, 100))
    odometry = scans.poses + 0.5
    write_carmen(tmp_path / "a.log", scans, odometry=odometry)
    got = read_carmen(tmp_path / "a.log").scans
    assert_scans_match(got, scans)
    np.testing.assert_allclose(got.odometry, odometry, atol=1e-6)
    assert got.truth is None
    # An explicit spacing overrides the recorded fan with the FLASER convention.
    forced = read_carmen(tmp_path / "a.log", angle_spacing="n-1").scans
    assert forced.angles[0] == pytest.approx(-np.pi / 2) and forced.angles[-1] == pytest.approx(np.pi / 2)


def test_round_trip_keeps_invalid_readings_invalid(tmp_path):
    scans = random_scans(seed=5, truth=False)
    ranges = np.where(scans.valid, scans.ranges, np.nan)
    ranges[2, 7] = np.nan
    scans = LaserScans(poses=scans.poses, ranges=ranges, angles=scans.angles, max_range=8.0)
    write_carmen(tmp_path / "a.log", scans)
    got = read_carmen(tmp_path / "a.log").scans
    assert not got.valid[2, 7] and got.n_dropped == scans.n_dropped == 1
    assert got.timestamps is None  # none written (zeros), none read back


def test_write_rejects_uneven_beams(tmp_path):
    scans = random_scans(angles=np.sort(np.random.default_rng(0).uniform(-1, 1, 181)))
    with pytest.raises(UserError, match="evenly spaced"):
        write_carmen(tmp_path / "a.log", scans)
    assert not list(tmp_path.iterdir())


def test_gzip_is_told_by_magic_bytes_not_the_name(tmp_path):
    scans = random_scans(seed=6)
    write_carmen(tmp_path / "a.log.gz", scans)
    (tmp_path / "a.log.gz").rename(tmp_path / "plain_looking.txt")
    write_carmen(tmp_path / "b.log", scans)
    (tmp_path / "b.log").rename(tmp_path / "gzip_looking.gz")
    for name in ("plain_looking.txt", "gzip_looking.gz"):
        assert_scans_match(read_carmen(tmp_path / name).scans, scans)


# --- message types and conventions ----------------------------------------------------------


@pytest.mark.parametrize("n,spacing,step_deg", [(180, "auto", 1.0), (181, "auto", 1.0), (360, "auto", 0.5),
                                                 (361, "auto", 0.5), (180, "n-1", 180 / 179), (181, "n", 180 / 181)])
def test_flaser_beam_angles(tmp_path, n, spacing, step_deg):
    path = write_lines(tmp_path / "a.log", [flaser(np.full(n, 2.0))])
    angles = read_carmen(path, angle_spacing=spacing, max_range=8.0).scans.angles
    assert angles[0] == pytest.approx(-np.pi / 2)
    np.testing.assert_allclose(np.diff(angles), np.deg2rad(step_deg))


def test_laser_offset_moves_scan_and_odometry_poses_to_the_laser(tmp_path):
    path = write_lines(tmp_path / "a.log", ["PARAM robot_frontlaser_offset 0.5 nohost 0",
                                            flaser(np.full(180, 2.0), (1.0, 2.0, np.pi / 2), (3.0, 4.0, 0.0))])
    got = read_carmen(path, max_range=8.0)
    np.testing.assert_allclose(got.scans.poses, [[1.0, 2.5, np.pi / 2]], atol=1e-12)
    np.testing.assert_allclose(got.scans.odometry, [[3.5, 4.0, 0.0]], atol=1e-12)
    assert got.summary.laser_offset[0] == 0.5
    np.testing.assert_allclose(read_carmen(path, max_range=8.0, laser_offset=0.0).scans.poses,
                               [[1.0, 2.0, np.pi / 2]], atol=1e-12)


def test_rear_laser_reads_rlaser_facing_backwards(tmp_path):
    path = write_lines(tmp_path / "a.log", [flaser(np.full(180, 2.0), (1.0, 0.0, 0.0)),
                                            flaser(np.full(181, 3.0), (1.0, 0.0, 0.0), tag="RLASER")])
    front = read_carmen(path, max_range=8.0)
    rear = read_carmen(path, max_range=8.0, laser="rear")
    assert front.summary.laser_message == "FLASER" and front.scans.n_beams == 180
    assert rear.summary.laser_message == "RLASER" and rear.scans.n_beams == 181
    assert rear.scans.poses[0, 2] == pytest.approx(np.pi)


def test_robotlaser1_gives_laser_pose_angles_and_max_range(tmp_path):
    n = 5
    line = (f"ROBOTLASER1 0 -0.5 1.0 0.25 30.0 0.01 0 {n} 1 2 3 30 5 0 "
            f"1.5 2.5 0.3 1.0 2.0 0.3 0.1 0.0 0.5 0.5 0.0 12.5 host 12.5")
    path = write_lines(tmp_path / "a.log", [line, flaser(np.full(180, 2.0))])
    got = read_carmen(path)
    assert got.summary.laser_message == "ROBOTLASER1"
    np.testing.assert_allclose(got.scans.angles, -0.5 + 0.25 * np.arange(n))
    np.testing.assert_allclose(got.scans.poses, [[1.5, 2.5, 0.3]])
    assert got.scans.max_range == 30.0 and got.scans.hit[0].tolist() == [True, True, True, False, True]
    assert got.scans.timestamps.tolist() == [12.5]


def test_rawlaser_takes_the_latest_odom_pose(tmp_path):
    raw = "RAWLASER1 0 -1.5707963 3.1415926 0.0174533 8.0 0.01 0 3 1 2 3 0 {t} host {t}"
    lines = [raw.format(t=0.0), "ODOM 1 2 0.5 0 0 0 1 host 1", raw.format(t=1.1),
             "ODOM 3 4 0.7 0 0 0 2 host 2", "ODOM 5 6 0.9 0 0 0 3 host 3", raw.format(t=3.1)]
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.summary.n_skipped_no_pose == 1
    np.testing.assert_allclose(got.scans.poses, [[1, 2, 0.5], [5, 6, 0.9]])
    np.testing.assert_allclose(got.scans.timestamps, [1.1, 3.1])
    with pytest.raises(UserError, match="no ODOM or TRUEPOS"):
        read_carmen(write_lines(tmp_path / "b.log", [raw.format(t=0.0)]))


def test_truepos_before_every_scan_becomes_truth(tmp_path):
    lines = []
    for t in range(3):
        lines += [f"TRUEPOS {t} {t + 1} 0.1 9 9 9 {t} host {t}", flaser(np.full(180, 2.0), (t + 0.1, 0.0, 0.0))]
    got = read_carmen(write_lines(tmp_path / "a.log", lines), max_range=8.0)
    np.testing.assert_allclose(got.scans.truth, [[0, 1, 0.1], [1, 2, 0.1], [2, 3, 0.1]])
    # One scan without its own TRUEPOS: no truth rather than a stale one.
    got = read_carmen(write_lines(tmp_path / "b.log", lines + [flaser(np.full(180, 2.0))]), max_range=8.0)
    assert got.scans.truth is None and any("TRUEPOS" in n for n in got.summary.notes)


def test_max_range_option_then_param_then_data(tmp_path):
    ranges = np.r_[np.linspace(0.5, 7.0, 170), np.full(10, 32.767)]
    lines = [flaser(ranges, stamp=t + 1) for t in range(20)]
    from_data = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert from_data.scans.max_range == pytest.approx(32.767) and from_data.summary.no_return_value == \
        pytest.approx(32.767)
    assert from_data.summary.n_no_return == 200 and from_data.scans.hit.sum() == 20 * 170
    from_param = read_carmen(write_lines(tmp_path / "b.log", ["PARAM laser_front_laser_max_range 20 x 0"] + lines))
    assert from_param.scans.max_range == 20.0 and "PARAM" in from_param.summary.max_range_source
    assert read_carmen(tmp_path / "b.log", max_range=6.0).scans.max_range == 6.0


def test_find_no_return_value():
    rng = np.random.default_rng(7)
    hits = np.round(rng.gamma(2.0, 1.5, 20000), 2)
    assert find_no_return_value(np.r_[hits[hits < 8], np.full(300, 8.0)]) == 8.0
    assert find_no_return_value(np.r_[hits, np.full(300, 81.83), [81.9]]) == pytest.approx(81.83)
    assert find_no_return_value(rng.uniform(0, 10, 20000)) is None
    assert find_no_return_value(np.array([np.nan, -1.0])) is None


def test_no_spike_means_every_reading_is_a_hit(tmp_path):
    rng = np.random.default_rng(8)
    lines = [flaser(rng.uniform(0.5, 7.0, 180).round(4), stamp=t + 1) for t in range(10)]
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.summary.no_return_value is None and got.scans.hit.all()


# --- damaged files ----------------------------------------------------------------------------


def damaged_log() -> tuple[list[str], list[int]]:
    lines = good_log(6)
    bad = {4: flaser(np.full(179, 1.0))[:-10],                      # wrong field count
           6: flaser(np.full(180, 1.0)).replace(" 1 ", " x1 ", 1),  # not a number
           8: "FLASER many 1 2 3",                                   # beam count not a number
           10: flaser(np.full(180, 1.0), (np.nan, 0.0, 0.0)),       # pose not finite
           11: "ODOM 1 2"}                                          # too short
    for i, text in bad.items():
        lines[i - 1] = text
    return lines, sorted(bad)


def test_malformed_lines_are_skipped_with_their_line_numbers(tmp_path):
    lines, bad = damaged_log()
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.summary.n_malformed == len(bad) and got.summary.malformed_lines == bad
    assert got.scans.n_scans == 6 - 4
    assert "ODOM" in got.summary.describe() and "malformed" in got.summary.describe()


def test_strict_mode_names_file_and_line(tmp_path):
    lines, bad = damaged_log()
    path = write_lines(tmp_path / "a.log", lines)
    with pytest.raises(UserError) as err:
        read_carmen(path, strict=True)
    assert re.match(rf"{re.escape(str(path))}:(\d+): ", str(err.value))
    assert int(re.match(rf"{re.escape(str(path))}:(\d+): ", str(err.value)).group(1)) in bad
    assert "\n" not in str(err.value)


def test_only_the_first_ten_malformed_lines_are_kept(tmp_path):
    lines = good_log(3) + [f"FLASER 3 1 2 oops{i}" for i in range(25)]
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.summary.n_malformed == 25
    assert got.summary.malformed_lines == list(range(9, 19))


def test_unknown_messages_and_other_beam_counts_are_counted(tmp_path):
    lines = good_log(4) + ["NEFF 30", "NEFF 29", "SOMETHING else", flaser(np.full(361, 2.0))]
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.summary.unknown == {"NEFF": 2, "SOMETHING": 1} and got.summary.n_unknown == 3
    assert got.summary.n_skipped_beam_count == 1 and got.scans.n_scans == 4
    assert got.summary.messages["FLASER"] == 5 and got.summary.messages["ODOM"] == 4


def test_truncated_gzip_keeps_the_lines_before_the_cut(tmp_path):
    full = gzip.compress(("\n".join(good_log(40)) + "\n").encode())
    path = tmp_path / "cut.log.gz"
    path.write_bytes(full[: len(full) * 2 // 3])
    got = read_carmen(path)
    assert got.summary.truncated and 0 < got.scans.n_scans < 40
    with pytest.raises(UserError, match=rf"{re.escape(str(path))}:\d+: gzip data is truncated"):
        read_carmen(path, strict=True)


def garbage_files(tmp_path: Path) -> dict[str, Path]:
    rng = np.random.default_rng(11)
    files = {"missing": tmp_path / "missing.log", "folder": tmp_path}
    contents = {
        "empty": b"",
        "binary": rng.integers(0, 256, 5000, dtype=np.uint8).tobytes(),
        "printable noise": bytes(rng.integers(32, 127, 5000, dtype=np.uint8)),
        "gzip header only": b"\x1f\x8b\x08\x00",
        "gzip of binary": gzip.compress(rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()),
        "gzip of empty": gzip.compress(b""),
        "no laser": b"# nothing\nODOM 1 2 3 0 0 0 1 h 1\nPARAM a b\n",
        "only bad lasers": b"FLASER 3 1 2\nFLASER x\n",
        "laser without pose count": b"FLASER\n",
    }
    for name, data in contents.items():
        files[name] = tmp_path / f"{name.replace(' ', '_')}.log"
        files[name].write_bytes(data)
    return files


@pytest.mark.parametrize("strict", [False, True])
def test_bad_files_raise_user_error_only(tmp_path, strict):
    for name, path in garbage_files(tmp_path).items():
        with pytest.raises(UserError) as err:
            read_carmen(path, strict=strict)
        assert str(path) in str(err.value) and "\n" not in str(err.value), name


def test_mangled_logs_give_a_log_or_a_user_error(tmp_path):
    """Random damage anywhere in a log never lets another exception escape."""
    rng = np.random.default_rng(12)
    text = ("\n".join(good_log(8)) + "\nRAWLASER1 0 -1.5 3.1 0.1 8 0 0 3 1 2 3 1 5 0 h 0\n"
            "ROBOTLASER1 0 -0.5 1 0.25 30 0 0 2 1 2 0 1 2 3 1 2 3 0 0 0 0 0 1 h 1\n").encode()
    outcomes = {"log": 0, "error": 0}
    for i in range(120):
        data = bytearray(text)
        for _ in range(rng.integers(1, 6)):
            pos = int(rng.integers(0, len(data)))
            kind = rng.integers(0, 3)
            if kind == 0:
                del data[pos:pos + int(rng.integers(1, 40))]
            elif kind == 1:
                data[pos] = int(rng.choice(list(b" \n-.e1x#")))
            else:
                data[pos:pos] = bytes(rng.integers(32, 127, 5, dtype=np.uint8))
        raw = bytes(data) if i % 2 else gzip.compress(bytes(data))[: None if i % 3 else -7]
        path = tmp_path / f"m{i}.log"
        path.write_bytes(raw)
        for strict, laser in ((False, "front"), (True, "front"), (False, "rear")):
            try:
                got = read_carmen(path, strict=strict, laser=laser)
                assert isinstance(got, CarmenLog)
                outcomes["log"] += 1
            except UserError:
                outcomes["error"] += 1
    assert outcomes["log"] > 0 and outcomes["error"] > 0


@pytest.mark.parametrize("kwargs", [{"laser": "left"}, {"angle_spacing": "n+1"}, {"max_range": -1.0},
                                    {"max_range": "8"}, {"min_range": -0.1}, {"max_range": 1.0, "min_range": 2.0},
                                    {"laser_offset": float("nan")}])
def test_bad_options_raise_user_error(tmp_path, kwargs):
    path = write_lines(tmp_path / "a.log", good_log(2))
    with pytest.raises(UserError):
        read_carmen(path, **kwargs)


# --- the Radish logs ------------------------------------------------------------------------

# scans, beams, no-return value, median range (m): from shared/data/README.md
RADISH_LOGS = {"intel": (910, 180, 81.83, 2.06), "aces": (440, 180, 50.0, 2.34),
               "csail": (406, 361, 81.91, 2.12), "freiburg-101": (292, 360, 81.91, 5.7)}


def radish_log(name: str, **kwargs) -> CarmenLog:
    path = require_data("radish", f"{name}-corrected.log.gz")
    return read_carmen(path, progress=False, **kwargs)


def overlap_fraction(scans: LaserScans, angles: np.ndarray, poses: np.ndarray | None = None,
                     cell: float = 0.02, reach: float = 15.0) -> float:
    """Fraction of the hits of scan t+1 that land within one grid cell of a hit of scan t.

    A wrong beam-angle convention or laser mounting smears consecutive scans apart.
    Grid hashing: every hit gets an int64 key (scan, cell x, cell y); the hits of scan t
    are spread over their 3x3 neighbourhood and looked up with a binary search.
    """
    poses = scans.poses if poses is None else poses
    t, k = np.nonzero(scans.hit & (scans.ranges < reach))
    r = scans.ranges[t, k].astype(np.float64)
    a = poses[t, 2] + angles[k]
    cx = np.floor((poses[t, 0] + r * np.cos(a)) / cell).astype(np.int64) + (1 << 20)
    cy = np.floor((poses[t, 1] + r * np.sin(a)) / cell).astype(np.int64) + (1 << 20)
    key = (t.astype(np.int64) << 42) | (cx << 21) | cy
    near = np.sort(np.concatenate([key + (dx << 21) + dy for dx in (-1, 0, 1) for dy in (-1, 0, 1)]))
    query = key[t > 0] - (1 << 42)
    found = near[np.minimum(np.searchsorted(near, query), len(near) - 1)] == query
    return float(found.mean())


@pytest.mark.parametrize("name", sorted(RADISH_LOGS))
def test_radish_log_loads_as_documented(name):
    n_scans, n_beams, no_return, median = RADISH_LOGS[name]
    start = time.perf_counter()
    got = radish_log(name)
    seconds = time.perf_counter() - start
    scans, summary = got.scans, got.summary
    assert (scans.n_scans, scans.n_beams) == (n_scans, n_beams)
    assert summary.laser_message == "FLASER" and summary.n_malformed == 0
    assert summary.no_return_value == pytest.approx(no_return, abs=1e-4)
    assert scans.max_range <= summary.no_return_value
    assert not scans.hit[scans.ranges >= np.float32(no_return)].any()
    assert np.median(scans.ranges) == pytest.approx(median, abs=0.01)  # README: over all readings
    assert scans.odometry is not None and scans.timestamps is not None
    assert seconds < 5.0  # about 0.25 s for intel when the machine is quiet


@pytest.mark.parametrize("name", sorted(RADISH_LOGS))
def test_radish_angle_convention_gives_the_best_overlap(name):
    scans = radish_log(name, laser_offset=0.0).scans
    n = scans.n_beams
    by_n = overlap_fraction(scans, -np.pi / 2 + np.pi / n * np.arange(n))
    by_n1 = overlap_fraction(scans, -np.pi / 2 + np.pi / (n - 1) * np.arange(n))
    auto = overlap_fraction(scans, scans.angles)
    assert auto == max(by_n, by_n1)
    assert overlap_fraction(scans, -scans.angles) < 0.3 * auto  # mirrored fan
    assert overlap_fraction(scans, scans.angles + np.deg2rad(3)) < 0.8 * auto  # rotated fan


def test_freiburg_poses_are_already_laser_poses():
    """Its PARAM robot_frontlaser_offset is -0.04, but the corrected poses fit best unshifted:
    a corrected log (odometry fields equal to its poses) defaults to offset 0."""
    default = radish_log("freiburg-101")
    assert default.summary.laser_offset[0] == 0.0 and "corrected log" in default.summary.laser_offset_source
    with_param = radish_log("freiburg-101", laser_offset=-0.04)
    assert overlap_fraction(default.scans, default.scans.angles) > overlap_fraction(with_param.scans,
                                                                                    with_param.scans.angles) + 0.005


def test_concatenated_gzip_logs_are_read_whole(tmp_path):
    """`cat a.log.gz b.log.gz`: every member's scans, no false truncation note, --strict reads it."""
    single = tmp_path / "one.log.gz"
    write_carmen(single, random_scans(3, n_scans=30))
    double = tmp_path / "two.log.gz"
    double.write_bytes(single.read_bytes() * 2)
    got = read_carmen(double, strict=True)
    assert got.scans.n_scans == 60 and not got.summary.truncated


def test_doubled_intel_log_reads_twice_the_scans(tmp_path):
    """A log once misread as truncated: 1,820 scans, not 1,044 with a false truncation note."""
    path = require_data("radish", "intel-corrected.log.gz")
    one = read_carmen(path, strict=True).scans.n_scans
    doubled = tmp_path / "two.log.gz"
    doubled.write_bytes(path.read_bytes() * 2)
    got = read_carmen(doubled, strict=True)
    assert got.scans.n_scans == 2 * one == 1820 and not got.summary.truncated


# --- each rule of the reader on a log written out by hand --------------------------------------------


def test_the_whole_mounting_moves_the_robot_pose_to_the_laser(tmp_path):
    # laser 0.5 m ahead, 0.2 m to the left, turned 0.1 rad, on a robot at (1, 2) facing +y (pi / 2):
    # ahead is +y, left is -x, so the laser is at (1 - 0.2, 2 + 0.5) = (0.8, 2.5), heading pi / 2 + 0.1
    lines = ["PARAM robot_frontlaser_offset 0.5 nohost 0", "PARAM robot_frontlaser_side_offset 0.2 nohost 0",
             "PARAM robot_frontlaser_angular_offset 0.1 nohost 0",
             flaser(np.full(180, 2.0), (1.0, 2.0, np.pi / 2), (3.0, 4.0, 0.0))]
    got = read_carmen(write_lines(tmp_path / "a.log", lines), max_range=8.0)
    np.testing.assert_allclose(got.scans.poses, [[0.8, 2.5, np.pi / 2 + 0.1]], atol=1e-12)
    # odometry at (3, 4) facing +x: ahead is +x, left is +y
    np.testing.assert_allclose(got.scans.odometry, [[3.5, 4.2, 0.1]], atol=1e-12)
    assert got.summary.laser_offset == (0.5, 0.2, 0.1)


def test_a_corrected_log_keeps_its_poses_whatever_its_mounting_params(tmp_path):
    # odometry fields equal to the poses (Radish's corrected logs): the poses are laser poses already
    lines = ["PARAM robot_frontlaser_offset 0.5 nohost 0"]
    lines += [flaser(np.full(180, 2.0), (t * 0.5, 1.0, 0.2), stamp=t + 1.0) for t in range(3)]
    got = read_carmen(write_lines(tmp_path / "a.log", lines), max_range=8.0)
    np.testing.assert_allclose(got.scans.poses, [[0.0, 1.0, 0.2], [0.5, 1.0, 0.2], [1.0, 1.0, 0.2]], atol=1e-12)
    assert got.summary.laser_offset == (0.0, 0.0, 0.0)
    assert any("ignored PARAM robot_frontlaser_offset" in n for n in got.summary.notes)
    # asked for, the offset is applied all the same: 0.5 m along the heading 0.2
    forced = read_carmen(tmp_path / "a.log", max_range=8.0, laser_offset=0.5)
    np.testing.assert_allclose(forced.scans.poses[0], [0.5 * np.cos(0.2), 1.0 + 0.5 * np.sin(0.2), 0.2], atol=1e-12)


def test_a_reading_printed_as_the_max_range_is_a_no_return(tmp_path):
    # 8.2 has no float32 of its own: float32(8.2) = 8.19999981 < 8.2, so a compare in float64 would call it a hit
    ranges = [1.0, 8.2, 3.0, 8.2]
    lines = ["PARAM robot_front_laser_max 8.2 nohost 0"] + [flaser(ranges, stamp=t + 1.0) for t in range(3)]
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.scans.hit[0].tolist() == [True, False, True, False] and got.summary.n_no_return == 6


def test_without_a_max_range_every_reading_is_a_hit(tmp_path):
    # no option, no message field, no PARAM, no cluster: the threshold goes just above the longest reading
    lines = [flaser([1.0, 7.25, 3.0], stamp=t + 1.0) for t in range(3)]
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.scans.hit.all() and got.scans.max_range > 7.25 and got.scans.max_range == pytest.approx(7.25)
    assert "just above the longest reading" in got.summary.max_range_source


def test_flaser_angles_from_the_writers_params(tmp_path):
    # write_carmen's PARAMs carry any fan through FLASER: start -1.0 rad, 0.02 rad a beam
    lines = ["PARAM slam_ogm_front_laser_start_angle -1.0 nohost 0",
             "PARAM slam_ogm_front_laser_angular_resolution 0.02 nohost 0", flaser(np.full(5, 2.0))]
    got = read_carmen(write_lines(tmp_path / "a.log", lines), max_range=8.0)
    np.testing.assert_allclose(got.scans.angles, [-1.0, -0.98, -0.96, -0.94, -0.92], atol=1e-12)
    assert got.summary.angle_spacing == "from slam_ogm PARAMs"


def test_one_odd_scan_first_does_not_discard_the_rest(tmp_path):
    # the most common beam layout wins, wherever it starts
    lines = [flaser(np.full(181, 2.0), stamp=0.5)] + [flaser(np.full(180, 3.0), stamp=t + 1.0) for t in range(3)]
    got = read_carmen(write_lines(tmp_path / "a.log", lines), max_range=8.0)
    assert got.scans.n_scans == 3 and got.scans.n_beams == 180 and got.summary.n_skipped_beam_count == 1
    assert got.scans.timestamps.tolist() == [1.0, 2.0, 3.0]


def test_the_earliest_malformed_lines_are_kept_across_both_passes(tmp_path):
    # ODOM lines are read in the first pass, laser lines in the second: a bad ODOM late in the log is
    # reported before bad FLASERs early in it, and the ten kept are the ten first in the file
    lines = good_log(2)                                            # lines 1-6
    lines += [f"FLASER 3 1 2 oops{i}" for i in range(45)]          # lines 7-51
    lines += ["ODOM 1 2"] * 5                                      # lines 52-56
    got = read_carmen(write_lines(tmp_path / "a.log", lines))
    assert got.summary.n_malformed == 50
    assert got.summary.malformed_lines == list(range(7, 17))
    assert got.summary.malformed[0].startswith("7: FLASER")


def test_a_reading_printed_as_the_max_range_is_a_no_return_in_the_ray_graph_too(tmp_path):
    # the ray graph the solvers read agrees (its tracer is a numba kernel, which compares in float64)
    from slam_ogm.mapping.config import MappingConfig
    from slam_ogm.mapping.pipeline import build_graph
    from slam_ogm.model.sensor import SensorModel

    lines = ["PARAM robot_front_laser_max 8.2 nohost 0"] + [flaser([1.0, 8.2, 3.0, 8.2], stamp=t + 1.0) for t in range(3)]
    scans = read_carmen(write_lines(tmp_path / "a.log", lines)).scans
    graph = build_graph(scans, MappingConfig(resolution=0.5, usable_range=scans.max_range, model=SensorModel("pcsm")))
    assert graph.n_rays == 12 and graph.hit.tolist() == [True, False, True, False] * 3


def test_the_reason_a_line_is_skipped(tmp_path):
    lines = good_log(2)
    lines[3] = flaser(np.full(180, 1.0), (np.inf, 0.0, 0.0))           # line 4: a pose not finite
    lines.append(flaser(np.full(180, 1.0), (2e7, 0.0, 0.0), stamp=9.0))  # line 7: a pose beyond the world's bounds
    # line 9: NaN in a ROBOTLASER's laser configuration (its field of view), after a good one
    robot = "ROBOTLASER1 0 -0.5 {fov} 0.25 30.0 0.01 0 2 1 2 0 1.5 2.5 0.3 1.0 2.0 0.3 0.1 0.0 0.5 0.5 0.0 12.5 h 12.5"
    lines += [robot.format(fov="1.0"), robot.format(fov="nan")]
    got = read_carmen(write_lines(tmp_path / "a.log", lines), max_range=8.0)
    assert got.summary.laser_message == "ROBOTLASER1" and got.summary.malformed_lines == [9]
    assert "NaN or inf where a finite number is needed" in got.summary.malformed[0]
    flaser_only = [ln for ln in lines if not ln.startswith("ROBOTLASER")]
    got = read_carmen(write_lines(tmp_path / "b.log", flaser_only), max_range=8.0)
    assert got.summary.malformed_lines == [4, 7] and got.scans.n_scans == 1
    assert "NaN or inf where a finite number is needed" in got.summary.malformed[0]
    assert "pose x" in got.summary.malformed[1]


def test_a_param_the_reader_uses_that_is_surely_wrong_is_an_error_even_when_not_strict(tmp_path):
    for param in ("robot_front_laser_max -8", "robot_frontlaser_offset nan", "robot_front_laser_max 1e30"):
        path = write_lines(tmp_path / "a.log", [f"PARAM {param} nohost 0"] + good_log(2))
        with pytest.raises(UserError, match=f"{re.escape(str(path))}:1: PARAM {param.split()[0]} "):
            read_carmen(path)
    # a PARAM the reader does not use may say anything
    read_carmen(write_lines(tmp_path / "b.log", ["PARAM robot_max_velocity -8 nohost 0"] + good_log(2)))
