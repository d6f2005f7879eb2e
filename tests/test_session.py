"""Saved sessions (mapping/session.py) and OnlineMapper.save / load: a resumed mapper makes the map of one that never
stopped, and a session cut at any file is refused in one line naming it."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_ogm.core.errors import UserError
from slam_ogm.mapping import session as session_module
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.online import OnlineMapper
from slam_ogm.mapping.session import MANIFEST, read_session, write_session
from slam_ogm.maps.files import load_map_npz
from slam_ogm.model.sensor import SensorModel
from slam_ogm.sim.simulator import simulate
from tests.online.test_mapper import values_of


@pytest.fixture(scope="module")
def cave():
    return simulate("cave", seconds=16, seed=5, progress=False)


def feed(mapper, scans, index):
    for i in index:
        mapper.add_scan(X(int(i)), np.where(scans.valid[i], scans.ranges[i], np.nan), scans.angles,
                        max_range=scans.max_range)


def closing_poses(scans):
    """The poses of the whole log with its first half moved as a loop closure would move it."""
    poses = scans.poses.copy()
    half = scans.n_scans // 2
    poses[:half] += np.linspace(0, 1, half)[:, None] * np.array([0.15, -0.1, 0.02])
    return poses


def run(scans, config, tmp_path=None, **kwargs):
    """An OnlineMapper fed the first half and updated, then (saved and loaded when tmp_path is given) fed the second
    half and updated twice: once at the log's poses, once after a closure moved the first half."""
    keys = [X(i) for i in range(scans.n_scans)]
    half = scans.n_scans // 2
    m = OnlineMapper(config, **kwargs)
    feed(m, scans, range(half))
    m.update(values_of(scans.poses[:half], keys[:half]))
    if tmp_path is not None:
        m.save(tmp_path / "saved")
        m = OnlineMapper.load(tmp_path / "saved")
    feed(m, scans, range(half, scans.n_scans))
    maps = [m.map() for _ in [m.update(values_of(scans.poses, keys))]]
    maps.append(m.map() if m.update(values_of(closing_poses(scans), keys)) else None)
    return m, [(x.labels.copy(), x.energy, None if x.marginals is None else x.marginals.copy()) for x in maps]


@pytest.mark.parametrize("method", ["bp-max", "srmp"])
def test_a_resumed_mapper_makes_the_map_of_one_that_never_stopped(cave, tmp_path, method):
    """The equivalence target (>= 99.99 % of the cells) is met exactly: the same labels, energies, marginals and
    graph at every update after the resume, a loop closure's included."""
    config = MappingConfig(method=method, resolution=0.2, max_iters=15, model=SensorModel(kind="pcsm"),
                           calibrate=False, choose_model=False)
    never, a = run(cave, config)
    resumed, b = run(cave, config, tmp_path)
    for (la, ea, pa), (lb, eb, pb) in zip(a, b):
        assert np.mean(la == lb) >= 0.9999 and np.array_equal(la, lb)
        assert abs(ea - eb) <= 1e-9 * abs(ea)
        assert (pa is None) == (pb is None) and (pa is None or np.array_equal(pa, pb))
    assert np.array_equal(never.graph.ray_cells, resumed.graph.ray_cells)
    assert [h.energy for h in never.history] == [h.energy for h in resumed.history]


def test_a_calibrating_mapper_resumes_with_its_fitted_model_and_refits_on_schedule(cave, tmp_path):
    """OnlineMapper()'s way (the beam model fitted at the first update, again as the scans grow tenfold): the session
    keeps the fitted model and when it was fitted, so the resumed mapper refits when the other one does."""
    config = MappingConfig(method="bp-max", resolution=0.2, max_seconds=5, max_iters=10)
    kwargs = {"calibrate": True}
    never, a = run(cave.subset(slice(0, 60)), config, **kwargs)
    resumed, b = run(cave.subset(slice(0, 60)), config, tmp_path, **kwargs)
    assert resumed.config.model == never.config.model and resumed.config.model.kind in ("beam", "pcsm")
    assert [h.refit for h in resumed.history] == [h.refit for h in never.history]
    for (la, ea, _), (lb, eb, _) in zip(a, b):
        assert np.array_equal(la, lb) and abs(ea - eb) <= 1e-9 * abs(ea)


def test_save_writes_the_map_beside_its_session_and_a_mapper_without_a_map_saves_its_scans(cave, tmp_path):
    config = MappingConfig(method="ism", resolution=0.2, model=SensorModel(kind="pcsm"))
    m = OnlineMapper(config)
    feed(m, cave, range(20))
    paths = m.save(tmp_path / "bare")  # no update yet: the scans alone
    assert paths == {} and (tmp_path / "bare.session" / "scans.npz").is_file()
    again = OnlineMapper.load(tmp_path / "bare")
    assert again.keys == m.keys and again.n_scans == 20
    keys = [X(i) for i in range(20)]
    again.update(values_of(cave.poses[:20], keys))
    m.update(values_of(cave.poses[:20], keys))
    assert np.array_equal(again.map().labels, m.map().labels)
    paths = m.save(tmp_path / "mapped")
    assert sorted(p.suffix for p in paths.values()) == [".npz", ".pgm", ".png", ".yaml"]
    assert all(p.with_suffix("") == tmp_path / "mapped" and p.is_file() for p in paths.values())
    assert (tmp_path / "mapped.session" / "state.npz").is_file()
    assert np.array_equal(OnlineMapper.load(tmp_path / "mapped.session").map().labels, m.map().labels)
    assert np.array_equal(load_map_npz(paths["npz"])["labels"].reshape(-1), m.map().labels)


