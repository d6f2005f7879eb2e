"""Every map records what made it: the energy is recomputed from its files and its log alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slam_ogm import __version__
from slam_ogm.app.cli import main
from slam_ogm.core.errors import UserError
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph
from slam_ogm.mapping.record import load_map_record, map_record, mapping_config_from_map
from slam_ogm.maps.files import load_map, load_map_npz, read_map_yaml, save_map
from slam_ogm.model.sensor import SensorModel
from slam_ogm.model.tables import energy

# Every field of the model and the config, each away from its default, as the record must give it back.
MODEL_FIELDS = dict(kind="beam", e_hit_last=2.0, e_hit_free=800.0, e_other=990.0, e_miss_free=3.0, sigma=0.07,
                    gsm_free_energy=40.0, w_hit=0.7, w_short=0.1, w_max=0.15, w_rand=0.05, sigma0=0.02, sigma1=0.03,
                    lambda_short=1.5, z_max=30.0, hit_scale=0.75, spread0=0.04, spread1=0.005, cell_sigma=0.3,
                    hit_shape="chord")
CONFIG_FIELDS = dict(resolution=0.2, margin=0.5, usable_range=7.5, max_cells=1_234_567, min_chord=0.25, method="srmp",
                     calibrate=False, max_iters=17, max_seconds=12.5, seed=3, gap_tol=1e-3, converge_tol=1e-4,
                     converge_window=5, fill_shadows=False, choose_model=False,
                     calibration={"choice": {"winner": "chord", "candidates": [{"name": "chord", "within1": 0.7}]}})
INPUTS = dict(log="/data/a.log", poses="log", laser_offset=0.25, hold_out=10)


def every_field_record(tmp_path):
    """A map saved with a record of MODEL_FIELDS, CONFIG_FIELDS, INPUTS on a grid that is no square."""
    from slam_ogm.core.grid import GridSpec

    config = MappingConfig(**CONFIG_FIELDS, model=SensorModel(**MODEL_FIELDS), options={"omega": 0.5})
    grid = GridSpec(origin=(1.5, -2.25), resolution=0.1, shape=(3, 4))
    record = map_record(config, grid, log=Path(INPUTS["log"]), poses="log", max_range=None, laser_offset=0.25,
                        hold_out=10)
    save_map(tmp_path / "m", grid, np.zeros(12, np.uint8), np.ones(12, bool), record=record)
    return record


def test_every_field_is_read_back_as_written(tmp_path):
    import dataclasses

    record = every_field_record(tmp_path)
    # the lists above are the whole model and config: a new field has to be added there
    assert set(MODEL_FIELDS) == {f.name for f in dataclasses.fields(SensorModel)}
    assert set(CONFIG_FIELDS) | {"model", "options"} == {f.name for f in dataclasses.fields(MappingConfig)}
    assert record["format"] == 1 and record["version"] == __version__
    for where in ("m.npz", "m.yaml"):
        got = load_map_record(tmp_path / where)
        for name, value in MODEL_FIELDS.items():
            assert getattr(got.model, name) == value, (where, name)
        for name, value in CONFIG_FIELDS.items():
            assert getattr(got.config, name) == value, (where, name)
        assert got.config.options["omega"] == 0.5
        assert got.grid.origin == (1.5, -2.25) and got.grid.shape == (3, 4) and got.grid.resolution == 0.1
        assert got.version == __version__ and got.inputs == INPUTS and got.complete
        if where == "m.npz":
            (tmp_path / "m.npz").unlink()  # then the YAML's comment line alone


def test_a_record_of_a_newer_format_is_refused(tmp_path):
    record = every_field_record(tmp_path)
    yaml = tmp_path / "new.yaml"
    yaml.write_text("# slam_ogm record: " + json.dumps({**record, "format": 2}) + "\nimage: new.pgm\n")
    with pytest.raises(UserError, match="format 2 is newer"):
        load_map_record(yaml)
    yaml.write_text("# slam_ogm record: " + json.dumps(record) + "\nimage: new.pgm\n")
    assert load_map_record(yaml).config.seed == 3


def test_an_older_map_keeps_its_hold_out(tmp_path):
    from slam_ogm.core.grid import GridSpec

    grid = GridSpec(origin=(0.0, 0.0), resolution=0.1, shape=(2, 2))
    save_map(tmp_path / "old", grid, np.zeros(4, np.uint8), np.ones(4, bool), extra={"hold_out": 10})
    old = load_map_record(tmp_path / "old.yaml")
    assert old.inputs == {"hold_out": 10} and not old.complete and old.grid == grid


def test_the_yaml_carries_the_record_in_comments_that_map_server_ignores(tmp_path):
    from slam_ogm.core.grid import GridSpec

    grid = GridSpec(origin=(1.0, -2.0), resolution=0.1, shape=(3, 4))
    config = MappingConfig(method="srmp", model=SensorModel("gsm", sigma=0.3), options={"omega": 0.5}, seed=3,
                           usable_range=7.5, max_seconds=float("inf"))
    save_map(tmp_path / "m", grid, np.zeros(12, np.uint8), np.ones(12, bool), record=map_record(config, grid))
    text = (tmp_path / "m.yaml").read_text()
    assert "# slam_ogm made by:" in text and "method srmp" in text and "sigma=0.3" in text
    assert read_map_yaml(tmp_path / "m.yaml").resolution == 0.1
    (tmp_path / "m.npz").unlink()
    from_yaml = load_map_record(tmp_path / "m.yaml")  # the YAML alone is enough
    assert from_yaml.config.to_dict() == config.to_dict() and from_yaml.grid == grid
    assert from_yaml.config.max_seconds == float("inf")  # null in JSON


def test_older_maps_and_damaged_records(tmp_path):
    from slam_ogm.core.grid import GridSpec

    grid = GridSpec(origin=(0.0, 0.0), resolution=0.1, shape=(2, 2))
    save_map(tmp_path / "old", grid, np.zeros(4, np.uint8), np.ones(4, bool),
             extra={"model": {"kind": "gsm", "sigma": 0.4}, "usable_range": 3.0})
    old = load_map_record(tmp_path / "old.yaml")
    assert not old.complete and old.model == SensorModel("gsm", sigma=0.4) and old.config.usable_range == 3.0
    save_map(tmp_path / "bare", grid, np.zeros(4, np.uint8), np.ones(4, bool))
    assert "records no sensor model" in load_map_record(tmp_path / "bare.yaml").notes[0]
    yaml = tmp_path / "bad.yaml"
    yaml.write_text("# slam_ogm record: {not json\nimage: bad.pgm\n")
    with pytest.raises(UserError, match="damaged map record"):
        load_map_record(yaml)
    record = map_record(MappingConfig(), grid)
    record["config"]["model"]["colour"] = "blue"
    yaml.write_text("# slam_ogm record: " + json.dumps(record) + "\n")
    with pytest.raises(UserError, match="unknown fields colour"):
        load_map_record(yaml)
    with pytest.raises(UserError, match="no map there"):
        load_map_record(tmp_path / "nothing")


def test_a_beam_map_recorded_before_hit_scale_keeps_the_full_width_it_was_made_with(tmp_path):
    from slam_ogm.core.grid import GridSpec

    grid = GridSpec(origin=(0.0, 0.0), resolution=0.1, shape=(2, 2))
    record = map_record(MappingConfig(model=SensorModel("beam")), grid)
    del record["config"]["model"]["hit_scale"]  # as a map written before the field existed
    yaml = tmp_path / "old_beam.yaml"
    yaml.write_text("# slam_ogm record: " + json.dumps(record) + "\nimage: old_beam.pgm\n")
    assert load_map_record(yaml).model.hit_scale == 1.0
    record["config"]["model"]["hit_scale"] = 0.25
    yaml.write_text("# slam_ogm record: " + json.dumps(record) + "\nimage: old_beam.pgm\n")
    assert load_map_record(yaml).model.hit_scale == 0.25


# --- a whole run: the CLI maps a simulated log and the record recomputes the energy (slow) -------------


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("record") / "cave.log"
    assert main(["simulate", "--world", "cave", "--seconds", "8", "--seed", "2", "--out", str(path)]) == 0
    return path


@pytest.mark.parametrize("argv, method, options, model", [
    (["--method", "dd", "--model", "pcsm", "--step", "7", "--iters", "4"], "dd", {"alpha": 7.0}, SensorModel("pcsm")),
    (["--method", "bp-max", "--damping", "0.3", "--model", "gsm", "--sigma", "0.2", "--iters", "3"], "bp-max",
     {"damping": 0.3, "semiring": "max"}, SensorModel("gsm", sigma=0.2)),
    (["--method", "mh", "--model", "pcsm", "--iters", "2", "--seed", "5"], "mh", {"seed": 5, "heat_map": False},
     SensorModel()),
    (["--method", "bp-max", "--iters", "2"], "bp-max", {}, "beam"),  # the default model, calibrated on the fly
])
def test_a_maps_energy_is_recomputed_from_its_record_and_its_log(sim_log, tmp_path, argv, method, options, model):
    prefix = tmp_path / "m"
    assert main(["map", str(sim_log), "--resolution", "0.2", "--margin", "0.5", *argv, "--out", str(prefix)]) == 0
    config, got_model = mapping_config_from_map(f"{prefix}.yaml")
    record = load_map_record(f"{prefix}.npz")
    assert config.method == method and record.version == __version__
    assert got_model.kind == model if isinstance(model, str) else got_model == model
    for k, v in options.items():
        assert config.options[k] == v
    assert config.resolution == 0.2 and config.margin == 0.5 and record.inputs["log"] == str(sim_log)
    grid, shown, _ = load_map(f"{prefix}.yaml")
    assert record.grid == grid
    scans = read_carmen(record.inputs["log"]).scans
    graph = build_graph(scans, config, record.grid)
    # the .npz's labels: a chord model's rays traced past their readings reach cells the map files show unknown
    data = load_map_npz(f"{prefix}.npz")
    labels = np.asarray(data["labels"]).reshape(-1)
    assert np.array_equal(shown.reshape(-1)[graph.observed], labels[graph.observed])
    assert energy(graph, got_model, labels) == pytest.approx(data["energy"])
    # the solver options recorded are the whole resolved dataclass: they rebuild it
    assert config.solver_options() == MappingConfig.from_dict(config.to_dict()).solver_options()
