"""ROS bags in: read_bag against bags built message by message with rosbags itself (not our writer),
expected values worked out by hand; our writer's bags in every format read back exactly; bad bags
give one-line errors or counted skips."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.io.ros.reader import read_bag
from slam_ogm.io.ros.writer import write_bag
from slam_ogm.sim.simulator import simulate

NS = 1_000_000_000


# ------------------------------------------------------------------ bags built by hand with rosbags
def _types():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


TS = _types()
T = TS.types


def _stamp(ns):
    return T["builtin_interfaces/msg/Time"](sec=ns // NS, nanosec=ns % NS)


def _header(ns, frame):
    return T["std_msgs/msg/Header"](stamp=_stamp(ns), frame_id=frame)


def _quat(yaw):  # rotation about z, written out
    return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(x, y, yaw):
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=_quat(yaw))


def scan(ns, ranges, *, angle_min=-0.5, inc=0.5, rmin=0.1, rmax=10.0, frame="laser"):
    r = np.asarray(ranges, dtype=np.float32)
    return ("/scan", "sensor_msgs/msg/LaserScan", ns, T["sensor_msgs/msg/LaserScan"](
        header=_header(ns, frame), angle_min=angle_min, angle_max=angle_min + inc * (len(r) - 1),
        angle_increment=inc, time_increment=0.0, scan_time=0.1, range_min=rmin, range_max=rmax, ranges=r,
        intensities=np.zeros(0, np.float32)))


def odom(ns, x, y, yaw, *, topic="/odom", child="base_link"):
    z36 = np.zeros(36)
    v = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return (topic, "nav_msgs/msg/Odometry", ns, T["nav_msgs/msg/Odometry"](
        header=_header(ns, "odom"), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(x, y, yaw), covariance=z36),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=v, angular=v),
                                                         covariance=z36)))


def pose_stamped(ns, x, y, yaw, topic="/slam/pose"):
    return (topic, "geometry_msgs/msg/PoseStamped", ns,
            T["geometry_msgs/msg/PoseStamped"](header=_header(ns, "map"), pose=_pose(x, y, yaw)))


def tf_static(parent, child, x, y, yaw, *, roll=0.0):
    # rotation = Rz(yaw) * Rx(roll), as a quaternion product written out
    cz, sz, cx, sx = math.cos(yaw / 2), math.sin(yaw / 2), math.cos(roll / 2), math.sin(roll / 2)
    q = T["geometry_msgs/msg/Quaternion"](x=cz * sx, y=sz * sx, z=sz * cx, w=cz * cx)
    tr = T["geometry_msgs/msg/TransformStamped"](
        header=_header(0, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.3),
                                                   rotation=q))
    return ("/tf_static", "tf2_msgs/msg/TFMessage", 0, T["tf2_msgs/msg/TFMessage"](transforms=[tr]))


def make_bag(path: Path, messages) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer

    folder = path.with_suffix("")
    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for topic, typ, ns, msg in messages:
            if (topic, typ) not in conns:
                conns[(topic, typ)] = w.add_connection(topic, typ, typestore=TS)
            w.write(conns[(topic, typ)], ns, TS.serialize_cdr(msg, typ))
    (folder / f"{folder.name}.mcap").rename(path)
    return path


def test_beam_fan_no_return_rule_and_interpolated_mounted_odometry(tmp_path):
    inf = np.inf
    msgs = [tf_static("base_link", "laser", 0.2, 0.1, math.pi / 2),
            odom(0, 0.0, 0.0, 0.0), odom(NS, 1.0, 0.0, 0.0), odom(2 * NS, 1.0, 2.0, math.pi / 2),
            scan(NS // 4, [1.0, inf, -inf]), scan(3 * NS // 2, [np.nan, 12.0, 0.05])]
    bag = read_bag(make_bag(tmp_path / "a.mcap", msgs))
    s = bag.scans
    np.testing.assert_allclose(s.angles, [-0.5, 0.0, 0.5])
    assert s.max_range == 10.0 and s.min_range == pytest.approx(0.1)
    # scan 1: 1.0 is a hit, +inf a no-return beam, -inf too close (dropped)
    assert s.hit[0].tolist() == [True, False, False] and s.valid[0].tolist() == [True, True, False]
    # scan 2: NaN dropped, 12 > range_max a no-return beam, 0.05 < range_min dropped
    assert s.valid[1].tolist() == [False, True, False] and not s.hit[1].any()
    np.testing.assert_allclose(s.timestamps, [0.25, 1.5])
    # robot at t=0.25: (0.25, 0, 0); laser mounted 0.2 ahead, 0.1 left, turned 90 degrees
    np.testing.assert_allclose(s.poses[0], [0.45, 0.1, math.pi / 2], atol=1e-12)
    # robot at t=1.5: halfway between (1, 0, 0) and (1, 2, pi/2): (1, 1, pi/4)
    c, sn = math.cos(math.pi / 4), math.sin(math.pi / 4)
    np.testing.assert_allclose(s.poses[1], [1 + 0.2 * c - 0.1 * sn, 1 + 0.2 * sn + 0.1 * c, 3 * math.pi / 4],
                               atol=1e-12)
    np.testing.assert_array_equal(s.odometry, s.poses)
    assert bag.summary.pose_source == "odometry /odom"
    assert bag.summary.n_no_return == 2 and bag.summary.n_too_close == 2 and bag.summary.n_nan == 1


def test_heading_interpolates_across_pi_and_pose_topic_wins(tmp_path):
    msgs = [odom(0, 0.0, 0.0, 3.0), odom(NS, 0.0, 0.0, -3.0),
            pose_stamped(0, 5.0, 5.0, 0.0), pose_stamped(NS, 7.0, 5.0, 0.0), scan(NS // 2, [1.0, 2.0])]
    bag = read_bag(make_bag(tmp_path / "b.mcap", msgs), pose_topic="/slam/pose")
    s = bag.scans
    # odometry turns the short way through pi: halfway is pi, not 0
    assert abs(abs(s.odometry[0, 2]) - math.pi) < 1e-9
    np.testing.assert_allclose(s.poses[0], [6.0, 5.0, 0.0], atol=1e-12)  # no tf_static: laser at the robot
    assert "no /tf_static" in bag.summary.mount_source


def test_upside_down_laser_mirrors_the_fan(tmp_path):
    msgs = [tf_static("base_link", "laser", 0.0, 0.0, 0.0, roll=math.pi), odom(0, 0, 0, 0), odom(NS, 0, 0, 0),
            scan(NS // 2, [1.0, 1.0, 1.0], angle_min=0.0, inc=0.5)]
    s = read_bag(make_bag(tmp_path / "m.mcap", msgs)).scans
    np.testing.assert_allclose(s.angles, [0.0, -0.5, -1.0], atol=1e-12)


def test_tf_chain_and_odometry_child_frame(tmp_path):
    msgs = [tf_static("base_footprint", "base_link", 0.1, 0.0, 0.0), tf_static("base_link", "laser", 0.2, 0.0, 0.0),
            odom(0, 0, 0, 0, child="base_footprint"), odom(NS, 0, 0, 0, child="base_footprint"), scan(NS // 2, [1.0])]
    bag = read_bag(make_bag(tmp_path / "c.mcap", msgs))
    np.testing.assert_allclose(bag.summary.laser_mount, [0.3, 0.0, 0.0], atol=1e-12)
    assert bag.summary.base_frame == "base_footprint"


# ------------------------------------------------------------------ our writer, every format
@pytest.fixture(scope="module")
def sim():
    return simulate("cave", seconds=6, seed=2, progress=False)


@pytest.mark.parametrize("name", ["run.mcap", "run.db3", "run.bag", "run_folder"])
def test_written_bags_read_back_exactly(sim, tmp_path, name):
    path = tmp_path / name
    write_bag(path, sim, mount=(0.15, -0.05, 0.1))
    bag = read_bag(path)
    s = bag.scans
    assert bag.summary.pose_source == "pose topic /slam_ogm/poses" and bag.summary.truth_topic == "/ground_truth"
    np.testing.assert_array_equal(s.ranges, sim.ranges)
    np.testing.assert_array_equal(s.valid, sim.valid)
    for got, want in ((s.poses, sim.poses), (s.odometry, sim.odometry), (s.truth, sim.truth)):
        np.testing.assert_allclose(got[:, :2], want[:, :2], atol=1e-9)
        np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 2] - want[:, 2]))), 0, atol=1e-9)
    np.testing.assert_allclose(s.angles, sim.angles, atol=1e-6)  # LaserScan holds float32 angles
    np.testing.assert_allclose(s.timestamps, sim.timestamps, atol=1e-9)
    np.testing.assert_allclose(bag.summary.laser_mount, (0.15, -0.05, 0.1), atol=1e-7)


def test_writing_replaces_atomically_and_refuses_other_files(sim, tmp_path):
    path = tmp_path / "x.mcap"
    write_bag(path, sim)
    write_bag(path, sim.subset(slice(0, 5)))
    assert read_bag(path).scans.n_scans == 5
    assert [p.name for p in tmp_path.iterdir()] == ["x.mcap"]  # no staging folder left
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder" / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="not a bag"):
        write_bag(tmp_path / "folder", sim)
    assert (tmp_path / "folder" / "notes.txt").read_text() == "mine"


def test_failed_write_leaves_nothing(sim, tmp_path):
    uneven = type(sim)(poses=sim.poses[:3], ranges=sim.ranges[:3, :3], angles=[0.0, 0.1, 0.3], max_range=8.0)
    with pytest.raises(UserError, match="evenly spaced"):
        write_bag(tmp_path / "u.mcap", uneven)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ bad bags
def test_no_laser_scan_topic(tmp_path):
    path = make_bag(tmp_path / "n.mcap", [odom(0, 0, 0, 0)])
    with pytest.raises(UserError, match=r"no sensor_msgs/LaserScan topic; topics: /odom \(nav_msgs/Odometry\)"):
        read_bag(path)


def test_two_candidate_topics_are_listed(tmp_path):
    extra = scan(NS, [1.0])
    msgs = [odom(0, 0, 0, 0), odom(2 * NS, 0, 0, 0), scan(NS, [1.0]), ("/scan2",) + extra[1:],
            odom(0, 0, 0, 0, topic="/odometry/filtered")]
    path = make_bag(tmp_path / "two.mcap", msgs)
    with pytest.raises(UserError, match=r"2 sensor_msgs/LaserScan topics \(/scan, /scan2\): choose one with "
                                        r"--scan-topic"):
        read_bag(path)
    with pytest.raises(UserError, match=r"/odom, /odometry/filtered\): choose one with --odom-topic"):
        read_bag(path, scan_topic="/scan2")
    assert read_bag(path, scan_topic="/scan2", odom_topic="/odom").scans.n_scans == 1


def test_wrong_type_on_the_named_topic(tmp_path):
    path = make_bag(tmp_path / "w.mcap", [odom(0, 0, 0, 0), scan(0, [1.0])])
    with pytest.raises(UserError, match="topic /odom carries nav_msgs/Odometry, not sensor_msgs/LaserScan"):
        read_bag(path, scan_topic="/odom")
    with pytest.raises(UserError, match="no topic /nope; topics:"):
        read_bag(path, pose_topic="/nope")


def test_fan_changing_mid_bag_and_stamps_going_backwards_are_counted_skips(tmp_path):
    scans = [scan(1 * NS, [1.0, 1.0]), scan(2 * NS, [1.0, 1.0], inc=0.25), scan(3 * NS, [1.0, 1.0, 1.0]),
             scan(4 * NS, [2.0, 2.0]), scan(int(3.5 * NS), [3.0, 3.0]), scan(4 * NS, [3.0, 3.0]),
             scan(5 * NS, [4.0, 4.0]), scan(11 * NS, [5.0, 5.0])]
    # recorded in this order (receive times increase), whatever their header stamps say
    msgs = [odom(k * NS, k / 10, 0, 0) for k in range(11)] + [m[:2] + (k * NS + 1,) + m[3:] for k, m in enumerate(scans)]
    path = make_bag(tmp_path / "f.mcap", msgs)
    bag = read_bag(path)
    assert bag.scans.ranges[:, 0].tolist() == [1.0, 2.0, 4.0]
    s = bag.summary
    assert (s.n_skipped_geometry, s.n_skipped_backwards, s.n_skipped_no_pose) == (2, 2, 1)
    assert "skipped 2 scans whose stamps go backwards" in s.describe()
    with pytest.raises(UserError, match="change their beam count, angle_min or angle_increment"):
        read_bag(path, strict=True)


def test_truncated_mcap_is_read_up_to_the_damage(tmp_path):
    long = simulate("cave", seconds=60, seed=2, progress=False)  # several 1 MB chunks
    good = tmp_path / "g.mcap"
    write_bag(good, long)
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    bag = read_bag(cut)
    n = bag.scans.n_scans
    assert 0.2 * long.n_scans < n < 0.8 * long.n_scans
    np.testing.assert_array_equal(bag.scans.ranges, long.ranges[:n])  # the scans before the damage, unchanged
    assert "truncated or damaged after byte" in bag.summary.describe()
    with pytest.raises(UserError, match="truncated or damaged"):
        read_bag(cut, strict=True)
    cut.write_bytes(data[:2000])  # inside the first chunk: nothing to read
    with pytest.raises(UserError, match="truncated or damaged after byte .* give no scans"):
        read_bag(cut)


def test_garbage_bags_are_one_line_errors(sim, tmp_path):
    good = tmp_path / "g.mcap"
    write_bag(good, sim)
    data = good.read_bytes()
    for name, blob in (("junk.mcap", b"not a bag at all" * 10), ("empty.mcap", b""),
                       ("cut.bag", b"#ROSBAG V2.0\n" + data[100:400]), ("cut.db3", data[:3000])):
        p = tmp_path / name
        p.write_bytes(blob)
        with pytest.raises(UserError) as err:
            read_bag(p)
        assert str(err.value).startswith(f"{p}: not a readable bag") and "\n" not in str(err.value)
    with pytest.raises(UserError, match="no such bag"):
        read_bag(tmp_path / "missing.mcap")


def test_cdr_fast_path_reads_what_rosbags_decodes(tmp_path, monkeypatch):
    import slam_ogm.io.ros.cdr as cdr

    msgs = [tf_static("base_link", "laser_frame_long_name", 0.2, 0.1, 0.3), odom(0, 0.5, 0.25, 0.1, child="bf"),
            odom(NS, 1.0, 0.0, -0.2, child="bf"), pose_stamped(0, 5.0, 5.0, 0.7), pose_stamped(NS, 7.0, 5.0, 0.9),
            ("/pc", "geometry_msgs/msg/PoseWithCovarianceStamped", 0, T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=_header(0, "m"), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(1.0, 2.0, 0.3),
                                                                                       covariance=np.zeros(36)))),
            ("/pc", "geometry_msgs/msg/PoseWithCovarianceStamped", NS, T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=_header(NS, "m"), pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(3.0, 2.0, 0.5),
                                                                                        covariance=np.zeros(36)))),
            scan(NS // 3, [1.0, 2.5, np.inf], frame="laser_frame_long_name"), scan(NS // 2, [3.0, 0.5, 1.5], frame="x")]
    path = make_bag(tmp_path / "cdr.mcap", msgs)
    for topic in ("/slam/pose", "/pc"):
        fast = read_bag(path, pose_topic=topic)
        monkeypatch.setattr(cdr, "is_fast", lambda raw: False)
        slow = read_bag(path, pose_topic=topic)
        monkeypatch.undo()
        for name in ("poses", "odometry", "ranges", "timestamps", "angles"):
            np.testing.assert_array_equal(getattr(fast.scans, name), getattr(slow.scans, name))
        assert fast.summary.laser_mount == slow.summary.laser_mount and fast.summary.base_frame == "bf"
        assert fast.summary.frame_id == "laser_frame_long_name"


def test_written_stamps_always_increase():
    from slam_ogm.core.scans import LaserScans
    from slam_ogm.io.ros.writer import scan_stamps_ns

    def stamps(t):
        s = LaserScans(poses=np.zeros((len(t), 3)), ranges=np.ones((len(t), 1)), angles=[0.0], max_range=5.0,
                       timestamps=t)
        return scan_stamps_ns(s)

    ns, note = stamps([1.0, 2.0, 1.5, 1.5, 3.0])  # backwards, then repeated: moved just after the one before
    assert ns.tolist() == [1 * NS, 2 * NS, 2 * NS + 1000, 2 * NS + 2000, 3 * NS] and note.startswith("2 stamps")
    ns, note = stamps([7.0, 7.0, 7.0, 7.0, 8.0])  # mostly repeated: 10 Hz from the first
    assert ns.tolist() == [7 * NS + k * NS // 10 for k in range(5)] and "10 Hz from 7.000000 s" in note
    assert stamps([1.0, 2.0])[1] == ""
