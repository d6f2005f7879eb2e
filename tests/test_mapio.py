"""Map files: map_server round trips, orientation, hand-made images, atomic writes, errors."""

import json
import os

import numpy as np
import pytest
from PIL import Image

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.io import locks
from slam_ogm.io.atomic import atomic_output, atomic_write
from slam_ogm.maps import files as mapio
from slam_ogm.maps.files import (
    dump_flat_yaml,
    grid_from_yaml,
    load_map,
    load_map_npz,
    parse_flat_yaml,
    read_pgm,
    save_map,
)
from slam_ogm.solvers.base import TRACE_COLUMNS, Result

GRID = GridSpec(origin=(-3.25, 1.5), resolution=0.05, shape=(7, 13))  # non-square, off-origin


def random_map(grid, seed=0):
    rng = np.random.default_rng(seed)
    labels = (rng.random(grid.n_cells) < 0.3).astype(np.uint8)
    observed = rng.random(grid.n_cells) < 0.7
    return labels, observed


def write_map(tmp_path, pgm: bytes, yaml: str, name="m"):
    (tmp_path / f"{name}.pgm").write_bytes(pgm)
    (tmp_path / f"{name}.yaml").write_text(yaml)
    return tmp_path / f"{name}.yaml"


def p5(values, width, comment=b""):
    values = np.asarray(values, np.uint8)
    return b"P5\n" + comment + f"{width} {values.size // width}\n255\n".encode() + values.tobytes()


BASIC_YAML = "image: m.pgm\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\n" \
             "free_thresh: 0.196\n"


# ---------------------------------------------------------------- round trips and orientation

def test_round_trip_random_labels_with_unknown_cells(tmp_path):
    labels, observed = random_map(GRID)
    assert (~observed).any() and (labels[observed] == 1).any() and (labels[~observed] == 1).any()
    paths = save_map(tmp_path / "out" / "map", GRID, labels, observed)
    assert set(paths) == {"pgm", "yaml", "png", "npz"} and all(p.exists() for p in paths.values())
    grid, got_labels, got_observed = load_map(paths["yaml"])
    assert grid == GRID
    assert got_labels.shape == got_observed.shape == GRID.shape
    np.testing.assert_array_equal(got_observed.ravel(), observed)
    # an unobserved cell is unknown whatever its label, so it comes back as "not occupied"
    np.testing.assert_array_equal(got_labels.ravel(), labels & observed)
    assert grid_from_yaml(paths["yaml"]) == GRID


def test_yaml_is_map_server_format(tmp_path):
    labels, observed = random_map(GRID)
    paths = save_map(tmp_path / "map", GRID, labels, observed)
    entries = parse_flat_yaml(paths["yaml"].read_text())
    assert {k: e.raw for k, e in entries.items()} == {
        "image": "map.pgm", "resolution": "0.05", "origin": ["-3.25", "1.5", "0.0"], "negate": "0",
        "occupied_thresh": "0.65", "free_thresh": "0.196", "mode": "trinary"}


def test_pgm_grey_levels_and_top_row_is_high_y(tmp_path):
    grid = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(3, 4))
    labels = np.zeros(grid.shape, np.uint8)
    observed = np.ones(grid.shape, bool)
    labels[2, 1] = 1        # high y -> top image row
    observed[0, 3] = False  # low y -> bottom image row
    paths = save_map(tmp_path / "map", grid, labels.ravel(), observed.ravel(), png_scale=3)
    data = paths["pgm"].read_bytes()
    assert data.startswith(b"P5\n")
    image, maxval = read_pgm(paths["pgm"])
    assert maxval == 255 and image.shape == (3, 4)
    expected = np.full((3, 4), 254, np.uint8)
    expected[0, 1] = 0
    expected[2, 3] = 205
    np.testing.assert_array_equal(image, expected)
    assert data.endswith(expected.tobytes())
    with Image.open(paths["png"]) as im:
        assert im.mode == "L" and im.size == (12, 9)
        png = np.asarray(im)
    np.testing.assert_array_equal(png, np.repeat(np.repeat(expected, 3, axis=0), 3, axis=1))


def test_png_of_small_grid_is_upscaled(tmp_path):
    labels, observed = random_map(GRID)
    paths = save_map(tmp_path / "map", GRID, labels, observed)
    with Image.open(paths["png"]) as im:
        w, h = im.size
    assert w % 13 == 0 and h % 7 == 0 and w // 13 == h // 7 > 1


