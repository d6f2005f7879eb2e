"""`slam-ogm evaluate` on hand-built maps and logs whose figures are known, and its one-line errors.

The log: 10 scans from (0.55 + 0.02 t, 1.05) facing +x, three beams at -0.2, 0, 0.2 rad, each
ending on the vertical line x = 3.05 (the middle of grid column 30 of a 4 x 2 m grid at 0.1 m).
The map "wall": column 30 occupied, every ray's cells before it free, so under PCSM each ray
costs exactly e_hit_last = 1: the energy is the number of rays the map was built from.
"""

import json
import math

import numpy as np
import pytest
from PIL import Image

from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.eval.scan_prediction import split_hold_out
from slam_ogm.io.carmen.writer import write_carmen
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph
from slam_ogm.mapping.record import map_record
from slam_ogm.maps.files import save_map
from slam_ogm.model.sensor import SensorModel
from tests.tools.test_cli import run

GRID = GridSpec((0.0, 0.0), 0.1, (20, 40))
ANGLES = np.array([-0.2, 0.0, 0.2])
N_SCANS, K = 10, 5


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("evaluate")
    poses = np.tile([0.55, 1.05, 0.0], (N_SCANS, 1))
    # readings that differ, as a real log's (no no-return cluster); from these x the slanted beams enter
    # column 30 and end in it within one row (y 1.51-1.56 and 0.54-0.59), so their last cell is their first in it
    poses[:, 0] += 0.02 * np.arange(N_SCANS)
    scans = LaserScans(poses=poses, ranges=(3.05 - poses[:, :1]) / np.cos(ANGLES)[None, :], angles=ANGLES,
                       max_range=8.0)
    write_carmen(d / "log.log", scans)
    train, _ = split_hold_out(scans, K)
    observed = build_graph(train, MappingConfig(resolution=0.1), GRID).observed.reshape(GRID.shape)
    for name, column in (("wall", 30), ("early", 29)):
        labels = np.zeros(GRID.shape, np.uint8)
        labels[:, column] = 1
        save_map(d / name, GRID, labels, observed,
                 record=map_record(MappingConfig(model=SensorModel("pcsm")), GRID, hold_out=K))
    save_map(d / "bare", GRID, labels, observed)  # no record: PCSM with a note, no hold-out
    plan = np.full((20, 40), 255, np.uint8)
    plan[:, 30] = 0  # the floor plan: a wall in column 30, 4 x 2 m
    Image.fromarray(plan).save(d / "plan.png")
    return d


def figures(line: str) -> dict:
    return {k: float(v) if v not in ("pcsm", "gsm", "beam") else v for k, v in (kv.split("=") for kv in line.split())}