@pytest.fixture(scope="module")
def saved(cave, tmp_path_factory):
    """A saved BP-max session of the cave's first 40 scans."""
    m = OnlineMapper(MappingConfig(method="bp-max", resolution=0.2, max_iters=5, model=SensorModel(kind="pcsm"),
                                   calibrate=False, choose_model=False))
    feed(m, cave, range(40))
    m.update(values_of(cave.poses[:40], [X(i) for i in range(40)]))
    prefix = tmp_path_factory.mktemp("saved") / "cave"
    m.save(prefix)
    return prefix.with_suffix(".session")


def copy_of(directory, tmp_path):
    """A copy of the session folder `directory` and of the map beside it, in tmp_path; returns the copy's folder."""
    import shutil

    tmp_path.mkdir(parents=True)
    for p in directory.parent.iterdir():
        if p.name.startswith(directory.stem):
            (shutil.copytree if p.is_dir() else shutil.copy2)(p, tmp_path / p.name)
    return tmp_path / directory.name


def session_files(directory):
    return sorted(p.name for p in directory.iterdir() if not p.name.startswith("."))


def refused(directory, name, load=OnlineMapper.load):
    """`load(directory)` refuses it in one line naming `name` (a file of the folder, or a path)."""
    with pytest.raises(UserError) as e:
        load(directory)
    message = str(e.value)
    assert "\n" not in message and os.path.normpath(directory / name) in message, message
    return message


def test_a_session_with_any_file_deleted_is_refused_naming_it(saved, tmp_path):
    names = session_files(saved)
    assert names == ["scans.npz", "session.json", "state.npz"]
    for name in names + ["../cave.npz"]:
        d = copy_of(saved, tmp_path / name.strip("./"))
        os.unlink(d / name)
        refused(d, name)


@pytest.mark.parametrize("keep", [0.0, 0.5, 0.99])
def test_a_session_with_any_file_truncated_is_refused_naming_it(saved, tmp_path, keep):
    for name in session_files(saved):
        d = copy_of(saved, tmp_path / name)
        data = (d / name).read_bytes()
        (d / name).write_bytes(data[:int(keep * len(data))])
        refused(d, name)


def test_a_session_of_a_newer_format_or_from_another_save_is_refused_naming_the_file(saved, tmp_path, cave):
    d = copy_of(saved, tmp_path / "newer")
    manifest = json.loads((d / MANIFEST).read_text())
    manifest["slam_ogm session"] = 2
    (d / MANIFEST).write_text(json.dumps(manifest))
    assert "newer" in refused(d, MANIFEST)
    # a part of a newer format, its manifest entry in step (a later writer's whole session)
    d = copy_of(saved, tmp_path / "part")
    manifest = json.loads((d / MANIFEST).read_text())
    with np.load(d / "state.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["format_version"] = np.array(2)
    with open(d / "state.npz", "wb") as f:
        np.savez(f, **arrays)
    manifest["files"]["state.npz"] = {"bytes": (d / "state.npz").stat().st_size,
                                      "sha256": session_module._sha256(d / "state.npz")}
    (d / MANIFEST).write_text(json.dumps(manifest))
    assert "newer" in refused(d, "state.npz")
    # a file of another save of the same mapper, and a map of another save beside the session
    m = OnlineMapper.load(saved)
    m.save(tmp_path / "second")
    d = copy_of(saved, tmp_path / "mixed")
    (d / "scans.npz").write_bytes((tmp_path / "second.session" / "scans.npz").read_bytes())
    refused(d, "scans.npz")
    d = copy_of(saved, tmp_path / "mixed_map")
    (d / "../cave.npz").write_bytes((tmp_path / "second.npz").read_bytes())
    assert "another save" in refused(d, "../cave.npz")
    # another kind of session, and no session at all
    write_session(tmp_path / "scans_only.session", "scans", {}, {"scans": {"x": np.zeros(3)}})
    assert "of kind 'scans', not 'online mapper'" in refused(tmp_path / "scans_only.session", MANIFEST)
    with pytest.raises(UserError, match="no saved session there"):
        OnlineMapper.load(tmp_path / "nowhere.session")
    with pytest.raises(UserError, match="no saved session there"):
        OnlineMapper.load(tmp_path / "nowhere")


def test_a_save_that_fails_leaves_the_old_session_and_no_staging_folder(saved, tmp_path, monkeypatch):
    d = copy_of(saved, tmp_path / "old")
    before = {n: (d / n).read_bytes() for n in session_files(d)}
    m = OnlineMapper.load(d)

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(session_module, "_sha256", broken)  # the session fails after its parts are written
    with pytest.raises(RuntimeError):
        m.save(d)
    assert {n: (d / n).read_bytes() for n in session_files(d)} == before
    assert not [p.name for p in d.parent.iterdir() if p.name.endswith(".tmp")]
    monkeypatch.undo()
    read_session(d, "online mapper")