def test_npz_holds_result_probabilities_and_extra(tmp_path):
    labels, observed = random_map(GRID)
    probs = np.random.default_rng(1).random(GRID.n_cells).astype(np.float32)
    trace = np.arange(15, dtype=float).reshape(3, 5)
    result = Result(method="dd", labels=labels, energy=-10.0, bound=-12.5, trace=trace,
                    info={"iters": np.int64(3), "step": np.float32(0.5), "bad": float("nan")})
    paths = save_map(tmp_path / "map.yaml", GRID, labels, observed, probabilities=probs, result=result,
                     extra={"truth": labels[::-1].copy(), "note": "hello", "params": {"a": 1}})
    assert paths["npz"] == tmp_path / "map.npz"  # the suffix of the prefix is dropped
    with np.load(paths["npz"], allow_pickle=False) as z:
        assert z["labels"].shape == GRID.shape and z["labels"].dtype == np.uint8
        assert z["observed"].dtype == bool
        np.testing.assert_array_equal(z["probabilities"].ravel(), probs)
        np.testing.assert_array_equal(z["trace"], trace)
        assert tuple(z["trace_columns"]) == TRACE_COLUMNS
        assert str(z["method"]) == "dd" and float(z["energy"]) == -10.0 and float(z["bound"]) == -12.5
        assert float(z["gap"]) == pytest.approx(0.25)  # (energy - bound) / |energy|
        summary = json.loads(str(z["result_json"]))
    assert summary["info"] == {"iters": 3, "step": 0.5, "bad": None}
    assert summary["method"] == "dd" and summary["bound"] == -12.5
    loaded = load_map_npz(paths["npz"])
    assert loaded["grid"] == GRID and loaded["method"] == "dd"
    np.testing.assert_array_equal(loaded["labels"].ravel(), labels)
    np.testing.assert_array_equal(loaded["extra"]["truth"], labels[::-1])
    assert str(loaded["extra"]["note"]) == "hello" and loaded["extra"]["params"] == {"a": 1}


def test_npz_takes_marginals_from_result(tmp_path):
    labels, observed = random_map(GRID)
    marg = np.linspace(0, 1, GRID.n_cells, dtype=np.float32)
    result = Result(method="bp-sum", labels=labels, energy=1.0, marginals=marg)
    paths = save_map(tmp_path / "map", GRID, labels, observed, result=result)
    np.testing.assert_array_equal(load_map_npz(paths["npz"])["probabilities"].ravel(), marg)


def test_save_map_rejects_wrong_shapes_and_labels(tmp_path):
    labels, observed = random_map(GRID)
    with pytest.raises(ValueError, match="labels must have shape"):
        save_map(tmp_path / "map", GRID, labels[:-1], observed)
    with pytest.raises(ValueError, match="0 \\(free\\) or 1"):
        save_map(tmp_path / "map", GRID, labels * 2, observed)
    with pytest.raises(UserError, match="PNG scale must be a positive integer"):
        save_map(tmp_path / "map", GRID, labels, observed, png_scale=0)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- reading map_server images

def test_map_server_classification_of_grey_values(tmp_path):
    # p = (255 - v) / 255; occupied if p > 0.65 (v <= 89), free if p < 0.196 (v >= 206)
    values = [0, 50, 89, 90, 128, 205, 206, 254, 255, 100]
    yaml = ("# a hand-written map\nimage: \"m.pgm\"   # quoted, with a comment\nresolution: 0.1\n"
            "origin: [ 1.0 ,-2.5, 0 ]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    path = write_map(tmp_path, p5(values, 5, comment=b"# made by hand\n"), yaml)
    grid, labels, observed = load_map(path)
    assert grid == GridSpec(origin=(1.0, -2.5), resolution=0.1, shape=(2, 5))
    occ = np.array([1, 1, 1, 0, 0, 0, 0, 0, 0, 0], bool).reshape(2, 5)
    free = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 0], bool).reshape(2, 5)
    # image row 0 is the top of the map: grid row ny-1
    np.testing.assert_array_equal(labels, occ[::-1].astype(np.uint8))
    np.testing.assert_array_equal(observed, (occ | free)[::-1])


