"""`slam-ogm run --online`: the files it promises, and an interrupted run leaves only complete ones."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from slam_ogm.app.cli import main
from slam_ogm.app.online_run import online_scan_to_map
from slam_ogm.io.trajectory import read_trajectory
from slam_ogm.mapping.online import online_config
from slam_ogm.maps.files import load_map_npz
from slam_ogm.sim.simulator import simulate

MAP_FILES = ("npz", "pgm", "png", "yaml")


@pytest.fixture(scope="module")
def cave():
    return simulate("cave", seconds=15, seed=2, progress=False)


def assert_only_complete_files(out):
    leftovers = [p.name for p in out.rglob("*") if p.suffix == ".tmp"]  # lock files (.NAME.lock) stay
    assert not leftovers
    prefixes = {p.with_suffix("") for p in out.glob("*") if p.suffix[1:] in MAP_FILES}
    for prefix in prefixes:
        assert all(prefix.with_suffix("." + s).exists() for s in MAP_FILES), prefix
        load_map_npz(prefix.with_suffix(".npz"))
    for png in out.rglob("*.png"):
        with Image.open(png) as im:
            im.verify()
    json.loads((out / "online.json").read_text())


def test_run_online_writes_updates_snapshots_gif_trajectory_and_maps(cave, tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "--world", "cave", "--sim-seconds", "15", "--seed", "2", "--online", "--update-every", "4",
                 "--method", "srmp", "--resolution", "0.1", "--budget", "2", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    updates = json.loads((out / "online.json").read_text())["updates"]
    assert len(updates) >= 3
    for row in updates:
        assert {"scans", "cpu_seconds", "rays_retraced", "energy", "closures"} <= set(row)
    assert [u["scans"] for u in updates] == sorted(u["scans"] for u in updates)
    assert updates[-1]["final"] and updates[-1]["scans"] == cave.n_scans  # every scan is mapped
    snapshots = sorted((out / "online").glob("update_*.png"))
    assert len(snapshots) == len(updates)
    with Image.open(out / "online.gif") as gif:
        assert 2 <= gif.n_frames <= len(updates)  # Pillow merges identical consecutive frames
    poses, _ = read_trajectory(out / "trajectory_estimated.txt", n_scans=updates[-1]["scans"])
    final = load_map_npz(out / "srmp_estimated.npz")
    assert np.allclose(final["extra"]["poses"], poses, atol=1e-3)  # the map is traced from the trajectory
    assert (out / "ism_estimated.npz").exists()
    report = json.loads((out / "report.json").read_text())
    assert report["poses"]["ate_rmse_online_m"] < 0.1
    assert_only_complete_files(out)


def test_interrupted_online_run_leaves_the_last_complete_update(cave, tmp_path):
    out = tmp_path / "interrupted"
    seen = []

    def stop_after_two(row, mapper, _held_out):
        seen.append(row)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        online_scan_to_map(cave, out=out, config=online_config(method="bp-sum", resolution=0.1, max_seconds=1.0),
                           update_every=3, progress=False, on_update=stop_after_two)
    assert [u["scans"] for u in json.loads((out / "online.json").read_text())["updates"]] == [u["scans"] for u in seen]
    assert sorted(p.name for p in (out / "online").iterdir()) == ["update_0001.png", "update_0002.png"]
    assert load_map_npz(out / "bp-sum_estimated.npz")["extra"]["poses"].shape == (seen[-1]["scans"], 3)
    assert not (out / "online.gif").exists() and not (out / "trajectory_estimated.txt").exists()
    assert_only_complete_files(out)


def test_held_out_scans_stay_out_of_the_map_and_score_it(cave, tmp_path):
    seen = []

    def stop_after_two(row, mapper, held_out):
        seen.append((row, mapper.n_scans, held_out.scans()))
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        online_scan_to_map(cave, out=tmp_path / "held", config=online_config(method="bp-sum", resolution=0.1,
                                                                              max_seconds=1.0),
                           update_every=3, hold_out=3, progress=False, on_update=stop_after_two)
    row, n_mapped, held = seen[-1]
    n_seen = n_mapped + held.n_scans  # every scan the front end has seen is in the map or held out
    assert row["scans"] == n_mapped and held.n_scans == n_seen // 3  # scans 2, 5, 8, ... of the log
    expected = cave.subset(np.arange(2, n_seen, 3))
    assert np.array_equal(held.valid, expected.valid) and np.array_equal(held.ranges[held.valid],
                                                                         expected.ranges[expected.valid])
    assert row["held_out"]["n_beams"] == int(expected.hit.sum())
    assert 0.5 < row["held_out"]["within2"] <= 1.0  # the map of the other scans predicts them


def test_hold_out_without_online_is_a_one_line_error(tmp_path, capsys):
    assert main(["run", "--world", "cave", "--sim-seconds", "5", "--hold-out", "3", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--hold-out applies to 'run --online'" in err and "Traceback" not in err
