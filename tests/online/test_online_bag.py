"""`run --online --out-bag`: each update's Path is the poses that update mapped, not the final ones."""

from __future__ import annotations

from types import SimpleNamespace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from rosbags.highlevel import AnyReader

from slam_ogm.app.online_run import FrontEnd, FrontEndStep, online_scan_to_map
from slam_ogm.io.ros.writer import scan_stamps_ns
from slam_ogm.mapping.online import online_config
from slam_ogm.maps.bag import write_map_bag
from slam_ogm.sim.simulator import simulate

CLOSURE_AT = 24  # the scan whose key scan closes the loop: the estimate snaps from drifted to true


def drifting_front_end(scans) -> FrontEnd:
    """Every scan a key scan; until CLOSURE_AT the estimate has each scan drifted 1 cm further along x than
    the last, from then on it is the truth (what a loop closure does to an iSAM2 estimate)."""
    truth = scans.poses

    def estimate(t: int) -> gtsam.Values:
        poses = truth[:t + 1].copy()
        if t < CLOSURE_AT:
            poses[:, 0] += 0.01 * np.arange(t + 1)
        values = gtsam.Values()
        for i, p in enumerate(poses):
            values.insert(X(i), gtsam.Pose2(*p))
        return values

    def steps():
        for t in range(scans.n_scans):
            yield FrontEndStep(scan=t, key=X(t), relative=np.zeros(3), is_key=True, key_scans=t + 1,
                               closures=int(t >= CLOSURE_AT), key_scan=SimpleNamespace(estimate=estimate(t)))

    return FrontEnd(steps=steps(), final_poses=lambda: truth.copy(),
                    report=lambda poses: {"ate_rmse_online_m": 0.0, "key_scans": scans.n_scans,
                                          "loop_closures": 1, "loop_closures_rejected": 0})


def read_paths(bag):
    paths = []
    with AnyReader([bag]) as reader:
        for c, ns, raw in reader.messages():
            if c.topic == "/trajectory":
                m = reader.deserialize(raw, c.msgtype)
                poses = np.array([(p.pose.position.x, p.pose.position.y,
                                   2 * np.arctan2(p.pose.orientation.z, p.pose.orientation.w)) for p in m.poses])
                stamps = [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in m.poses]
                paths.append((ns, poses, stamps))
    return paths


def test_each_updates_path_is_the_poses_it_mapped(tmp_path):
    scans = simulate("cave", seconds=3.5, seed=0, progress=False)
    assert scans.n_scans > CLOSURE_AT + 8
    updates, mapped = [], []

    # every 3rd scan held out: a Path holds the mapped scans, stamped as the log's scans they are
    def seen(row, mapper, _held):  # what each update mapped: its scans at the poses it traced them at
        keys, traced = mapper.traced_poses()
        mapped.append((row["scans"], traced))

    run = online_scan_to_map(scans, out=tmp_path / "run", config=online_config(method="ism", resolution=0.2,
                                                                               calibrate=False, max_seconds=1.0),
                             update_every=8, progress=False, front_end=drifting_front_end(scans), hold_out=3,
                             on_update=seen, map_updates=updates)
    bag = tmp_path / "online.mcap"
    write_map_bag(bag, updates, trajectory=run.poses, scans=scans)
    paths = read_paths(bag)
    assert len(paths) == len(run.updates) == len(mapped) >= 4
    in_map = np.flatnonzero(~run.held_out.is_held)
    stamps = scan_stamps_ns(scans)[0]
    final = paths[-1][1]
    assert np.allclose(final, run.poses[in_map], atol=1e-9)  # the last update mapped the final poses
    before = 0
    for (ns, path, pose_stamps), (n, traced) in zip(paths, mapped):
        assert path.shape == (n, 3) and pose_stamps == stamps[in_map[:n]].tolist()
        assert ns == stamps[in_map[n - 1]]  # the map at its last scan's stamp
        # the estimate that update followed; its rays were traced within the mapper's tolerance of it
        assert np.abs(path - traced).max() <= 0.2 / 4 + 1e-9
        if in_map[n - 1] < CLOSURE_AT:
            drift = 0.01 * in_map[:n]
            assert np.allclose(path[:, 0], scans.poses[in_map[:n], 0] + drift, atol=1e-9)
            assert np.abs(path - final[:n]).max() > 0.05  # not the final poses
            before += 1
    assert before >= 2
