"""OnlineMapper: the spliced graph is the graph traced from scratch, warm starts stay valid, errors are one line."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from slam_ogm.core.errors import UserError
from slam_ogm.core.se2 import se2_between, se2_compose
from slam_ogm.graph.raygraph import RayGraph
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.graph.tracing import dist_scale_for, trace_rays
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.online import OnlineMapper
from slam_ogm.mapping.solve import run_solver
from slam_ogm.maps.files import load_map_npz
from slam_ogm.model.factors import edge_signature
from slam_ogm.model.sensor import SensorModel
from slam_ogm.model.tables import energy
from slam_ogm.sim.simulator import simulate
from slam_ogm.solvers.shadows import fill_shadows
from tests.oracle import exact_minimum

PCSM = SensorModel(kind="pcsm")  # the paper's model, which these tests were written for (MappingConfig's is the beam)


@pytest.fixture(scope="module")
def cave():
    return simulate("cave", seconds=12, seed=3, progress=False)


def values_of(poses, keys) -> gtsam.Values:
    v = gtsam.Values()
    for k, p in zip(keys, poses):
        v.insert(k, gtsam.Pose2(*p))
    return v


def mapper_for(scans, order=None, *, method="ism", resolution=0.2, model=None, **kwargs) -> OnlineMapper:
    config = MappingConfig(method=method, resolution=resolution, model=PCSM, max_iters=kwargs.pop("max_iters", 20))
    if model is not None:  # this model: not chosen among others (MappingConfig.choose_model)
        config.model, config.choose_model = model, False
    m = OnlineMapper(config, **kwargs)
    for i in (range(scans.n_scans) if order is None else order):
        m.add_scan(X(i), np.where(scans.valid[i], scans.ranges[i], np.nan), scans.angles, max_range=scans.max_range)
    return m


def scratch(scans, poses, mapper) -> RayGraph:
    """The graph a batch trace of every scan at `poses` gives on the mapper's grid."""
    g = mapper.graph
    return trace_rays(scans.with_poses(poses), g.grid, usable_range=mapper.usable_range, dist_scale=g.dist_scale,
                      min_chord=mapper.config.min_chord, overshoot=mapper.config.model.overshoot())


