"""ROS bags through the command line: simulate/convert/map/run with bags, and the issue's targets:
bags map to the same labels as the CARMEN path, CARMEN -> bag -> CARMEN keeps every reading and pose."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.app.cli import main
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.ros.reader import read_bag
from tests.data import require_data

RADISH = ["intel", "aces", "csail", "freiburg-101"]


def run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def agreement(a, b):
    a, b = np.load(a), np.load(b)
    assert np.array_equal(a["shape"], b["shape"]) and np.array_equal(a["origin"], b["origin"])  # identical grids
    return float(np.mean(a["labels"] == b["labels"]))


@pytest.fixture(scope="module")
def sim_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    for out in ("run.mcap", "run.log"):
        assert main(["simulate", "--seconds", "30", "--seed", "4", "--out", str(d / out)]) == 0
    return d


def test_simulator_bag_maps_like_its_carmen_log(sim_runs, tmp_path, capsys):
    # The log rounds ranges to 0.1 mm and poses to 1 um, the bag holds the simulation exactly; a grid
    # sized from the data can differ by a cell at its edge, so the bag is mapped on the log map's grid.
    code, _, err = run(["map", str(sim_runs / "run.log"), "--method", "ism", "--out", str(tmp_path / "log")], capsys)
    assert code == 0, err
    code, _, err = run(["map", str(sim_runs / "run.mcap"), "--method", "ism", "--grid", str(tmp_path / "log.yaml"),
                        "--out", str(tmp_path / "bag")], capsys)
    assert code == 0, err
    assert agreement(tmp_path / "bag.npz", tmp_path / "log.npz") >= 0.999
    bag = read_bag(sim_runs / "run.mcap")
    assert bag.summary.odom_topic == "/odom" and bag.summary.truth_topic == "/ground_truth"
    log = read_carmen(sim_runs / "run.log")
    assert np.abs(bag.scans.odometry - log.scans.odometry)[:, :2].max() < 1e-6  # the noisy odometry is in the bag


def test_map_out_bag_holds_grid_path_and_scans(sim_runs, tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    out_bag = tmp_path / "map.mcap"
    code, out, err = run(["map", str(sim_runs / "run.mcap"), "--method", "ism", "--resolution", "0.1",
                          "--out", str(tmp_path / "m"), "--out-bag", str(out_bag), "--values", "probability"],
                         capsys)
    assert code == 0, err
    npz = np.load(tmp_path / "m.npz")
    with AnyReader([out_bag]) as reader:
        topics = {t: i.msgcount for t, i in reader.topics.items()}
        grid = next(reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                    if c.topic == "/map")
    assert topics["/map"] == 1 and topics["/trajectory"] == 1 and topics["/scan"] == npz["extra_poses"].shape[0]
    ny, nx = npz["shape"]
    assert (grid.info.height, grid.info.width) == (ny, nx)
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == tuple(npz["origin"])
    data = grid.data.reshape(ny, nx)
    observed = npz["observed"]
    assert np.all((data == -1) == ~observed)
    # the ISM has probabilities (--values probability): percent, rounded
    np.testing.assert_array_equal(data[observed], np.rint(100 * npz["probabilities"][observed].astype(np.float64)))


def test_convert_both_ways_and_option_errors(sim_runs, tmp_path, capsys):
    code, out, err = run(["convert", str(sim_runs / "run.log"), str(tmp_path / "a.db3")], capsys)
    assert code == 0, err
    code, out, err = run(["convert", str(tmp_path / "a.db3"), str(tmp_path / "b.bag")], capsys)
    assert code == 0, err
    code, out, err = run(["convert", str(tmp_path / "b.bag"), str(tmp_path / "c.log")], capsys)
    assert code == 0, err
    a, c = read_carmen(sim_runs / "run.log").scans, read_carmen(tmp_path / "c.log").scans
    np.testing.assert_array_equal(a.ranges, c.ranges)
    np.testing.assert_allclose(c.poses, a.poses, atol=1e-6)
    np.testing.assert_allclose(c.truth, a.truth, atol=1e-6)
    for argv, message in ((["convert", str(sim_runs / "run.log"), str(tmp_path / "x.mcap"), "--scan-topic", "/s"],
                           "--scan-topic is for ROS bags"),
                          (["map", str(sim_runs / "run.mcap"), "--laser-offset", "0.1", "--out", str(tmp_path / "y")],
                           "--laser-offset is for CARMEN logs"),
                          (["map", str(sim_runs / "run.mcap"), "--scan-topic", "/odom", "--out", str(tmp_path / "y")],
                           "topic /odom carries nav_msgs/Odometry, not sensor_msgs/LaserScan")):
        code, out, err = run(argv, capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "y.npz").exists()


def test_run_on_a_robot_bag_with_odometry_only(tmp_path, capsys):
    from slam_ogm.io.ros.common import ODOMETRY, BagOutput
    from slam_ogm.io.ros.writer import pose_messages, scan_messages, scan_stamps_ns
    from slam_ogm.sim.simulator import simulate

    scans = simulate("cave", seconds=15, seed=5, progress=False)
    stamps = scan_stamps_ns(scans)[0]
    with BagOutput(tmp_path / "robot.mcap") as bag:  # a robot's bag: scans and drifting odometry, nothing else
        bag.write_in_time_order(scan_messages(bag, scans, stamps),
                                pose_messages(bag, "/odom", ODOMETRY, stamps, scans.odometry, "odom"))
    assert read_bag(tmp_path / "robot.mcap").summary.pose_source == "odometry /odom"
    code, out, err = run(["run", str(tmp_path / "robot.mcap"), "--method", "ism", "--resolution", "0.1",
                          "--budget", "2", "--out", str(tmp_path / "run"), "--out-bag", str(tmp_path / "out.mcap")],
                         capsys)
    assert code == 0, err
    assert (tmp_path / "run" / "report.json").exists() and read_bag(tmp_path / "out.mcap", pose_topic=None,
                                                                    odom_topic=None, scan_topic="/scan").scans.n_scans


@pytest.mark.parametrize("name", RADISH)
def test_radish_bags_map_like_the_logs_and_round_trip(name, tmp_path, capsys):
    log_path = require_data("radish", f"{name}-corrected.log.gz")
    bag_path, back = tmp_path / f"{name}.mcap", tmp_path / f"{name}.log.gz"
    assert run(["convert", str(log_path), str(bag_path)], capsys)[0] == 0
    assert run(["convert", str(bag_path), str(back)], capsys)[0] == 0
    for src, prefix in ((log_path, "log"), (bag_path, "bag")):
        code, _, err = run(["map", str(src), "--method", "ism", "--resolution", "0.1", "--out",
                            str(tmp_path / prefix)], capsys)
        assert code == 0, err
    assert agreement(tmp_path / "bag.npz", tmp_path / "log.npz") >= 0.999
    # the bag still knows that a corrected log's odometry is no motion prior
    code, _, err = run(["map", str(bag_path), "--poses", "estimate", "--out", str(tmp_path / "e")], capsys)
    assert code == 2 and "repeat its (corrected) poses" in err
    # CARMEN -> bag -> CARMEN: every reading and pose to the printed precision (headings modulo 2 pi)
    a, b = read_carmen(log_path, progress=False), read_carmen(back, progress=False)
    assert a.summary.laser_offset == pytest.approx(b.summary.laser_offset)
    np.testing.assert_array_equal(a.scans.ranges, b.scans.ranges)
    np.testing.assert_array_equal(a.scans.valid, b.scans.valid)
    for p, q in ((a.scans.poses, b.scans.poses), (a.scans.odometry, b.scans.odometry)):
        assert np.abs(p[:, :2] - q[:, :2]).max() <= 1e-6
        assert np.abs(np.angle(np.exp(1j * (p[:, 2] - q[:, 2])))).max() <= 1e-8
    assert a.scans.max_range == b.scans.max_range


def test_run_online_writes_one_grid_per_update(tmp_path, capsys):
    import json

    from rosbags.highlevel import AnyReader

    out, bag = tmp_path / "run", tmp_path / "online.mcap"
    code, _, err = run(["run", "--world", "cave", "--sim-seconds", "12", "--seed", "2", "--online", "--update-every",
                        "4", "--method", "ism", "--resolution", "0.1", "--budget", "1", "--out", str(out),
                        "--out-bag", str(bag)], capsys)
    assert code == 0, err
    updates = json.loads((out / "online.json").read_text())["updates"]
    grids, paths = [], []
    with AnyReader([bag]) as reader:
        scan_stamps = [ns for c, ns, _ in reader.messages() if c.topic == "/scan"]
        for c, ns, raw in reader.messages():
            if c.topic in ("/map", "/trajectory"):
                (grids if c.topic == "/map" else paths).append((ns, reader.deserialize(raw, c.msgtype)))
    assert len(grids) == len(paths) == len(updates) >= 2
    # each map at the stamp of the last scan it holds, its Path with the poses of those scans
    assert [ns for ns, _ in grids] == [scan_stamps[u["scans"] - 1] for u in updates]
    assert [len(p.poses) for _, p in paths] == [u["scans"] for u in updates]
    assert [[g.info.width, g.info.height] for _, g in grids] == [u["grid"] for u in updates]
    final = np.load(out / "ism_estimated.npz")
    data = grids[-1][1].data.reshape(final["shape"])
    assert np.array_equal(data == -1, ~final["observed"]) and set(np.unique(data)) <= set(range(-1, 101))
