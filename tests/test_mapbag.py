"""Maps as ROS bags: OccupancyGrid values worked out by hand, one grid and a growing Path per update."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.maps.bag import MapUpdate, occupancy_values, write_map_bag


def test_occupancy_values_by_hand():
    labels = np.array([1, 0, 1, 0])
    observed = np.array([True, True, False, True])
    assert occupancy_values(labels, observed).tolist() == [100, 0, -1, 0]  # map_server's trinary values
    p = np.array([0.994, 0.004, 0.5, 0.256])
    assert occupancy_values(labels, observed, p).tolist() == [99, 0, -1, 26]
    assert occupancy_values(np.array([1, -1, 0])).tolist() == [100, -1, 0]  # negative label = unknown


def test_one_grid_and_a_growing_path_per_update(tmp_path):
    grid = GridSpec(origin=(-1.0, 2.0), resolution=0.5, shape=(2, 3))  # 2 rows (y), 3 columns (x)
    first = np.array([0, 0, 1, 0, 0, 0])
    second = np.array([0, 1, 1, 0, 0, 1])
    traj = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.5], [2.0, 1.0, 1.0]])
    path = tmp_path / "online.mcap"
    counts = write_map_bag(path, [(1.0, grid, first, None), MapUpdate(3.0, grid, second, None)],
                           trajectory=traj, trajectory_stamps=np.array([0.5, 1.0, 2.5]))
    assert counts == {"/map": 2, "/trajectory": 2}
    grids, paths = [], []
    with AnyReader([path]) as reader:
        for conn, ns, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            (grids if conn.topic == "/map" else paths).append((ns, msg))
    assert [ns for ns, _ in grids] == [1_000_000_000, 3_000_000_000]
    g = grids[1][1]
    assert (g.info.width, g.info.height, g.info.resolution) == (3, 2, 0.5)
    assert (g.info.origin.position.x, g.info.origin.position.y) == (-1.0, 2.0)
    assert g.header.frame_id == "map"
    # row-major from the lower-left cell, rows growing with y
    assert g.data.tolist() == [0, 100, 100, 0, 0, 100]
    assert [len(m.poses) for _, m in paths] == [2, 3]  # the poses up to each update
    last = paths[1][1].poses[2].pose
    assert (last.position.x, last.position.y) == (2.0, 1.0)
    assert 2 * np.arctan2(last.orientation.z, last.orientation.w) == pytest.approx(1.0)


def test_bad_updates_leave_nothing(tmp_path):
    grid = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(2, 2))
    with pytest.raises(UserError, match="3 labels for a grid of 4 cells"):
        write_map_bag(tmp_path / "bad.mcap", [(0.0, grid, np.zeros(3), None)])
    with pytest.raises(UserError, match="no map"):
        write_map_bag(tmp_path / "none.mcap", [])
    assert list(tmp_path.iterdir()) == []


def _read_grid(path):
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic == "/map":
                return reader.deserialize(raw, conn.msgtype)
    raise AssertionError("no /map")


@pytest.mark.parametrize("values", ["trinary", "probability", None])
def test_map_values_in_the_bag(tmp_path, values, capsys):
    from slam_ogm.app.commands.common import write_map_bag_arg

    grid = GridSpec(origin=(0.0, 0.0), resolution=0.1, shape=(4, 5))
    rng = np.random.default_rng(0)
    labels = (rng.random(grid.n_cells) < 0.4).astype(np.uint8)
    observed = rng.random(grid.n_cells) < 0.8
    p = rng.random(grid.n_cells).astype(np.float32)
    path = tmp_path / f"{values}.mcap"
    write_map_bag_arg(path, (grid, labels, p, observed), None, (0.0, 0.0, 0.0), values=values)
    data = np.asarray(_read_grid(path).data, np.int64)
    assert np.all(data[~observed] == -1)
    if values == "trinary":  # the labels, whatever the marginals
        assert data[observed].tolist() == (100 * labels[observed]).tolist()
    else:  # P(occupied) in percent: read back within 1/100
        assert np.max(np.abs(data[observed] / 100 - p[observed])) <= 0.005 + 1e-6
    # no marginals: the labels as 100 / 0 either way
    write_map_bag_arg(tmp_path / "l.mcap", (grid, labels, None, observed), None, (0.0, 0.0, 0.0), values=values)
    data = np.asarray(_read_grid(tmp_path / "l.mcap").data, np.int64)
    assert data.tolist() == np.where(observed, 100 * labels.astype(int), -1).tolist()