def test_the_right_map_costs_one_per_ray_and_predicts_the_held_out_scans(files, capsys):
    code, out, err = run(["evaluate", str(files / "wall.yaml"), "--log", str(files / "log.log"),
                          "--truth", str(files / "plan.png"), "--world-size", "4", "2"], capsys)
    assert code == 0, err
    assert len(out.strip().splitlines()) == 1
    f = figures(out)
    assert f["energy"] == 3 * (N_SCANS - N_SCANS // K)  # 8 training scans x 3 rays x e_hit_last 1
    assert f["hold_out"] == K and f["n_beams"] == 3 * (N_SCANS // K)  # the recorded hold-out is used
    assert f["within1"] == f["within2"] == 1.0 and f["median_err"] < 0.05
    assert f["f1_tol0"] == f["f1_tol1"] == f["f1_tol2"] == 1.0


def test_a_wall_one_cell_early_is_forgiven_by_the_tolerance_and_costs_more(files, capsys):
    code, out, err = run(["evaluate", str(files / "early.yaml"), "--log", str(files / "log.log"),
                          "--truth", str(files / "plan.png"), "--world-size", "4", "2"], capsys)
    assert code == 0, err
    f = figures(out)
    assert f["f1_tol0"] == 0.0 and f["f1_tol1"] == f["f1_tol2"] == 1.0
    assert f["energy"] == 3 * 8 * 1000  # every ray's first occupied cell is before its last: "otherwise"
    assert f["within2"] == 1.0 and f["median_err"] == pytest.approx(0.1, abs=0.01)


def test_json_and_no_record(files, capsys):
    code, out, err = run(["evaluate", str(files / "bare.yaml"), "--log", str(files / "log.log"), "--json"], capsys)
    assert code == 0, err
    f = json.loads(out)
    assert "records no sensor model" in err and f["model"] == "pcsm"
    assert "within1" not in f and f["energy"] == 3 * N_SCANS * 1000  # all 10 scans, column 29 in the way
    code, out, err = run(["evaluate", str(files / "bare.yaml"), "--log", str(files / "log.log"), "--hold-out", "2"],
                         capsys)
    assert code == 0 and figures(out)["n_beams"] == 15 and not math.isnan(figures(out)["within1"])


@pytest.mark.parametrize("extra, message", [
    (["--hold-out", "0"], "--hold-out must be >= 2"),
    (["--hold-out", "11"], "holds out no scan"),
    (["--truth", "{plan}", "--world-size", "0.5", "0.5"], "does not overlap the map"),
    (["--world-size", "4", "2"], "give --truth too"),
])
def test_bad_input_is_one_line(files, extra, message, capsys):
    extra = [a.replace("{plan}", str(files / "plan.png")) for a in extra]
    code, out, err = run(["evaluate", str(files / "wall.yaml"), "--log", str(files / "log.log"), *extra], capsys)
    assert code == 2 and message in err
    assert len([line for line in err.splitlines() if "error" in line]) == 1 and "Traceback" not in err


def test_map_hold_out_leaves_scans_out_and_records_it(files, tmp_path, capsys):
    code, out, err = run(["map", str(files / "log.log"), "--resolution", "0.1", "--hold-out", str(K),
                          "--out", str(tmp_path / "m")], capsys)
    assert code == 0, err
    assert "mapping 8, 2 held out" in out
    code, out, err = run(["evaluate", str(tmp_path / "m.yaml"), "--log", str(files / "log.log")], capsys)
    assert code == 0, err
    assert figures(out)["hold_out"] == K
    code, _, err = run(["map", str(files / "log.log"), "--hold-out", "1", "--out", str(tmp_path / "n")], capsys)
    assert code == 2 and "--hold-out" in err


def test_hold_out_blocks_auc_and_probability_values_end_to_end(files, tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    from slam_ogm.maps.files import load_map_npz, load_map_probabilities

    log = str(files / "log.log")
    code, out, err = run(["map", log, "--method", "ism", "--resolution", "0.1", "--hold-out-blocks", "1",
                          "--values", "probability", "--out", str(tmp_path / "m"), "--out-bag",
                          str(tmp_path / "m.mcap")], capsys)
    assert code == 0, err
    assert "blocks of 1 scans (about 1 in 10): mapping 9, 1 held out" in out
    # the map_server files and the bag carry the ISM's probabilities, within 1/100
    data = load_map_npz(tmp_path / "m.npz")
    p = data["probabilities"].reshape(-1)
    seen = data["observed"].reshape(-1)
    _, image_p, image_seen, mode = load_map_probabilities(tmp_path / "m.yaml")
    assert mode == "scale" and np.array_equal(image_seen.reshape(-1), seen)
    assert np.max(np.abs(image_p.reshape(-1) - p)[seen]) < 0.01
    with AnyReader([tmp_path / "m.mcap"]) as reader:
        conn = next(c for c in reader.connections if c.topic == "/map")
        grid_msg = reader.deserialize(next(reader.messages([conn]))[2], conn.msgtype)
    values = np.asarray(grid_msg.data, np.int64)
    assert np.all(values[~seen] == -1) and np.max(np.abs(values[seen] / 100 - p[seen])) <= 0.0051
    # evaluate re-splits the log as the record says and scores the probabilities by AUC
    code, out, err = run(["evaluate", str(tmp_path / "m.yaml"), "--log", log, "--auc", "--json"], capsys)
    assert code == 0, err
    f = json.loads(out)
    assert f["hold_out_blocks"] == 1 and "hold_out" not in f and f["n_beams"] == 3  # scan 9's three beams
    assert f["probability_source"] == "npz" and f["n_auc_occupied"] == 3 and 0.9 <= f["auc"] <= 1.0
    assert f["within1"] == 1.0
    # without the .npz, the scale-mode image's probabilities
    (tmp_path / "m.npz").unlink()
    code, out, err = run(["evaluate", str(tmp_path / "m.yaml"), "--log", log, "--auc", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["probability_source"] == "image" and json.loads(out)["auc"] == pytest.approx(f["auc"])


def test_auc_of_a_map_without_probabilities_uses_its_labels(files, capsys):
    code, out, err = run(["evaluate", str(files / "wall.yaml"), "--log", str(files / "log.log"), "--auc"], capsys)
    assert code == 0, err
    f = dict(kv.split("=") for kv in out.split())
    assert f["probability_source"] == "labels" and float(f["auc"]) == 1.0 and f["hold_out"] == str(K)
    code, out, err = run(["evaluate", str(files / "wall.yaml"), "--log", str(files / "log.log"), "--auc",
                          "--hold-out-blocks", "1"], capsys)
    assert code == 0 and "made with --hold-out 5, scoring --hold-out-blocks 1" in err
    assert "hold_out_blocks=1" in out and "n_beams=3" in out


@pytest.mark.parametrize("argv, message", [
    (["map", "{log}", "--hold-out", "5", "--hold-out-blocks", "1", "--out", "{out}"],
     "--hold-out-blocks and --hold-out are one or the other"),
    (["evaluate", "{wall}", "--log", "{log}", "--hold-out-blocks", "1", "--hold-out", "5"],
     "--hold-out and --hold-out-blocks are one or the other"),
    (["map", "{log}", "--hold-out-blocks", "1000", "--out", "{out}"], "--hold-out-blocks 1000 would leave too little"),
    (["map", "{log}", "--hold-out-blocks", "0", "--out", "{out}"], "--hold-out-blocks must be a whole number"),
    (["map", "{log}", "--values", "scale", "--out", "{out}"], "--values must be one of trinary, probability"),
    (["evaluate", "{bare}", "--log", "{log}", "--auc"], "--auc scores held-out scans"),
])
def test_hold_out_and_auc_mistakes_are_one_line(files, tmp_path, argv, message, capsys):
    names = {"log": files / "log.log", "wall": files / "wall.yaml", "bare": files / "bare.yaml", "out": tmp_path / "x"}
    argv = [a.format(**{k: str(v) for k, v in names.items()}) if "{" in a else a for a in argv]
    code, out, err = run(argv, capsys)
    assert code == 2 and message in err, err
    assert len([line for line in err.splitlines() if "error" in line]) == 1 and "Traceback" not in err
    assert not list(tmp_path.glob("x*"))