def test_negate_and_custom_thresholds(tmp_path):
    values = [0, 49, 50, 165, 166, 255]
    yaml = "image: m.pgm\nresolution: 1\norigin: [0, 0, 0]\nnegate: 1\noccupied_thresh: 0.65\nfree_thresh: 0.196\n"
    _, labels, observed = load_map(write_map(tmp_path, p5(values, 6), yaml))
    # negate: p = v / 255; occupied if v >= 166, free if v <= 49
    np.testing.assert_array_equal(labels[0], [0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(observed[0], [1, 1, 0, 0, 1, 1])
    yaml = BASIC_YAML.replace("0.65", "0.9").replace("0.196", "0.5")
    _, labels, observed = load_map(write_map(tmp_path, p5(values, 6), yaml))
    # p = 1, .81, .80, .35, .35, 0: occupied only p > 0.9, free p < 0.5
    np.testing.assert_array_equal(labels[0], [1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(observed[0], [1, 0, 0, 1, 1, 1])


def test_p2_ascii_pgm_with_comments(tmp_path):
    pgm = b"P2\n# comment\n3 2 # trailing comment\n# another\n255\n0 205 254\n# in the raster\n254 0\n100\n"
    grid, labels, observed = load_map(write_map(tmp_path, pgm, BASIC_YAML))
    assert grid.shape == (2, 3)
    # image top row (0 205 254) is grid row 1; bottom row (254 0 100) is grid row 0, and 100 is unknown
    np.testing.assert_array_equal(labels, [[0, 1, 0], [1, 0, 0]])
    np.testing.assert_array_equal(observed, [[1, 1, 0], [1, 0, 1]])


def test_small_maxval_and_values_exactly_at_the_thresholds(tmp_path):
    # maxval 5: p = (5 - v) / 5 = 1, .8, .6, .4, .2, 0; a value equal to a threshold is unknown
    yaml = BASIC_YAML.replace("0.65", "0.8").replace("0.196", "0.2")
    _, labels, observed = load_map(write_map(tmp_path, b"P2 6 1 5 0 1 2 3 4 5\n", yaml))
    np.testing.assert_array_equal(labels, [[1, 0, 0, 0, 0, 0]])
    np.testing.assert_array_equal(observed, [[1, 0, 0, 0, 0, 1]])
    _, labels, observed = load_map(write_map(tmp_path, b"P2 6 1 5 0 1 2 3 4 5\n", yaml.replace("negate: 0",
                                                                                                 "negate: 1")))
    np.testing.assert_array_equal(labels, [[0, 0, 0, 0, 0, 1]])
    np.testing.assert_array_equal(observed, [[1, 0, 0, 0, 0, 1]])


def test_png_image_is_accepted_like_map_server(tmp_path):
    Image.fromarray(np.array([[0, 205, 254]], np.uint8)).save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text(BASIC_YAML.replace("m.pgm", "m.png"))
    grid, labels, observed = load_map(tmp_path / "m.yaml")
    np.testing.assert_array_equal(labels, [[1, 0, 0]])
    np.testing.assert_array_equal(observed, [[1, 0, 1]])
    assert grid_from_yaml(tmp_path / "m.yaml").shape == (1, 3)


def test_image_path_is_relative_to_the_yaml(tmp_path, monkeypatch):
    (tmp_path / "maps").mkdir()
    write_map(tmp_path / "maps", p5([0, 254], 2), BASIC_YAML)
    monkeypatch.chdir(tmp_path)
    assert load_map("maps/m.yaml")[0].shape == (1, 2)


# ---------------------------------------------------------------- flat YAML

def test_flat_yaml_round_trip_and_quoting():
    fields = {"image": "my map: v2.pgm", "resolution": 0.025, "origin": [-1.0, 2.5, 0.0], "negate": 0,
              "mode": "trinary", "name": "it's \"quoted\"\tand\na \\ back"}
    text = dump_flat_yaml(fields)
    entries = parse_flat_yaml(text)
    assert entries["image"].raw == "my map: v2.pgm" and entries["image"].quoted
    assert entries["name"].raw == fields["name"] and len(text.splitlines()) == len(fields)
    assert entries["origin"].raw == ["-1.0", "2.5", "0.0"]
    assert float(entries["resolution"].raw) == 0.025 and entries["mode"].raw == "trinary"
    single = parse_flat_yaml("image: 'a ''b''.pgm'  # c\n---\n")
    assert single["image"].raw == "a 'b'.pgm"
    assert parse_flat_yaml("image: a#b.pgm\n")["image"].raw == "a#b.pgm"  # '#' is a comment only after a space


@pytest.mark.parametrize("text, message", [
    ("image m.pgm\n", r"x\.yaml:1: expected 'key: value'"),
    ("resolution: 1\nresolution: 2\n", r"x\.yaml:2: duplicate key 'resolution' \(first on line 1\)"),
    ("origin:\n  x: 1\n", r"x\.yaml:2: nested YAML"),
    ("image: \"m.pgm\n", r"x\.yaml:1: unterminated quoted string"),
    ("origin: [1, 2\n", r"x\.yaml:1: unterminated list"),
    ("image: \"m.pgm\" extra\n", r"x\.yaml:1: unexpected text"),
])
def test_flat_yaml_errors_name_file_and_line(text, message):
    with pytest.raises(UserError, match=message):
        parse_flat_yaml(text, "x.yaml")


# ---------------------------------------------------------------- load errors

@pytest.mark.parametrize("yaml, message", [
    ("resolution: 0.1\norigin: [0, 0, 0]\n", r"m\.yaml: missing required field 'image'"),
    ("image: m.pgm\norigin: [0, 0, 0]\n", r"m\.yaml: missing required field 'resolution'"),
    ("image: m.pgm\nresolution: fine\norigin: [0, 0, 0]\n", r"m\.yaml:2: field 'resolution' must be a number"),
    ("image: m.pgm\nresolution: -1\norigin: [0, 0, 0]\n", r"m\.yaml:2: field 'resolution' must be positive"),
    ("image: m.pgm\nresolution: 1\norigin: [0, 0]\n", r"m\.yaml:3: field 'origin' must be a list of 3 numbers"),
    ("image: m.pgm\nresolution: 1\norigin: [0, a, 0]\n", r"m\.yaml:3: field 'origin' must be a list of 3"),
    ("image: m.pgm\nresolution: 1\norigin: [0, 0, 0.5]\n", r"m\.yaml:3: field 'origin' has yaw 0\.5"),
    ("image: m.pgm\nresolution: 1\norigin: [0, 0, 0]\nnegate: 2\n", r"m\.yaml:4: field 'negate' must be 0 or 1"),
    ("image: m.pgm\nresolution: 1\norigin: [0, 0, 0]\nfree_thresh: 0.9\n", r"m\.yaml:4: .*free_thresh"),
    ("image: m.pgm\nresolution: 1\norigin: [0, 0, 0]\nmode: raw\n", r"m\.yaml:4: field 'mode'"),
    ("image: none.pgm\nresolution: 1\norigin: [0, 0, 0]\n", r"none\.pgm: file not found"),
])
def test_yaml_errors_name_file_and_field(tmp_path, yaml, message):
    path = write_map(tmp_path, p5([0, 254], 2), yaml)
    with pytest.raises(UserError, match=message) as err:
        load_map(path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("pgm, message", [
    (b"P6\n2 1\n255\n\x00\x00\x00\x00\x00\x00", r"m\.pgm: not a PGM image"),
    (b"P5\n2 x\n255\n\x00\x00", r"m\.pgm: bad PGM header: height must be a positive integer, got 'x'"),
    (b"P5\n2 1\n", r"m\.pgm: bad PGM header: maxval .* got 'end of file'"),
    (b"P5\n2 1\n65535\n\x00\x00\x00\x00", r"m\.pgm: bad PGM header: maxval 65535"),
    (b"P5\n3 2\n255\n\x00\x00\x00", r"m\.pgm: PGM size mismatch: header says 3 x 2 = 6 pixels, file holds 3"),
    (b"P5\n1 1\n255\n\x00\x00", r"m\.pgm: PGM size mismatch"),
    (b"P2\n2 1\n255\n0 12x\n", r"m\.pgm: PGM data must be non-negative integers, got '12x'"),
    (b"P2\n2 1\n255\n0 -1\n", r"m\.pgm: PGM data must be non-negative integers, got '-1'"),
    (b"P2\n2 1\n255\n0\n", r"m\.pgm: PGM size mismatch: .* file holds 1 values"),
    (b"P2\n2 1\n100\n0 101\n", r"m\.pgm: PGM pixel value 101 exceeds maxval 100"),
])
def test_pgm_errors_name_file_and_problem(tmp_path, pgm, message):
    path = write_map(tmp_path, pgm, BASIC_YAML)
    with pytest.raises(UserError, match=message):
        load_map(path)


def test_missing_yaml_is_user_error(tmp_path):
    with pytest.raises(UserError, match=r"nothere\.yaml: no such file"):
        load_map(tmp_path / "nothere.yaml")
    with pytest.raises(UserError, match=r"nothere\.yaml: no such file"):
        grid_from_yaml(tmp_path / "nothere.yaml")


def test_grid_from_yaml_reads_only_what_it_needs(tmp_path):
    # a raster too short for its header: fine for the grid, an error for the map
    path = write_map(tmp_path, b"P5\n# c\n40 30\n255\n\x00", BASIC_YAML.replace("0.0, 0.0", "5.0, -1.0"))
    assert grid_from_yaml(path) == GridSpec(origin=(5.0, -1.0), resolution=0.1, shape=(30, 40))
    with pytest.raises(UserError, match="size mismatch"):
        load_map(path)


# ---------------------------------------------------------------- atomic writes

def listing(directory):
    return sorted(p.name for p in directory.iterdir())


def test_atomic_output_replaces_on_success_and_keeps_old_on_failure(tmp_path):
    target = tmp_path / "sub" / "file.txt"
    with atomic_output(target, "w") as f:
        f.write("old\n")
    assert target.read_text() == "old\n"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_output(target, "w") as f:
            f.write("half of the new")
            raise RuntimeError("boom")
    assert target.read_text() == "old\n"
    assert listing(target.parent) == ["file.txt"]
    assert atomic_write(target, lambda f: f.write(b"new")) == target
    assert target.read_bytes() == b"new"
    assert listing(target.parent) == ["file.txt"]
    assert (target.stat().st_mode & 0o777) == 0o666 & ~locks.UMASK


@pytest.mark.parametrize("failing", ["write_pgm", "_write_text", "_write_png", "_write_npz"])
def test_failing_writer_leaves_no_new_file_and_old_files_unchanged(tmp_path, monkeypatch, failing):
    labels, observed = random_map(GRID)
    old = save_map(tmp_path / "old", GRID, labels, observed)
    old_bytes = {k: p.read_bytes() for k, p in old.items()}
    before = listing(tmp_path)

    real = getattr(mapio, failing)

    def half_then_fail(f, *args, **kwargs):
        real(f, *args, **kwargs)  # the temp file is complete: the failure comes before the commit
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(mapio, failing, half_then_fail)
    new_labels = 1 - labels
    with pytest.raises(RuntimeError, match="disk on fire"):
        save_map(tmp_path / "old", GRID, new_labels, observed)
    with pytest.raises(RuntimeError, match="disk on fire"):
        save_map(tmp_path / "fresh", GRID, new_labels, observed)
    assert listing(tmp_path) == before  # no fresh.*, no temp files
    assert {k: p.read_bytes() for k, p in old.items()} == old_bytes


def test_failed_commit_rolls_back_files_already_replaced(tmp_path, monkeypatch):
    labels, observed = random_map(GRID)
    old = save_map(tmp_path / "m", GRID, labels, observed)
    old_bytes = {k: p.read_bytes() for k, p in old.items()}
    before = listing(tmp_path)
    real_replace = os.replace

    def replace_fails_on_png(src, dst):
        if str(dst).endswith("m.png"):
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(mapio.os, "replace", replace_fails_on_png)
    with pytest.raises(UserError, match=r"cannot write .*m\.png: No space left on device"):
        save_map(tmp_path / "m", GRID, 1 - labels, observed)
    with pytest.raises(UserError, match=r"cannot write .*new/m\.png"):
        save_map(tmp_path / "new" / "m", GRID, 1 - labels, observed)  # nothing older to restore
    monkeypatch.setattr(mapio.os, "replace", real_replace)
    assert listing(tmp_path / "new") == [".m.lock"]  # the empty lock file stays (removing it would race)
    (tmp_path / "new" / ".m.lock").unlink()
    (tmp_path / "new").rmdir()
    assert listing(tmp_path) == before
    assert {k: p.read_bytes() for k, p in old.items()} == old_bytes


def test_unwritable_location_is_one_line_user_error(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    labels, observed = random_map(GRID)
    with pytest.raises(UserError, match=r"cannot write .*a_file/maps/m\.pgm") as err:
        save_map(blocker / "maps" / "m", GRID, labels, observed)
    assert "\n" not in str(err.value)
    with pytest.raises(UserError, match="cannot write"):
        atomic_write(blocker / "x.txt", lambda f: f.write(b""))
    assert listing(tmp_path) == ["a_file"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_read_only_directory_is_user_error(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(UserError, match="cannot write"):
            save_map(ro / "m", GRID, *random_map(GRID))
    finally:
        ro.chmod(0o755)


# ---------------------------------------------------------------- --values probability (map_server scale mode)

def _nav2_scale_values(yaml_path):
    """The OccupancyGrid nav2's map_server makes of a scale-mode map (map_io.cpp's rule), rows growing with y."""
    meta = mapio.read_map_yaml(yaml_path)
    with Image.open(meta.image) as im:
        rgba = np.asarray(im.convert("RGBA")).astype(np.float64)
    occ = 1.0 - rgba[..., :3].mean(axis=2) / 255.0
    ratio = (occ - meta.free_thresh) / (meta.occupied_thresh - meta.free_thresh)
    value = np.where(occ > meta.occupied_thresh, 100, np.where(occ < meta.free_thresh, 0, np.rint(100 * ratio)))
    return np.where(rgba[..., 3] != 255, -1, value)[::-1]


def test_probability_values_round_trip_within_a_percent(tmp_path):
    labels, observed = random_map(GRID)
    probs = np.random.default_rng(2).random(GRID.n_cells).astype(np.float32)
    probs[:4] = [0.0, 1.0, 0.5, 0.004]
    paths = save_map(tmp_path / "map", GRID, labels, observed, probabilities=probs, values="probability")
    entries = {k: e.raw for k, e in parse_flat_yaml(paths["yaml"].read_text()).items()}
    assert entries["image"] == "map.png" and entries["mode"] == "scale"
    assert (entries["occupied_thresh"], entries["free_thresh"]) == ("0.999", "0.001")
    with Image.open(paths["png"]) as im:
        assert im.mode == "RGBA" and im.size == (GRID.nx, GRID.ny)  # one pixel a cell: map_server reads it
    grid, p, got_observed, mode = mapio.load_map_probabilities(paths["yaml"])
    assert grid == GRID and mode == "scale" and grid_from_yaml(paths["yaml"]) == GRID
    np.testing.assert_array_equal(got_observed.ravel(), observed)
    assert np.max(np.abs(p.ravel() - probs)[observed]) < 0.01
    assert np.all(p.ravel()[~observed] == 0.5)
    _, got_labels, got_observed = load_map(paths["yaml"])  # labels: P > 0.5
    np.testing.assert_array_equal(got_labels.ravel(), (probs > 0.5) & observed)
    # what map_server itself reads: P in percent, -1 where unknown
    nav2 = _nav2_scale_values(paths["yaml"]).ravel()
    assert np.all(nav2[~observed] == -1)
    assert np.max(np.abs(nav2[observed] - 100 * probs[observed])) <= 1.0
    # the PGM stays the trinary map; the NPZ keeps the probabilities at full precision
    image, _ = read_pgm(paths["pgm"])
    assert set(np.unique(image)) <= {0, 205, 254}
    data = load_map_npz(paths["npz"])
    np.testing.assert_array_equal(data["probabilities"].ravel(), probs)
    assert data["values"] == "probability"


def test_probability_values_of_a_map_without_probabilities_are_its_labels(tmp_path):
    labels, observed = random_map(GRID)
    paths = save_map(tmp_path / "map", GRID, labels, observed, values="probability")
    assert "the labels as P = 1 and 0" in paths["yaml"].read_text()
    _, p, got_observed, _ = mapio.load_map_probabilities(paths["yaml"])
    np.testing.assert_array_equal(p.ravel(), np.where(observed, labels == 1, 0.5))
    assert "probabilities" not in load_map_npz(paths["npz"])  # never labels passed off as probabilities
    with pytest.raises(UserError, match="values must be one of"):
        save_map(tmp_path / "bad", GRID, labels, observed, values="scale")
    assert not list(tmp_path.glob("bad*"))


def test_a_hand_made_scale_map_reads_as_map_server_reads_it(tmp_path):
    # grey PGM (no alpha: no unknown cells in scale mode), thresholds 0.65 / 0.196
    values = [0, 100, 128, 205, 254, 255]
    path = write_map(tmp_path, p5(values, 6), BASIC_YAML + "mode: scale\n")
    grid, p, observed, mode = mapio.load_map_probabilities(path)
    occ = (255 - np.array(values)) / 255
    expected = np.clip((occ - 0.196) / (0.65 - 0.196), 0, 1)
    np.testing.assert_allclose(p.ravel(), expected)
    assert observed.all() and mode == "scale"
    _, labels, _ = load_map(path)
    assert labels.ravel().tolist() == (expected > 0.5).astype(int).tolist()
    # trinary mode: 1 / 0 / 0.5
    _, p, observed, mode = mapio.load_map_probabilities(write_map(tmp_path, p5(values, 6), BASIC_YAML, name="t"))
    assert p.ravel().tolist() == [1.0, 0.5, 0.5, 0.5, 0.0, 0.0] and mode == "trinary"  # 100: p 0.61, unknown