def assert_same_graph(a: RayGraph, b: RayGraph) -> None:
    assert a.grid == b.grid
    for name in ("ray_ptr", "ray_cells", "ray_dist", "ray_chord", "ray_past", "hit", "ray_range", "scan_ptr"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.max_range == b.max_range  # the beam model reads it
    assert np.array_equal(a.observed, b.observed)  # the mapper's kept through its splices
    assert edge_signature(a) == edge_signature(b)  # from ray hashes carried through them


@pytest.mark.parametrize("shape", ["normal", "chord"])
def test_moving_one_scan_retraces_exactly_its_rays(cave, shape):
    """Also for the beam model's chord shape, whose rays are traced past their readings."""
    from slam_ogm.model.sensor import SensorModel, hit_shape_fields

    keys = [X(i) for i in range(cave.n_scans)]
    m = mapper_for(cave, model=SensorModel("beam", sigma0=0.05, sigma1=0.02, **hit_shape_fields(shape)))
    m.update(values_of(cave.poses, keys))
    assert_same_graph(m.graph, scratch(cave, cave.poses, m))
    moved = cave.poses.copy()
    j = cave.n_scans // 2
    moved[j] += (0.3, -0.2, 0.05)
    report = m.update(values_of(moved, keys))
    assert report.scans_retraced == 1
    assert report.rays_retraced == int(cave.valid[j].sum())
    assert_same_graph(m.graph, scratch(cave, moved, m))
    # below the tolerance nothing is re-traced, and the map is left alone
    nudged = moved.copy()
    nudged[:, 0] += 1e-6
    assert m.update(values_of(nudged, keys)).rays_retraced == 0


@pytest.mark.parametrize("shape", ["normal", "chord"])
def test_growing_grid_keeps_rays_and_retraces_clipped_scans(cave, shape):
    """With the chord shape a ray is clipped when its overshoot, not only its reading, leaves the grid."""
    from slam_ogm.model.sensor import SensorModel, hit_shape_fields

    keys = [X(i) for i in range(cave.n_scans)]
    half = cave.n_scans // 2
    # first half only, then everything, then everything shifted far away: the grid grows twice
    m = mapper_for(cave, range(half), model=SensorModel("beam", sigma0=0.3, sigma1=0.05, **hit_shape_fields(shape)))
    m.update(values_of(cave.poses[:half], keys[:half]))
    for i in range(half, cave.n_scans):
        m.add_scan(keys[i], np.where(cave.valid[i], cave.ranges[i], np.nan), cave.angles, max_range=cave.max_range)
    far = cave.poses.copy()
    far[half:, :2] += (25.0, -12.0)
    report = m.update(values_of(far, keys))
    assert report.grid_grown
    assert_same_graph(m.graph, scratch(cave, far, m))


def test_keys_in_any_order(cave):
    keys = [X(i) for i in range(cave.n_scans)]
    order = np.random.default_rng(1).permutation(cave.n_scans)
    a = mapper_for(cave)
    b = mapper_for(cave, order)
    va = values_of(cave.poses, keys)
    a.update(va)
    b.update(values_of(cave.poses[order], [keys[i] for i in order]))
    assert_same_graph(a.graph, b.graph)
    assert np.array_equal(a.map().labels, b.map().labels)
    assert np.array_equal(b.ray_identity[0][b.graph.scan_ptr[:-1]], np.asarray(sorted(keys), dtype=np.uint64))
    # plain integer keys work the same
    c = OnlineMapper(MappingConfig(method="ism", model=PCSM, resolution=0.2))
    for i in order:
        c.add_scan(int(i), np.where(cave.valid[i], cave.ranges[i], np.nan), cave.angles, max_range=cave.max_range)
    c.update(values_of(cave.poses, range(cave.n_scans)))
    assert_same_graph(a.graph, c.graph)


def test_values_missing_a_key_or_not_a_pose2_is_one_line(cave):
    m = mapper_for(cave.subset(slice(0, 3)))
    v = values_of(cave.poses[:2], [X(0), X(1)])
    with pytest.raises(UserError, match=r"no pose for scan key x2") as e:
        m.update(v)
    assert "\n" not in str(e.value)
    v.insert(X(2), gtsam.Point2(1.0, 2.0))
    with pytest.raises(UserError, match=r"non-Pose2 under scan key x2") as e:
        m.update(v)
    assert "\n" not in str(e.value)
    v.erase(X(2))
    v.insert(X(2), gtsam.Pose2(*cave.poses[2]))
    v.insert(L(0), gtsam.Point2(0.0, 0.0))  # other variables are ignored
    m.update(v)
    with pytest.raises(UserError, match="already registered"):
        m.add_scan(X(1), cave.ranges[1], cave.angles, max_range=cave.max_range)
    with pytest.raises(UserError, match="ranges for"):
        m.add_scan(X(7), cave.ranges[1][:-1], cave.angles, max_range=cave.max_range)
    with pytest.raises(UserError, match="call add_scan"):
        OnlineMapper().update(v)


def _compressed(graph: RayGraph) -> RayGraph:
    """The same factors over the observed cells only, renumbered 0..n-1 (for brute force)."""
    cells = np.flatnonzero(graph.observed)
    index = np.full(graph.n_cells, -1)
    index[cells] = np.arange(cells.size)
    rays = [index[graph.ray_cells[a:b]].tolist() for a, b in zip(graph.ray_ptr[:-1], graph.ray_ptr[1:])]
    dists = [list(graph.edge_distance()[a:b]) for a, b in zip(graph.ray_ptr[:-1], graph.ray_ptr[1:])]
    return graph_from_rays(rays, cells.size, hit=graph.hit.tolist(), ranges=graph.ray_range.tolist(), dists=dists)


@pytest.mark.parametrize("method", ["srmp", "dd"])
@pytest.mark.parametrize("transfer", [False, True])
def test_warm_start_after_a_move_is_a_valid_bound_on_a_tiny_map(method, transfer):
    # three scans of three beams at 1 m cells: few enough cells to try every labelling
    angles = np.array([-0.4, 0.0, 0.4])
    poses = np.array([[0.5, 0.5, 0.0], [0.7, 1.2, 0.3], [1.1, 0.6, -0.2]])
    ranges = np.array([[2.6, 3.1, 2.2], [2.4, 9.0, 2.9], [3.3, 2.5, 9.0]])
    m = OnlineMapper(MappingConfig(method=method, model=PCSM, resolution=1.0, margin=0.0, max_iters=30),
                     update_iters=30, transfer=transfer)
    keys = [X(i) for i in range(3)]
    for k, r in zip(keys, ranges):
        m.add_scan(k, r, angles, max_range=5.0)
    m.update(values_of(poses, keys))
    moved = poses.copy()
    moved[1] += (0.6, -0.4, 0.2)
    report = m.update(values_of(moved, keys))
    assert report.warm and report.scans_retraced == 1
    tiny = _compressed(m.graph)
    assert tiny.n_cells <= 18
    exact, _ = exact_minimum(tiny, m.config.model)
    out = m.map()
    assert out.bound <= exact + 1e-6 <= out.energy + 1e-6


@pytest.mark.parametrize("method", ["srmp", "dd", "bp-sum"])
def test_warm_start_from_the_patched_graph_reaches_the_cold_energy(cave, method):
    keys = [X(i) for i in range(cave.n_scans)]
    iters = 25
    m = mapper_for(cave, method=method, max_iters=iters, update_iters=iters)
    m.update(values_of(cave.poses, keys))
    moved = cave.poses.copy()
    moved[cave.n_scans // 3:] += (0.15, -0.1, 0.02)  # a "loop closure" moving two thirds of the scans
    report = m.update(values_of(moved, keys))
    assert report.warm and report.scans_retraced >= cave.n_scans // 2
    cold = run_solver(m.graph, MappingConfig(method=method, model=PCSM, resolution=0.2, max_iters=iters))
    warm = m.map()
    assert warm.energy <= cold.energy * (1 + 2e-3)
    if method != "bp-sum":
        assert warm.bound <= cold.energy and warm.bound <= warm.energy


def test_save_writes_the_four_files(cave, tmp_path):
    keys = [X(i) for i in range(cave.n_scans)]
    m = mapper_for(cave, method="bp-sum", max_iters=5)
    with pytest.raises(UserError, match="no map yet"):
        m.map()
    m.update(values_of(cave.poses, keys))
    paths = m.save(tmp_path / "online")
    assert sorted(p.suffix for p in paths.values()) == [".npz", ".pgm", ".png", ".yaml"]
    data = load_map_npz(paths["npz"])
    assert np.array_equal(data["labels"], m.map().labels.reshape(m.graph.grid.shape))
    assert data["probabilities"].shape == m.graph.grid.shape  # BP's marginals
    assert np.allclose(data["extra"]["poses"], cave.poses)


def test_scans_between_key_frames_ride_on_their_key(cave):
    owner = np.arange(cave.n_scans) // 4 * 4  # every 4th scan is a key frame
    relative = se2_between(cave.poses[owner], cave.poses)
    m = OnlineMapper(MappingConfig(method="ism", model=PCSM, resolution=0.2))
    for i in range(cave.n_scans):
        m.add_scan(X(int(owner[i])), np.where(cave.valid[i], cave.ranges[i], np.nan), cave.angles,
                   max_range=cave.max_range, relative=None if owner[i] == i else relative[i])
    key_frames = np.unique(owner)
    m.update(values_of(cave.poses[key_frames], [X(int(i)) for i in key_frames]))
    assert_same_graph(m.graph, scratch(cave, cave.poses, m))
    moved = cave.poses[key_frames].copy()
    moved[3] += (0.2, 0.1, -0.03)  # key frame 12 carries scans 12..15
    report = m.update(values_of(moved, [X(int(i)) for i in key_frames]))
    assert report.scans_retraced == 4 and report.rays_retraced == int(cave.valid[12:16].sum())
    assert_same_graph(m.graph, scratch(cave, se2_compose(np.repeat(moved, 4, axis=0)[:cave.n_scans], relative), m))


def test_transfer_carries_a_rays_values_by_distance_along_it():
    from slam_ogm.graph.splice import RayTable, match_rays, transfer_edge_values

    # both graphs' longest edge at 4.4 m: the same fixed-point scale, as the mapper's graphs share one
    old = graph_from_rays([[0, 1, 2, 3], [4, 5]], 8, dists=[[0.5, 1.5, 2.5, 3.5], [0.5, 4.4]])
    new = graph_from_rays([[7, 6, 5], [1, 2, 3, 4, 0]], 8, dists=[[0.6, 1.4, 2.6], [0.4, 1.6, 2.4, 3.4, 4.4]])
    a = RayTable(old, np.array([0, 1], np.int32), np.array([3, 9], np.int32))
    b = RayTable(new, np.array([1, 0], np.int32), np.array([9, 3], np.int32))
    match = match_rays(a.identity(10), b.identity(10))
    assert match.tolist() == [1, 0]
    values = np.array([10, 11, 12, 13, 20, 21], np.float32)
    out = transfer_edge_values(a, values, b, match)
    assert old.dist_scale == new.dist_scale
    assert out.tolist() == [20, 20, 21, 10, 11, 12, 13, 13]


def test_a_full_update_is_the_offline_map_of_the_spliced_graph(cave):
    keys = [X(i) for i in range(cave.n_scans)]
    m = mapper_for(cave, method="srmp", max_iters=15, update_iters=3)
    m.update(values_of(cave.poses, keys))
    moved = cave.poses.copy()
    moved[::3] += (0.1, 0.05, 0.01)
    assert m.update(values_of(moved, keys)).warm
    # moves below the re-trace tolerance: left alone by an update, re-traced by a full one
    moved[1::3, 0] += 1e-4
    assert m.update(values_of(moved, keys)).rays_retraced == 0
    report = m.update(values_of(moved, keys), full=True)
    assert not report.warm and report.scans_retraced == len(moved[1::3])
    assert_same_graph(m.graph, scratch(cave, moved, m))
    offline = run_solver(scratch(cave, moved, m), MappingConfig(method="srmp", model=PCSM, resolution=0.2,
                                                                max_iters=15))
    assert np.array_equal(m.map().labels, offline.labels) and m.map().energy == offline.energy


@pytest.fixture(scope="module")
def noisy_cave():
    from slam_ogm.sim.simulator import LaserConfig

    return simulate("cave", seconds=12, seed=3, laser=LaserConfig(noise_sigma=0.03, noise_frac=0.01), progress=False)


@pytest.mark.parametrize("shape", ["normal", "chord"])
def test_calibrate_fits_the_model_at_the_first_update_and_again_as_the_scans_grow(noisy_cave, shape, monkeypatch):
    import slam_ogm.mapping.online as mapper_module
    from slam_ogm.mapping.calibrate import calibrate
    from slam_ogm.mapping.online import CALIBRATE_GROWTH
    from slam_ogm.mapping.pipeline import grid_for
    from slam_ogm.model.sensor import SensorModel, hit_shape_fields

    scans = noisy_cave
    start = SensorModel(kind="beam", **hit_shape_fields(shape))
    few = 10
    assert scans.n_scans >= CALIBRATE_GROWTH * few
    keys = [X(i) for i in range(scans.n_scans)]
    mapper = mapper_for(scans, range(few), method="bp-max", model=start, calibrate=True, max_iters=3)

    def fit_of(part, model):  # calibrate() itself on the same scans and settings
        config = dataclasses.replace(mapper.config, usable_range=mapper.usable_range)
        return calibrate(part, grid_for(part, config), usable_range=mapper.usable_range,
                         min_chord=config.min_chord, seed=config.seed, model=model).model

    mapper.update(values_of(scans.poses[:few], keys[:few]))
    first = fit_of(scans.subset(np.arange(few)), start)
    assert mapper.config.model == first != start
    moved = scans.poses.copy()
    moved[:, 0] += 0.3
    mapper.update(values_of(moved[:few], keys[:few]))
    assert mapper.config.model == first  # too few new scans for a new fit
    for i in range(few, scans.n_scans):
        mapper.add_scan(keys[i], np.where(scans.valid[i], scans.ranges[i], np.nan), scans.angles,
                        max_range=scans.max_range)
    states = []

    def spy(graph, config, **kwargs):
        states.append(kwargs.get("init_state"))
        return run_solver(graph, config, **kwargs)

    monkeypatch.setattr(mapper_module, "run_solver", spy)
    usable_before = mapper.usable_range
    report = mapper.update(values_of(moved, keys))
    assert states[0].active_rays is None  # new energies on every ray: a local update would keep stale messages
    assert mapper.config.model == fit_of(scans.with_poses(moved), first) != first
    if shape == "chord":  # the new fit moved how far hit rays go past their readings
        assert mapper.config.model.overshoot() != first.overshoot()
    # the chord shape re-traced every scan with the new fit; the normal shape's old rays stand, unless the usable
    # range, decided again on every scan, moved
    anew = shape == "chord" or mapper.usable_range != usable_before
    assert report.scans_retraced == (scans.n_scans if anew else scans.n_scans - few)
    a, b = mapper.config.model.overshoot()
    assert mapper.graph.dist_scale == dist_scale_for(mapper.usable_range + a + b * mapper.usable_range)
    assert [r.refit for r in mapper.history] == [True, False, True]  # what online.json and the bench read
    assert_same_graph(mapper.graph, scratch(scans, moved, mapper))
    with pytest.raises(UserError, match="calibrate fits the beam model"):
        mapper_for(scans, calibrate=True)


def test_warm_bp_updates_default_to_fewer_sweeps_and_carried_messages():
    from slam_ogm.mapping.online import DEFAULT_UPDATE_ITERS

    assert OnlineMapper(MappingConfig(method="bp-max")).update_iters == 3
    # and carry a re-traced ray's messages by distance along it, which SRMP's duals are better without
    assert OnlineMapper(MappingConfig(method="bp-max")).transfer
    assert not OnlineMapper(MappingConfig(method="srmp")).transfer
    assert not OnlineMapper(MappingConfig(method="bp-max"), transfer=False).transfer
    assert OnlineMapper(MappingConfig(method="srmp")).update_iters == DEFAULT_UPDATE_ITERS == 10
    assert OnlineMapper(MappingConfig(method="bp-max"), update_iters=None).update_iters is None  # time only


@pytest.mark.parametrize("local, settle", [(True, False), (True, True), (False, False)])
def test_a_local_bp_update_sweeps_the_retraced_scans_rays(cave, monkeypatch, local, settle):
    import slam_ogm.mapping.online as mapper_module

    seen, solved = [], []

    def spy(graph, config, **kwargs):
        seen.append(kwargs.get("init_state"))
        solved.append(run_solver(graph, config, **kwargs))
        return solved[-1]

    monkeypatch.setattr(mapper_module, "run_solver", spy)
    keys = [X(i) for i in range(cave.n_scans)]
    m = mapper_for(cave, method="bp-max", local=local, settle=settle, max_iters=40)  # the cold solve settles most
    m.update(values_of(cave.poses, keys))
    moved = cave.poses.copy()
    moved[7] += (0.2, 0.1, 0.02)
    m.update(values_of(moved, keys))
    assert seen[0] is None  # the first solve is cold
    if not local:
        assert seen[1].active_rays is None
        return
    rays_of_scan = np.repeat(np.arange(m.graph.n_scans), np.diff(m.graph.scan_ptr))
    # and with settle, the rays whose messages had not settled yet (scan 7's rays lie where they lay)
    unsettled = solved[0].state.unsettled_rays
    assert 0 < unsettled.sum() < unsettled.size
    np.testing.assert_array_equal(seen[1].active_rays, (rays_of_scan == 7) | (unsettled & settle))
    # scan 7's rays were traced anew, their messages a guess: their first update is taken whole
    np.testing.assert_array_equal(seen[1].undamped_rays, rays_of_scan == 7)


@pytest.mark.parametrize("transfer", [False, True])
def test_the_state_handed_to_a_warm_bp_solve_is_that_of_its_graph(cave, monkeypatch, transfer):
    # the mapper keeps BP's beliefs through its splices (rays out subtracted, fresh ones added): what it hands
    # the solver must be what summing every edge gives, after moves, new scans and a grown grid
    import slam_ogm.mapping.online as mapper_module
    from slam_ogm.graph.parallel import cell_sums

    checked, raw = [], []

    def spy(graph, config, **kwargs):
        state = kwargs.get("init_state")
        if state is not None:
            sums = np.zeros(graph.n_cells)
            cell_sums(graph.ray_cells, state.messages, sums)
            np.testing.assert_allclose(state.beliefs, sums, rtol=1e-9, atol=1e-6)
            assert state.in_place and np.abs(sums).max() > 0
            assert state.undamped_rays is not None
            checked.append(graph.n_rays)
        result = run_solver(graph, config, **kwargs)
        raw.append(result.labels.copy())  # the mapper fills their shadows itself, from a tally it keeps
        return result

    monkeypatch.setattr(mapper_module, "run_solver", spy)
    keys = [X(i) for i in range(cave.n_scans)]
    m = OnlineMapper(MappingConfig(method="bp-max", model=PCSM, resolution=0.2, max_iters=5), transfer=transfer,
                     grow=0.5)
    half = cave.n_scans // 2
    for i in range(cave.n_scans):
        m.add_scan(keys[i], np.where(cave.valid[i], cave.ranges[i], np.nan), cave.angles, max_range=cave.max_range)
        if i + 1 in (half // 2, half, cave.n_scans):
            poses = cave.poses[:i + 1].copy()
            poses[::3] += np.multiply(len(checked) + 1, (0.15, -0.1, 0.03))  # a third of the scans moved again
            m.update(values_of(poses, keys[:i + 1]))
            # and the energy of a warm update, from ray energies carried by the splice, is its labels' energy
            assert m.map().energy == pytest.approx(energy(m.graph, m.config.model, m.map().labels), rel=1e-9)
            np.testing.assert_array_equal(m.map().labels, fill_shadows(m.graph, raw[-1]))
    assert len(checked) == 2 and any(r.grid_grown for r in m.history[1:])


def test_the_ray_energy_tables_a_splice_carries_are_those_the_graph_would_fill(cave, monkeypatch):
    from slam_ogm.model import tables
    from slam_ogm.model.sensor import SensorModel
    from slam_ogm.model.tables import graph_args

    monkeypatch.setattr(tables, "TABLE_MIN_EDGES", 0)  # tables on this small map too
    fills = []
    fill = tables._fill_tables
    monkeypatch.setattr(tables, "_fill_tables", lambda ga, n, table, free: (fills.append(table.shape[0]),
                                                                            fill(ga, n, table, free)))
    keys = [X(i) for i in range(cave.n_scans)]
    m = OnlineMapper(MappingConfig(method="bp-max", resolution=0.2, max_iters=5, model=SensorModel("beam", z_max=8.0)),
                     grow=0.5)
    half = cave.n_scans // 2
    for step, n in enumerate((half // 2, half, cave.n_scans)):
        for i in range(m.n_scans, n):
            m.add_scan(keys[i], np.where(cave.valid[i], cave.ranges[i], np.nan), cave.angles, max_range=cave.max_range)
        poses = cave.poses[:n].copy()
        poses[::3] += np.multiply(step + 1, (0.15, -0.1, 0.03))
        fills.clear()
        m.update(values_of(poses, keys[:n]))
        g = m.graph
        carried = graph_args(g, m.config.model)
        if step > 0:  # after the first update only the fresh rays' tables are filled: the others are carried
            assert fills and max(fills) < g.n_edges
        anew = RayGraph(grid=g.grid, ray_ptr=g.ray_ptr.copy(), ray_cells=g.ray_cells.copy(), ray_dist=g.ray_dist.copy(),
                        dist_scale=g.dist_scale, hit=g.hit.copy(), ray_range=g.ray_range.copy(), scan_ptr=g.scan_ptr,
                        max_range=g.max_range, ray_chord=g.ray_chord.copy(), ray_past=g.ray_past.copy(),
                        overshoot=g.overshoot)
        filled = graph_args(anew, m.config.model, tables=True)
        np.testing.assert_array_equal(carried.table, filled.table)
        np.testing.assert_array_equal(carried.table_free, filled.table_free)
    assert any(r.grid_grown for r in m.history[1:]) and len(carried.table) == g.n_edges


def test_the_workspace_changes_no_map_and_a_closure_within_its_reserve_asks_for_no_new_memory(cave):
    """Updates trace into a workspace kept from one to the next: the maps are those of a mapper that keeps
    none (reserve 0, new memory each time), and with room for the whole graph a loop closure that moves
    half the scans finds every buffer it needs ready."""
    keys = [X(i) for i in range(cave.n_scans)]
    half = cave.n_scans // 2
    mappers = {r: mapper_for(cave, method="bp-max", reserve=r, max_iters=10) for r in (0.0, 1.0)}
    for step in range(3):
        moved = cave.poses.copy()
        moved[-3:] += (0.1, 0.0, 0.0) if step == 1 else 0.0  # the newest scans, re-estimated
        if step == 2:
            moved[half:] += (0.12, -0.08, 0.02)  # the closure
        held = {k: v for k, v in mappers[1.0]._workspace._buffers.items()}
        for m in mappers.values():
            m.update(values_of(moved, keys))
        a, b = mappers[0.0].map(), mappers[1.0].map()
        assert np.array_equal(a.labels, b.labels) and a.energy == b.energy
        assert_same_graph(mappers[0.0].graph, mappers[1.0].graph)
        if step == 2:
            assert mappers[1.0].history[-1].scans_retraced >= half
            now = mappers[1.0]._workspace._buffers
            per_cell = ("transpose:cell_ptr", "transpose:at")  # they grow with the grid, which this closure grew
            assert {k: now[k] is v for k, v in held.items() if k not in per_cell} == \
                   {k: True for k in held if k not in per_cell}
            assert set(now) == set(held)
    assert not {k for k in mappers[0.0]._workspace._buffers if k.startswith(("trace", "transfer", "tables"))}
    with pytest.raises(UserError, match="reserve"):
        OnlineMapper(reserve=1.5)


def test_a_mapper_with_no_config_maps_as_run_online_does(cave, monkeypatch, tmp_path):
    """OnlineMapper() is `slam-ogm run --online`'s mapper: its config (the default method with the beam model,
    5 cm, 30 s), its model chosen and fitted to the scans as `slam-ogm map` chooses and fits it, once they are
    enough for a choice; a given config's model is used as given unless calibrate is asked for."""
    from slam_ogm.app import online_run
    from slam_ogm.mapping.online import CALIBRATE_GROWTH, CHOOSE_MIN_SCANS, online_config
    from slam_ogm.mapping.pipeline import calibrate_model, grid_for
    from slam_ogm.model.sensor import SensorModel
    from slam_ogm.solvers import DEFAULT_METHOD

    class Built(Exception):
        pass

    seen = {}

    def capture(config, **kwargs):  # the mapper online_scan_to_map builds, and no further
        seen.update(config=config, calibrate=kwargs.get("calibrate"))
        raise Built

    monkeypatch.setattr(online_run, "OnlineMapper", capture)
    with pytest.raises(Built):
        online_run.online_scan_to_map(cave, out=tmp_path / "run", progress=False)
    default = OnlineMapper()
    assert (default.config, default.calibrate) == (seen["config"], seen["calibrate"])
    assert (default.config.method, default.config.model.kind, default.calibrate) == (DEFAULT_METHOD, "beam", True)
    assert not OnlineMapper(MappingConfig(method=DEFAULT_METHOD, model=SensorModel(kind="beam"))).calibrate
    for wrong in ("false", None, 1.5):
        with pytest.raises(UserError, match="calibrate must be True, False or 'auto'"):
            OnlineMapper(calibrate=wrong)
    import slam_ogm.mapping.online as mapper_module

    fits = []

    def spy(scans, config, grid, **kwargs):  # pipeline.calibrate_model, as `slam-ogm map` calls it
        fits.append((scans, config, grid, calibrate_model(scans, config, grid, **kwargs)))
        return fits[-1][3]

    monkeypatch.setattr(mapper_module, "calibrate_model", spy)
    # its first fit, of fewer scans than a choice wants: the default beam model fitted alone
    few, n = 5, CHOOSE_MIN_SCANS
    assert n >= CALIBRATE_GROWTH * few and cave.n_scans >= n
    keys = [X(i) for i in range(n)]
    for i in range(n):
        default.add_scan(keys[i], np.where(cave.valid[i], cave.ranges[i], np.nan), cave.angles,
                         max_range=cave.max_range)
        if i + 1 == few:
            default.update(values_of(cave.poses[:few], keys[:few]))
            assert default.history[-1].refit and not default.calibration.choice
            assert default.config.model.kind == "beam" and not fits[-1][1].choose_model
    default.update(values_of(cave.poses[:n], keys))
    assert default.history[-1].refit  # the scans grew tenfold: fitted again, and the model chosen
    # as `slam-ogm map` would choose and fit it for these scans: its config (the usable range the mapper keeps), the
    # grid map would size, the scans at their poses
    scans, config, grid, fit = fits[-1]
    assert np.allclose(scans.poses, cave.poses[:n], atol=1e-12) and config.choose_model  # (through gtsam's Pose2)
    assert np.array_equal(scans.ranges[scans.valid], cave.ranges[:n][cave.valid[:n]])
    config = dataclasses.replace(online_config(), usable_range=default.usable_range)  # map's, but for that range
    ours = calibrate_model(scans, config, grid_for(scans, config))
    assert fit.model == ours.model and fit.choice == ours.choice and fit.summary() == ours.summary()
    assert fit.choice["winner"] in ("normal", "chord", "pcsm") and default.calibration is fit
    assert default.config.model == fit.model and default.config.calibration == fit.summary()
    m = default.map()  # mapped with it: its energy is that model's, its probabilities at the fit's scales
    assert m.energy == pytest.approx(energy(default.graph, fit.model, m.labels), rel=1e-9)
    assert "scale fitted on held-out scans" in m.result.info["probabilities"]


def test_an_updates_budget_is_cpu_time_not_wall_clock_time(cave, monkeypatch):
    # on a loaded machine a wall-clock budget stopped a loop closure's update sweeps short of its update_iters
    from slam_ogm.solvers import base

    keys = [X(i) for i in range(cave.n_scans)]
    moved = cave.poses.copy()
    moved[::2] += (0.15, -0.1, 0.02)  # half the scans, as a loop closure moves them

    def closure_update(**kwargs):
        m = mapper_for(cave, method="bp-max", max_iters=10, **kwargs)
        m.update(values_of(cave.poses, keys))
        with monkeypatch.context() as patch:
            patch.setattr(base.Tracer, "elapsed", lambda self: 1e9)  # hours of wall-clock time gone: a loaded machine
            m.update(values_of(moved, keys))
        return m.map().result.info

    info = closure_update(update_iters=3, update_seconds=3.0)
    assert (info["iterations"], info["stopped_by"]) == (3, "max_iters")
    info = closure_update(update_iters=50, update_seconds=1e-9)  # its CPU seconds gone: stopped at its first look
    assert (info["iterations"], info["stopped_by"]) == (2, "update_seconds (CPU)")


def test_a_mapper_saved_with_scans_added_since_its_last_update_resumes_as_if_it_never_stopped(cave, tmp_path):
    keys = [X(i) for i in range(cave.n_scans)]
    half = cave.n_scans // 2

    def mapper(resume: bool):
        m = mapper_for(cave, range(half), method="bp-max", max_iters=10)
        m.update(values_of(cave.poses[:half], keys[:half]))
        for i in range(half, cave.n_scans):  # registered, not traced yet
            m.add_scan(keys[i], np.where(cave.valid[i], cave.ranges[i], np.nan), cave.angles, max_range=cave.max_range)
        if resume:
            m.save(tmp_path / "between")
            m = OnlineMapper.load(tmp_path / "between")
        m.update(values_of(cave.poses, keys))
        return m.map()

    never, resumed = mapper(False), mapper(True)
    assert np.array_equal(never.labels, resumed.labels) and never.energy == resumed.energy


def test_a_local_bp_updates_later_sweeps_leave_out_the_rays_that_settled(cave, monkeypatch):
    # under the residual schedule (the default), as a cold solve's sweeps do; flooding sweeps every ray it spread to.
    # The energy an update reports stays its labels' energy: a ray left out is taken up again when a cell of its
    # flips, the re-traced ones (whose new edges no transpose lists) among them; and the closure's new edges are
    # sorted once, not at every sweep that leaves some of their rays out
    from slam_ogm.graph import raygraph

    keys = [X(i) for i in range(cave.n_scans)]
    nudged, moved = cave.poses.copy(), cave.poses.copy()
    nudged[3] += (0.15, -0.1, 0.02)
    moved[::2] += (0.15, -0.1, 0.02)
    sorts, sort = [], raygraph.transpose_ranges

    def counted(*args, **kwargs):
        sorts.append(1)
        return sort(*args, **kwargs)

    monkeypatch.setattr(raygraph, "transpose_ranges", counted)
    updates = {}
    for schedule in ("residual", "flood"):
        m = mapper_for(cave, method="bp-max", max_iters=10, update_iters=6)
        m.update(values_of(cave.poses, keys))
        m.config = dataclasses.replace(m.config, options={"schedule": schedule})
        m.update(values_of(nudged, keys))  # (builds the transpose that the closure's graph carries)
        sorts.clear()
        m.update(values_of(moved, keys))
        assert len(sorts) == 1 and m.graph._transpose is None
        swept = m.map().result.info["swept_edges"]
        assert m.map().energy == pytest.approx(energy(m.graph, m.config.model, m.map().labels), rel=1e-9)
        updates[schedule] = (swept, m.map().energy)
    (residual, e_residual), (flood, e_flood) = updates["residual"], updates["flood"]
    assert residual[-1] < 0.5 * residual[0] and np.all(np.diff(flood) >= 0)
    assert abs(e_residual - e_flood) <= 1e-3 * abs(e_flood)


def test_the_usable_range_is_decided_again_as_the_scans_grow():
    """A first update that sees no open space cannot tell noisy no-returns' false hits from walls (no spread to
    see) and keeps max_range; once the scans have grown USABLE_RANGE_GROWTH times the range is decided again on
    all of them, as the offline map decides it on its log, and every ray is traced to it."""
    from slam_ogm.core.scans import LaserScans
    from slam_ogm.mapping.online import USABLE_RANGE_GROWTH
    from slam_ogm.sim.simulator import LaserConfig

    sim = simulate("cave", seconds=4, seed=2, laser=LaserConfig(noise_frac=0.05, max_range=4.0), progress=False)
    ranges = np.where(sim.valid, sim.ranges, np.nan)
    first = 4
    opening = ranges[:first]
    opening[opening > 0.9 * sim.max_range] = np.nan  # the first scans see walls alone
    keys = [X(i) for i in range(sim.n_scans)]
    m = OnlineMapper(MappingConfig(method="ism", resolution=0.2, model=PCSM, choose_model=False))

    def add(lo, hi):
        for i in range(lo, hi):
            m.add_scan(keys[i], ranges[i], sim.angles, max_range=sim.max_range)
        m.update(values_of(sim.poses[:hi], keys[:hi]))

    def offline(n):
        return LaserScans(poses=sim.poses[:n], ranges=ranges[:n], angles=sim.angles,
                          max_range=sim.max_range).default_usable_range()

    add(0, first)
    assert m.usable_range == offline(first) == sim.max_range
    scale = m.graph.dist_scale
    later = USABLE_RANGE_GROWTH * first
    add(first, later - 1)
    assert m.usable_range == sim.max_range  # not yet grown enough
    add(later - 1, later)
    assert m.usable_range == offline(later) < 0.95 * sim.max_range
    assert m.graph.dist_scale < scale
    as_mapped = LaserScans(poses=sim.poses[:later], ranges=ranges[:later], angles=sim.angles, max_range=sim.max_range)
    assert_same_graph(m.graph, scratch(as_mapped, sim.poses[:later], m))
