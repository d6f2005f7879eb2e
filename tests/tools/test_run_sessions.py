"""`slam-ogm run A B --initial X,Y,DEG`: two logs of one place into one map; a bad --initial is one line, exit 2."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from slam_ogm.core.se2 import se2_inverse
from slam_ogm.io.carmen.writer import write_carmen
from slam_ogm.poses.sessions import in_frame
from slam_ogm.sim.simulator import simulate
from tests.tools.test_cli import run

MOVE = np.array([0.8, -0.5, math.radians(12.0)])


@pytest.fixture(scope="module")
def two_logs(tmp_path_factory):
    """A 20 s cave run cut in two, the second half's frame moved by MOVE, as two CARMEN logs."""
    folder = tmp_path_factory.mktemp("sessions")
    sim = simulate("cave", seconds=20.0, seed=0, progress=False)
    h = sim.n_scans // 2
    write_carmen(folder / "first.log", sim.subset(np.arange(h)))
    write_carmen(folder / "second.log", in_frame(sim.subset(np.arange(h, sim.n_scans)), MOVE))
    write_carmen(folder / "office.log", simulate("office", seconds=10.0, seed=1, progress=False))
    return folder / "first.log", folder / "second.log", sim


def test_two_logs_make_one_map_and_a_log_of_elsewhere_is_named_and_left_out(two_logs, tmp_path, capsys):
    first, second, sim = two_logs
    x, y, th = se2_inverse(MOVE) + np.array([0.2, -0.2, math.radians(4.0)])  # the guess, 0.28 m and 4 deg off
    out = tmp_path / "joint"
    code, stdout, err = run(["run", str(first), str(first.parent / "office.log"), str(second), "--initial", "0,0,0",
                             f"--initial={x},{y},{math.degrees(th)}", "--method", "ism", "--resolution", "0.2",
                             "--out", str(out)], capsys)
    assert code == 0, err
    assert "second: placed at" in stdout
    assert [line for line in stdout.splitlines() if line.startswith("office: not placed: ")]
    assert sorted(p.name for p in out.glob("*.yaml")) == ["ism_estimated.yaml"]  # one map, of both logs
    report = json.loads((out / "report.json").read_text())
    assert [s["placed"] for s in report["sessions"]] == [True, False, True]
    assert report["poses"]["scans_mapped"] == sim.n_scans
    poses = np.loadtxt(out / "trajectory_estimated.txt", ndmin=2)
    assert len(poses) == sim.n_scans
    # both halves on the first one's frame, which is the simulation's
    assert np.median(np.hypot(*(poses[-10:, 1:3] - sim.truth[-10:, :2]).T)) < 0.05  # TUM rows: t x y z q


@pytest.mark.parametrize("initial, why", [("1,2", "X,Y,DEG"), ("1,2,x", "three numbers"),
                                          ("1,2,400", "between -360 and 360 deg"), ("nan,0,0", "must be a number")])
def test_a_bad_initial_is_one_line_and_exit_2(two_logs, tmp_path, capsys, initial, why):
    first, second, _ = two_logs
    out = tmp_path / "joint"
    code, stdout, err = run(["run", str(first), str(second), f"--initial={initial}", "--out", str(out)], capsys)
    assert code == 2 and why in err and "--initial" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("extra, why", [(["--initial", "0,0,0", "--initial", "0,0,0"], "once for each log after"),
                                        (["--online"], "--online runs one log"),
                                        (["--resume", "somewhere"], "--resume runs one log")])
def test_what_several_logs_refuse(two_logs, tmp_path, capsys, extra, why):
    first, second, _ = two_logs
    out = tmp_path / "joint"
    code, _, err = run(["run", str(first), str(second), "--out", str(out)] + extra, capsys)
    assert code == 2 and why in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_initial_with_one_log_is_refused(two_logs, tmp_path, capsys):
    first, _, _ = two_logs
    code, _, err = run(["run", str(first), "--initial", "0,0,0", "--out", str(tmp_path / "one")], capsys)
    assert code == 2 and "give two logs or more" in err
