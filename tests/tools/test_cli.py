"""The command line as a user meets it: help, a simulate -> map round trip, and one-line errors."""

import subprocess
import sys

import numpy as np
import pytest

from slam_ogm.app.cli import main
from slam_ogm.model.sensor import SensorModel


def run(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own exits
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("command", [[], ["simulate"], ["map"], ["run"], ["evaluate"], ["experiment"], ["demo"],
                                     ["bench"]])
def test_help(command, capsys):
    code, out, _ = run(command + ["--help"], capsys)
    assert code == 0
    assert "usage: slam-ogm" in out


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "cave.log"
    assert main(["simulate", "--world", "cave", "--seconds", "20", "--seed", "3", "--out", str(path)]) == 0
    return path


def test_simulate_then_map_with_ism(sim_log, tmp_path, capsys):
    prefix = tmp_path / "maps" / "cave_ism"
    code, out, err = run(["map", str(sim_log), "--method", "ism", "--resolution", "0.1", "--out", str(prefix),
                          "--truth", "cave"], capsys)
    assert code == 0, err
    for ext in ("pgm", "yaml", "png", "npz"):
        assert (prefix.parent / f"cave_ism.{ext}").exists()
    assert "occupied F1" in out
    f1 = float(out.split("occupied F1")[1].split()[0])
    assert f1 > 0.8
    data = np.load(f"{prefix}.npz")
    assert data["labels"].shape == data["observed"].shape


def test_grid_option_reuses_another_maps_grid(sim_log, tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert run(["map", str(sim_log), "--resolution", "0.1", "--out", str(a)], capsys)[0] == 0
    assert run(["map", str(sim_log), "--resolution", "0.1", "--margin", "3", "--grid", f"{a}.yaml",
                "--out", str(b)], capsys)[0] == 0
    assert np.load(f"{a}.npz")["labels"].shape == np.load(f"{b}.npz")["labels"].shape


@pytest.mark.parametrize("argv, message", [
    (["map", "MISSING.log", "--out", "X"], "MISSING.log"),
    (["map", "{log}", "--resolution", "0.0002", "--out", "{out}"], "exceeds the limit"),
    (["map", "{log}", "--resolution", "0.00001", "--out", "{out}"], "--resolution must be 0.0001 to 100 m"),
    (["map", "{log}", "--resolution", "-1", "--out", "{out}"], "must be positive"),
    (["map", "{log}", "--poses", "no_such_trajectory.txt", "--out", "{out}"], "no_such_trajectory.txt"),
    (["simulate", "--world", "no_such_world.png", "--out", "{out}.log"], "no_such_world.png"),
    (["map", "{log}", "--method", "bp-sum", "--gap", "0.01", "--out", "{out}"], "--gap does not apply to method"),
    (["map", "{log}", "--method", "srmp", "--damping", "0.3", "--out", "{out}"], "--damping does not apply"),
    (["map", "{log}", "--method", "dd", "--icm-passes", "1", "--out", "{out}"], "it is an option of srmp"),
    (["map", "{log}", "--method", "bp-max", "--damping", "1.5", "--out", "{out}"], "damping must be in [0, 1)"),
    (["map", "{log}", "--method", "ism", "--p-min", "0.6", "--out", "{out}"], "p_min < p_prior < p_max"),
])
def test_user_errors_are_one_line_exit_2_and_leave_nothing(argv, message, sim_log, tmp_path, capsys):
    out_prefix = tmp_path / "out"
    argv = [a.format(log=sim_log, out=out_prefix) for a in argv]
    code, _, err = run(argv, capsys)
    assert code == 2
    assert message in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not list(tmp_path.glob("out*"))


def test_garbage_log_is_a_clean_error(tmp_path):
    bad = tmp_path / "bad.log"
    bad.write_bytes(b"\x00\x01\x02 not a log\n")
    proc = subprocess.run([sys.executable, "-m", "slam_ogm", "map", str(bad), "--out", str(tmp_path / "m")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_step_option_reaches_dd_and_is_refused_elsewhere(sim_log, tmp_path, capsys):
    energies = {}
    for step in ("1", "500"):
        prefix = tmp_path / f"dd{step}"
        code, _, err = run(["map", str(sim_log), "--method", "dd", "--resolution", "0.1", "--iters", "15",
                            "--step", step, "--out", str(prefix)], capsys)
        assert code == 0, err
        energies[step] = np.load(f"{prefix}.npz")["trace"][:, 4]
    assert not np.array_equal(energies["1"], energies["500"])  # the bound trace depends on the step
    code, _, err = run(["map", str(sim_log), "--method", "bp-max", "--step", "5", "--out", str(tmp_path / "x")],
                       capsys)
    assert code == 2 and "does not apply to method bp-max" in err


@pytest.mark.parametrize("argv, message", [
    (["simulate", "--seed", "-1", "--out", "x.log"], "--seed must be 0 to 4294967295, got -1"),
    (["demo", "--out", "/dev/null/demo"], "cannot create the output folder"),
    (["experiment", "--out", "/dev/null/results", "--quick"], "cannot create the output folder"),
    (["experiment", "--model", "pcsm", "--hit-shape", "chord", "--out", "x"], "--hit-shape is a beam model option"),
])
def test_more_user_errors(argv, message, capsys):
    code, _, err = run(argv, capsys)
    assert code == 2
    assert message in err and "Traceback" not in err


def test_hit_shape_is_checked_against_the_model(sim_log, tmp_path, capsys):
    import json

    code, _, err = run(["map", str(sim_log), "--model", "pcsm", "--hit-shape", "chord", "--out", str(tmp_path / "x")],
                       capsys)
    assert code == 2 and "--hit-shape is a beam model option" in err
    params = tmp_path / "normal.json"
    params.write_text(json.dumps({"w_hit": 0.8, "w_short": 0.05, "w_max": 0.1, "w_rand": 0.05, "sigma0": 0.01,
                                  "sigma1": 0.01, "lambda_short": 1.0, "hit_shape": "normal"}))
    code, _, err = run(["map", str(sim_log), "--model-params", str(params), "--hit-shape", "chord",
                        "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "calibrated for the normal shape" in err
    params.write_text(json.dumps({**json.loads(params.read_text()), "hit_shape": "round"}))
    code, _, err = run(["map", str(sim_log), "--model-params", str(params), "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "unknown hit shape 'round'" in err
    assert not list(tmp_path.glob("x.*"))


def test_grid_that_misses_the_scans_is_an_error(sim_log, tmp_path, capsys):
    from slam_ogm.core.grid import GridSpec
    from slam_ogm.maps.files import save_map

    far = GridSpec(origin=(500.0, 500.0), resolution=0.1, shape=(10, 10))
    save_map(tmp_path / "far", far, np.zeros(100, np.uint8), np.ones(100, bool))
    code, _, err = run(["map", str(sim_log), "--grid", str(tmp_path / "far.yaml"), "--out", str(tmp_path / "m")],
                       capsys)
    assert code == 2 and "crosses the grid" in err
    assert not list(tmp_path.glob("m.*"))


@pytest.mark.slow
def test_run_end_to_end_on_a_short_simulation(tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, err = run(["run", "--world", "cave", "--sim-seconds", "15", "--method", "dd", "--resolution", "0.1",
                             "--budget", "1", "--out", str(out)], capsys)
    assert code == 0, err
    for name in ("trajectory_estimated.txt", "maps.png", "trajectory.png", "report.md", "report.json",
                 "dd_estimated.pgm", "ism_reference.yaml"):
        assert (out / name).exists(), name
    import json

    report = json.loads((out / "report.json").read_text())  # strict JSON: NaN bounds become null
    assert report["poses"]["ate_rmse_estimate_m"] < 0.05
    assert report["poses"]["ate_rmse_estimate_m"] < report["poses"]["ate_rmse_odometry_m"]
    assert report["maps"]["ism_reference"]["bound"] is None
    assert report["maps"]["dd_estimated"]["f1"] > 0.5
    config = json.loads((out / "config.json").read_text())
    assert config["settings"]["odometry"] == "auto" and config["mapping"]["dd"]["options"]["alpha"] == 50.0
    from slam_ogm.mapping.record import load_map_record

    record = load_map_record(out / "dd_estimated.yaml")
    assert record.config.method == "dd" and record.config.max_seconds == 1.0
    # the beam model, fitted to the scans at their estimated poses, as 'map' fits it to its log
    assert "calibrated on the scans at their estimated poses" in stdout
    choice = record.config.calibration["choice"]  # the model chosen among the candidates, and its scores kept
    assert record.config.model != SensorModel(kind="beam") and choice["winner"] in [c["name"] for c in choice["candidates"]]
    assert load_map_record(out / "dd_reference.yaml").config.model == record.config.model


@pytest.mark.slow
def test_run_with_another_model_maps_with_it_as_given(tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, err = run(["run", "--world", "cave", "--sim-seconds", "8", "--model", "pcsm", "--resolution", "0.1",
                             "--budget", "0.5", "--out", str(out)], capsys)
    assert code == 0, err
    assert "calibrated" not in stdout
    from slam_ogm.mapping.record import load_map_record
    from slam_ogm.solvers import DEFAULT_METHOD

    record = load_map_record(out / f"{DEFAULT_METHOD}_estimated.yaml")  # the default method, as for 'map'
    assert record.config.model == SensorModel()


@pytest.mark.slow
def test_demo_writes_maps_figure_and_table(tmp_path, capsys):
    out = tmp_path / "demo"
    code, stdout, err = run(["demo", "--out", str(out), "--sim-seconds", "10", "--budget", "0.5",
                             "--resolution", "0.1"], capsys)
    assert code == 0, err
    import json

    rows = json.loads((out / "metrics.json").read_text())
    assert set(rows) == {"ism", "mh", "mh-heat", "bp-sum", "bp-max", "dd", "srmp"}
    assert all((out / f"{m}.pgm").exists() for m in rows)
    assert (out / "maps.png").exists() and "| method |" in (out / "metrics.md").read_text()


def test_calibrate_writes_parameters_that_map_reads(tmp_path, capsys, sim_log):
    params = tmp_path / "beam.json"
    code, stdout, err = run(["calibrate", str(sim_log), "--resolution", "0.1", "--out", str(params)], capsys)
    assert code == 0, err
    import json

    doc = json.loads(params.read_text())
    assert doc["model"] == "beam" and doc["sigma0"] >= 0 and len(doc["rounds"]) == 2
    code, stdout, err = run(["map", str(sim_log), "--model-params", str(params), "--resolution", "0.1", "--iters", "3",
                             "--out", str(tmp_path / "m")], capsys)
    assert code == 0, err
    assert any(line.startswith("bp-max: energy") for line in stdout.splitlines())  # the default method, no calibration on the fly with a file
    assert "calibrated" not in stdout
    code, stdout, err = run(["map", str(sim_log), "--resolution", "0.1", "--iters", "3", "--out", str(tmp_path / "n")],
                            capsys)
    assert code == 0 and "calibrated on this log" in stdout


def test_bad_model_params_are_one_line_errors(tmp_path, capsys, sim_log):
    bad = tmp_path / "bad.json"
    bad.write_text('{"w_hit": 0.9, "w_short": 0.1, "w_max": 0.1, "w_rand": 0.1, "sigma0": -1, "sigma1": 0, '
                   '"lambda_short": 1}')
    code, _, err = run(["map", str(sim_log), "--model-params", str(bad), "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "sigma0 must be a number >= 0" in err and err.count("\n") == 1
    bad.write_text('{"w_hit": 0.9}')
    code, _, err = run(["map", str(sim_log), "--model-params", str(bad), "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "lack w_short" in err and err.count("\n") == 1
    code, _, err = run(["map", str(sim_log), "--model", "pcsm", "--model-params", str(bad), "--out",
                        str(tmp_path / "x")], capsys)
    assert code == 2 and "does not apply to --model pcsm" in err
    assert not list(tmp_path.glob("x.*"))


def test_simulate_with_the_papers_laser_and_pose_noise(tmp_path, capsys):
    log = tmp_path / "p.log"
    code, stdout, err = run(["simulate", "--world", "cave", "--seconds", "2", "--noise", "0.05", "--noise-model",
                             "multiplicative", "--beams", "361", "--pose-noise", "0.02", "0.5", "--out", str(log)],
                            capsys)
    assert code == 0, err
    from slam_ogm.io.carmen.reader import read_carmen

    scans = read_carmen(log).scans
    assert scans.ranges.shape[1] == 361
    code, _, err = run(["simulate", "--noise", "1.5", "--noise-model", "multiplicative", "--out", str(log)], capsys)
    assert code == 2 and "fraction" in err


def test_method_choices_and_flags_come_from_the_registry(capsys):
    from slam_ogm.solvers import METHODS

    _, out, _ = run(["map", "--help"], capsys)
    assert "{" + ",".join(METHODS) + "}" in out
    for method in METHODS.values():
        for f in method.free_fields():
            flag = "--" + (f.metadata["flag"] or f.name.replace("_", "-"))
            assert f.name == "seed" or flag in out, flag


def test_the_command_lines_default_is_mapping_configs(capsys):
    """`slam-ogm map LOG` maps with MappingConfig(): the default method, the beam model calibrated on the log."""
    from slam_ogm.app.cli import build_parser
    from slam_ogm.app.configure import mapping_config
    from slam_ogm.app.options import RUN_DEFAULTS
    from slam_ogm.mapping.config import MappingConfig
    from slam_ogm.mapping.online import online_config
    from slam_ogm.solvers import DEFAULT_METHOD

    parser = build_parser()
    default = MappingConfig()
    assert mapping_config(parser.parse_args(["map", "x.log", "--out", "m"])) == default
    assert (default.method, default.model, default.calibrates()) == (DEFAULT_METHOD, SensorModel(kind="beam"), True)
    assert mapping_config(parser.parse_args(["run"]), RUN_DEFAULTS) == online_config()
    config = mapping_config(parser.parse_args(["run", "--budget", "5", "--margin", "2", "--min-chord", "0.2",
                                               "--max-cells", "1000", "--usable-range", "6", "--damping", "0.3"]),
                            RUN_DEFAULTS)
    assert (config.max_seconds, config.margin, config.min_chord, config.max_cells, config.usable_range,
            config.options) == (5.0, 2.0, 0.2, 1000, 6.0, {"damping": 0.3})


def test_run_takes_every_mapping_option_of_map(capsys):
    import argparse

    from slam_ogm.app.options import add_mapping_args

    mapping = argparse.ArgumentParser(add_help=False)
    add_mapping_args(mapping)
    wanted = {flag for action in mapping._actions for flag in action.option_strings}
    assert {"--config", "--method", "--model", "--model-params", "--hit-shape", "--sigma", "--resolution", "--min-chord",
            "--usable-range", "--max-cells", "--margin", "--seed", "--iters", "--seconds", "--gap", "--converge",
            "--window", "--damping", "--omega", "--step"} <= wanted
    for command in ("map", "run"):
        _, out, _ = run([command, "--help"], capsys)
        assert all(flag in out for flag in wanted), (command, sorted(f for f in wanted if f not in out))


def test_a_maps_record_given_as_config_makes_it_again_bit_for_bit(sim_log, tmp_path, capsys):
    """The default map (the beam model calibrated on the log first), then one from its record alone: the
    recorded model is used as it ran, not fitted again, and the labels and the energy are the first map's
    to the bit. Options given beside --config override it."""
    from slam_ogm.mapping.record import load_map_record

    first, again, changed = tmp_path / "first", tmp_path / "again", tmp_path / "changed"
    code, out, err = run(["map", str(sim_log), "--resolution", "0.1", "--iters", "3", "--margin", "2",
                          "--out", str(first)], capsys)
    assert code == 0 and "calibrated on this log" in out, err
    code, out, err = run(["map", str(sim_log), "--config", f"{first}.yaml", "--out", str(again)], capsys)
    assert code == 0 and "calibrated" not in out, err
    a, b = np.load(f"{first}.npz"), np.load(f"{again}.npz")
    assert np.array_equal(a["labels"], b["labels"]) and a["labels"].any()
    assert float(a["energy"]) == float(b["energy"])
    recorded = load_map_record(first).config
    assert load_map_record(again).config == recorded and recorded.calibration["choice"] and not recorded.calibrate
    code, _, err = run(["map", str(sim_log), "--config", f"{first}.npz", "--iters", "1", "--damping", "0.3",
                        "--out", str(changed)], capsys)
    assert code == 0, err
    config = load_map_record(changed).config
    assert (config.max_iters, config.options["damping"], config.margin, config.model) == (1, 0.3, 2.0, recorded.model)


def test_a_json_config_and_the_mistakes_in_one(sim_log, tmp_path, capsys):
    import json

    from slam_ogm.mapping.record import load_map_record

    path = tmp_path / "config.json"
    path.write_text(json.dumps({"method": "ism", "resolution": 0.2, "model": "pcsm", "margin": 0}))
    code, _, err = run(["map", str(sim_log), "--config", str(path), "--resolution", "0.25", "--out",
                        str(tmp_path / "m")], capsys)
    assert code == 0, err
    config = load_map_record(tmp_path / "m.yaml").config
    assert (config.method, config.resolution, config.model, config.margin) == ("ism", 0.25, SensorModel("pcsm"), 0.0)
    for doc, message in (({"resolution": 0}, "config.json: resolution must be positive, got 0"),
                         ({"colour": "red"}, "mapping config: unknown field 'colour'"),
                         ({"method": "fastest"}, "unknown method 'fastest'"),
                         ({"model": {"kind": "beam", "w_hit": -1}}, "beam model w_hit must be a number >= 0"),
                         ({"options": {"damping": 2}}, "damping"),
                         ([1, 2], "a mapping config is a JSON object")):
        path.write_text(json.dumps(doc))
        code, _, err = run(["map", str(sim_log), "--config", str(path), "--out", str(tmp_path / "x")], capsys)
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, (doc, err)
    (tmp_path / "plain.yaml").write_text("method: ism\n")
    code, _, err = run(["map", str(sim_log), "--config", str(tmp_path / "plain.yaml"), "--out", str(tmp_path / "x")],
                       capsys)
    assert code == 2 and "no map record" in err
    assert not list(tmp_path.glob("x.*"))


def test_the_default_map_starts_from_the_model_choices_map(sim_log, tmp_path, capsys, monkeypatch):
    """A log larger than a sample start's sample: BP-max starts from the winning candidate's map of the calibration
    sample (mapping.selection) instead of mapping a sample of its own; the record says so."""
    import json

    from slam_ogm.solvers import bp

    monkeypatch.setattr(bp, "START_RAYS", 2000)
    prefix = tmp_path / "default"
    code, _, err = run(["map", str(sim_log), "--resolution", "0.1", "--seconds", "30", "--out", str(prefix)], capsys)
    assert code == 0, err
    info = json.loads(str(np.load(f"{prefix}.npz")["result_json"]))["info"]
    assert info["start"]["from"] == "sample" and "the model choice" in info["start"]["made_by"]
    assert info["start"]["rays"] > 2000  # the choice's fitting scans, every scan but every HOLD_OUT-th
