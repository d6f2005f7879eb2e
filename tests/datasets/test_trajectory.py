"""Trajectory files: TUM and `[t] x y theta`, round trips and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.io.trajectory import read_trajectory, write_trajectory


def wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def random_poses(seed: int = 0, n: int = 50) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(-9, 9, n)])
    return poses, 1.6e9 + np.cumsum(rng.uniform(0.05, 0.2, n))


def test_tum_round_trip_recovers_yaw_and_time(tmp_path):
    poses, stamps = random_poses(1)
    write_trajectory(tmp_path / "a.txt", poses, stamps)
    got, got_t = read_trajectory(tmp_path / "a.txt", n_scans=len(poses))
    np.testing.assert_allclose(got[:, :2], poses[:, :2], atol=1e-6)
    np.testing.assert_allclose(wrap(got[:, 2] - poses[:, 2]), 0.0, atol=1e-9)
    np.testing.assert_allclose(got_t, stamps, atol=1e-6)
    assert not list(tmp_path.glob(".*tmp"))


def test_tum_without_timestamps_writes_the_scan_index(tmp_path):
    poses, _ = random_poses(2, 5)
    write_trajectory(tmp_path / "a.txt", poses)
    assert read_trajectory(tmp_path / "a.txt")[1].tolist() == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("with_time", [False, True])
def test_xytheta_round_trip(tmp_path, with_time):
    poses, stamps = random_poses(3)
    write_trajectory(tmp_path / "a.txt", poses, stamps if with_time else None, fmt="xytheta")
    got, got_t = read_trajectory(tmp_path / "a.txt")
    np.testing.assert_allclose(got, poses, atol=1e-6)  # theta kept unwrapped
    if with_time:
        np.testing.assert_allclose(got_t, stamps, atol=1e-6)
    else:
        assert got_t is None


def test_tum_yaw_from_an_unnormalised_quaternion_and_comments(tmp_path):
    s = np.sin(np.pi / 4)
    text = ("# TUM trajectory\n\n"
            f"1.0 1 2 0 0 0 {2 * s} {2 * s}   # 90 degrees, quaternion scaled by 2\n"
            "2.0 3 4 0.5 0 0 0 -1\n")  # -1 is the identity too
    (tmp_path / "a.tum").write_text(text)
    poses, stamps = read_trajectory(tmp_path / "a.tum")
    np.testing.assert_allclose(poses, [[1, 2, np.pi / 2], [3, 4, 0.0]], atol=1e-12)
    assert stamps.tolist() == [1.0, 2.0]


@pytest.mark.parametrize("text,line,what", [
    ("1 2 3\n1 2 x\n", 2, "'x' is not a number"),
    ("1 2 3\n\n# c\n1 2 3 4\n", 4, "4 columns but line 1 has 3"),
    ("1 2 3 4 5\n", 1, "5 columns"),
    ("0 1 2 0 0 0 0 0\n", 1, "quaternion is zero"),
    ("1 2 3\n1 nan 3\n", 2, "NaN or inf"),
])
def test_bad_lines_name_the_line(tmp_path, text, line, what):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(UserError, match=rf"^{path}:{line}: .*{what}"):
        read_trajectory(path)


def test_pose_count_must_match_the_scans(tmp_path):
    write_trajectory(tmp_path / "a.txt", np.zeros((7, 3)), fmt="xytheta")
    with pytest.raises(UserError, match="7 poses .* 9"):
        read_trajectory(tmp_path / "a.txt", n_scans=9)


def test_unreadable_files_raise_user_error(tmp_path):
    (tmp_path / "empty.txt").write_text("# only a comment\n\n")
    (tmp_path / "binary.txt").write_bytes(bytes(range(128, 256)))
    for name in ("missing.txt", "empty.txt", "binary.txt", "."):
        with pytest.raises(UserError):
            read_trajectory(tmp_path / name)


def test_bad_writes_raise_user_error_and_keep_the_old_file(tmp_path):
    path = tmp_path / "a.txt"
    write_trajectory(path, np.ones((3, 3)), fmt="xytheta")
    before = path.read_bytes()
    for kwargs in ({"poses": np.ones((3, 2))}, {"poses": np.full((3, 3), np.nan)},
                   {"poses": np.ones((3, 3)), "timestamps": np.ones(4)}, {"poses": np.ones((3, 3)), "fmt": "kitti"}):
        with pytest.raises(UserError):
            write_trajectory(path, **kwargs)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
    # like every writer of the project (slam_ogm.io.atomic), a missing folder is made
    write_trajectory(tmp_path / "new" / "a.txt", np.ones((3, 3)))
    assert (tmp_path / "new" / "a.txt").exists()
