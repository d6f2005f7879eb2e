"""Ray traversal against a brute-force oracle: sample each segment densely."""

import re

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.graph.tracing import trace_rays

SAMPLES = 20001


def scans_from_rays(starts, angles, ranges, max_range=10.0):
    """One scan per ray, so every ray has its own pose."""
    starts = np.asarray(starts, float)
    poses = np.column_stack([starts, angles])
    return LaserScans(poses=poses, ranges=np.asarray(ranges, np.float32)[:, None], angles=np.zeros(1),
                      max_range=max_range)


def sampled_cells(grid, x0, y0, x1, y1):
    """Cells met by dense samples of the segment, in order of first visit, with (t_min, t_max)."""
    t = np.linspace(0.0, 1.0, SAMPLES)
    x = x0 + t * (x1 - x0)
    y = y0 + t * (y1 - y0)
    iy, ix = grid.world_to_cell(np.column_stack([x, y]))
    inside = grid.contains(iy, ix)
    flat = grid.flat_index(iy, ix)[inside]
    tt = t[inside]
    order, first = np.unique(flat, return_index=True)
    seq = flat[np.sort(first)]
    span = {int(c): (tt[flat == c].min(), tt[flat == c].max()) for c in order}
    return list(map(int, seq)), span


def segment_box_distance(grid, cell, x0, y0, x1, y1):
    """Exact distance between a segment and a cell's closed box (0 if they meet)."""
    iy, ix = divmod(cell, grid.nx)
    bx0 = grid.origin[0] + ix * grid.resolution
    by0 = grid.origin[1] + iy * grid.resolution
    bx1, by1 = bx0 + grid.resolution, by0 + grid.resolution

    def point_box(px, py):
        return np.hypot(max(bx0 - px, 0, px - bx1), max(by0 - py, 0, py - by1))

    def point_segment(px, py):
        dx, dy = x1 - x0, y1 - y0
        t = np.clip(((px - x0) * dx + (py - y0) * dy) / (dx * dx + dy * dy), 0, 1)
        return np.hypot(x0 + t * dx - px, y0 + t * dy - py)

    # a segment meeting a convex box either crosses its boundary or ends inside; otherwise the
    # closest pair involves an end point of the segment or a corner of the box
    d = min(point_box(x0, y0), point_box(x1, y1),
            *(point_segment(cx, cy) for cx in (bx0, bx1) for cy in (by0, by1)))
    return float(d)


def check_ray(graph, f, grid, x0, y0, x1, y1, length):
    cells = list(map(int, graph.ray_cells[graph.ray_ptr[f]:graph.ray_ptr[f + 1]]))
    want, span = sampled_cells(grid, x0, y0, x1, y1)
    assert set(want) <= set(cells), "traversal missed a cell the segment passes through"
    for extra in set(cells) - set(want):
        # only at an exact corner crossing may the walk pick one of the two corner cells
        assert segment_box_distance(grid, extra, x0, y0, x1, y1) < 1e-6
    assert [c for c in cells if c in span] == want, "cells out of order"
    for a, b in zip(cells, cells[1:]):
        (ay, ax), (by, bx) = divmod(a, grid.nx), divmod(b, grid.nx)
        assert abs(ay - by) + abs(ax - bx) == 1, "consecutive cells must share a side"
    dist = graph.edge_distance()[graph.ray_ptr[f]:graph.ray_ptr[f + 1]]
    assert np.all(np.diff(dist) >= -1e-3)
    chords = graph.ray_chord[graph.ray_ptr[f]:graph.ray_ptr[f + 1]] * grid.resolution * np.sqrt(2.0) / 255.0
    for c, d, chord in zip(cells, dist, chords):
        if c in span:
            lo, hi = span[c]
            assert abs(d - 0.5 * (lo + hi) * length) <= 2.0 / SAMPLES * length + length / 65534 + 1e-4
            # the chord: the length of the segment inside the cell (dense samples, and half a unit of rounding)
            assert abs(chord - (hi - lo) * length) <= 2.0 / SAMPLES * length + grid.resolution * np.sqrt(2) / 510 + 1e-9


@pytest.fixture
def grid():
    return GridSpec(origin=(-1.0, -2.0), resolution=0.25, shape=(24, 20))  # x in [-1, 4], y in [-2, 4]


def test_random_rays_match_dense_sampling(grid):
    rng = np.random.default_rng(1)
    n = 60
    starts = np.column_stack([rng.uniform(-0.9, 3.9, n), rng.uniform(-1.9, 3.9, n)])
    angles = rng.uniform(-np.pi, np.pi, n)
    ranges = rng.uniform(0.01, 3.0, n)
    g = trace_rays(scans_from_rays(starts, angles, ranges), grid)
    for f in range(n):
        x1 = starts[f, 0] + ranges[f] * np.cos(angles[f])
        y1 = starts[f, 1] + ranges[f] * np.sin(angles[f])
        inside = -1 < x1 < 4 and -2 < y1 < 4
        check_ray(g, f, grid, starts[f, 0], starts[f, 1], *clip(grid, starts[f], x1, y1), ranges[f] * clip_frac(
            grid, starts[f], x1, y1))
        assert g.hit[f] == inside


def clip_frac(grid, s, x1, y1):
    xmin, xmax, ymin, ymax = grid.extent
    t = np.linspace(0, 1, 400001)
    x = s[0] + t * (x1 - s[0])
    y = s[1] + t * (y1 - s[1])
    ok = (x >= xmin) & (x < xmax) & (y >= ymin) & (y < ymax)
    return float(t[ok].max())


def clip(grid, s, x1, y1):
    fr = clip_frac(grid, s, x1, y1)
    return s[0] + fr * (x1 - s[0]), s[1] + fr * (y1 - s[1])


@pytest.mark.parametrize("angle", [0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 4, 3 * np.pi / 4, -np.pi / 4])
def test_axis_parallel_and_diagonal_rays(grid, angle):
    # start exactly on a cell corner so diagonal rays cross through lattice points
    start = np.array([[0.5, 0.5]])
    g = trace_rays(scans_from_rays(start, [angle], [1.3]), grid)
    x1, y1 = 0.5 + 1.3 * np.cos(angle), 0.5 + 1.3 * np.sin(angle)
    check_ray(g, 0, grid, 0.5, 0.5, x1, y1, 1.3)
    n = g.ray_ptr[1] - g.ray_ptr[0]
    iy0, ix0 = grid.world_to_cell(np.array([0.5, 0.5]))
    iy1, ix1 = grid.world_to_cell(np.array([x1, y1]))
    assert n == abs(ix1 - ix0) + abs(iy1 - iy0) + 1
    assert g.last_cells[0] == grid.flat_index(iy1, ix1)


def test_ray_leaving_the_grid_is_clipped_and_not_a_hit(grid):
    g = trace_rays(scans_from_rays([[3.5, 0.0]], [0.0], [5.0]), grid)
    cells = g.ray_cells[g.ray_ptr[0]:g.ray_ptr[1]]
    assert not g.hit[0]
    assert np.all(cells // grid.nx == grid.world_to_cell(np.array([3.5, 0.0]))[0])
    assert cells[-1] % grid.nx == grid.nx - 1


def test_sensor_outside_grid(grid):
    # starts left of the grid, enters it, ends inside: distances still count from the sensor
    g = trace_rays(scans_from_rays([[-3.0, 0.1]], [0.0], [4.0]), grid)
    assert g.hit[0]
    d = g.edge_distance()[: g.ray_ptr[1]]
    assert d[0] == pytest.approx(2.0 + 0.125, abs=1e-3)
    check_ray(g, 0, grid, -3.0, 0.1, 1.0, 0.1, 4.0)


def test_no_return_rays_traced_to_usable_range(grid):
    s = scans_from_rays([[0.0, 0.0], [0.0, 0.0]], [0.0, np.pi / 2], [10.0, 1.0], max_range=10.0)
    g = trace_rays(s, grid, usable_range=2.0)
    assert list(g.hit) == [False, True]
    assert g.ray_range[0] == pytest.approx(2.0)
    cells = g.ray_cells[g.ray_ptr[0]:g.ray_ptr[1]]
    assert len(cells) == 9  # x from 0 to 2 m at 0.25 m: cells 4..12
    # a hit farther than the usable range is not trusted as a hit
    g2 = trace_rays(s, grid, usable_range=0.5)
    assert not g2.hit.any()


def test_transpose_is_exact(grid):
    rng = np.random.default_rng(3)
    n = 200
    starts = np.column_stack([rng.uniform(0, 3, n), rng.uniform(0, 3, n)])
    g = trace_rays(scans_from_rays(starts, rng.uniform(-3, 3, n), rng.uniform(0.1, 2, n)), grid)
    ptr, edges = g.transpose()
    for c in range(grid.n_cells):
        e = edges[ptr[c]:ptr[c + 1]]
        assert np.all(g.ray_cells[e] == c)
        assert np.all(np.diff(e) > 0)
    assert ptr[-1] == g.n_edges
    assert np.array_equal(g.observed, np.bincount(g.ray_cells, minlength=grid.n_cells) > 0)


def test_transpose_of_edge_ranges_is_a_stable_sort_on_any_number_of_parts():
    from slam_ogm.graph.raygraph import _transpose_ranges

    rng = np.random.default_rng(5)
    n_cells = 50
    ray_cells = rng.integers(0, n_cells, 3000).astype(np.int32)
    for starts, ends in (([0], [3000]), ([5, 100, 1000, 2999], [90, 100, 2500, 3000]), ([], [])):
        starts, ends = np.array(starts, np.int64), np.array(ends, np.int64)
        edges = np.concatenate([np.arange(a, b) for a, b in zip(starts, ends)] + [np.zeros(0, np.int64)])
        want_edges = edges[np.argsort(ray_cells[edges], kind="stable")]  # by cell, each cell's in edge order
        want_ptr = np.concatenate([[0], np.cumsum(np.bincount(ray_cells[edges], minlength=n_cells))])
        for n_parts in (1, 2, 3, 8):
            cell_ptr = np.full(n_cells + 1, -5, dtype=np.int64)  # whatever a workspace buffer held
            cell_edges = np.full(edges.shape[0], -5, dtype=np.int32)
            _transpose_ranges(ray_cells, starts, ends, cell_ptr, cell_edges, np.full((n_parts, n_cells), 9, np.int32))
            assert np.array_equal(cell_ptr, want_ptr) and np.array_equal(cell_edges, want_edges), n_parts


def test_a_trace_in_a_workspace_is_the_trace_without_one_in_memory_used_again():
    from slam_ogm.core.workspace import Workspace

    grid = GridSpec(origin=(0.0, 0.0), resolution=0.1, shape=(40, 40))
    rng = np.random.default_rng(8)
    ws = Workspace()
    graphs = []
    for n in (300, 200):  # the second fits in what the first asked for
        starts = np.column_stack([rng.uniform(0.5, 3.5, n), rng.uniform(0.5, 3.5, n)])
        scans = scans_from_rays(starts, rng.uniform(-3, 3, n), rng.uniform(0.0, 3.0, n), max_range=2.5)
        alone = trace_rays(scans, grid, min_chord=0.5, overshoot=(0.1, 0.0))
        g = trace_rays(scans, grid, min_chord=0.5, overshoot=(0.1, 0.0), workspace=ws)
        for name in ("ray_ptr", "ray_cells", "ray_dist", "ray_chord", "ray_past", "hit", "ray_range", "scan_ptr"):
            assert np.array_equal(getattr(g, name), getattr(alone, name)), name
        graphs.append(g)
    assert all(np.shares_memory(getattr(graphs[0], k), getattr(graphs[1], k)) for k in ("ray_cells", "ray_dist", "hit"))


def test_invalid_readings_are_dropped_and_counted():
    s = LaserScans(poses=np.zeros((2, 3)), ranges=np.array([[1.0, np.nan, -1.0], [np.inf, 2.0, 0.5]]),
                   angles=np.array([-0.1, 0.0, 0.1]), max_range=5.0)
    assert s.n_dropped == 3
    assert s.n_rays == 3
    g = trace_rays(s, GridSpec.from_scans(s, 0.1))
    assert g.n_rays == 3


def test_bad_scans_raise_clear_errors():
    with pytest.raises(UserError, match="empty"):
        LaserScans(poses=np.zeros((0, 3)), ranges=np.zeros((0, 5)), angles=np.zeros(5), max_range=5.0)
    with pytest.raises(UserError, match="poses must have shape"):
        LaserScans(poses=np.zeros((3, 2)), ranges=np.zeros((3, 5)), angles=np.zeros(5), max_range=5.0)
    with pytest.raises(UserError, match="angles"):
        LaserScans(poses=np.zeros((3, 3)), ranges=np.zeros((3, 5)), angles=np.zeros(4), max_range=5.0)
    with pytest.raises(UserError, match="not finite"):
        LaserScans(poses=np.full((1, 3), np.nan), ranges=np.zeros((1, 5)), angles=np.zeros(5), max_range=5.0)


def test_absurd_grid_refused():
    with pytest.raises(UserError, match="exceeds the limit"):
        GridSpec.from_bounds(0, 0, 1000, 1000, 0.01)
    with pytest.raises(UserError, match="resolution"):
        GridSpec.from_bounds(0, 0, 10, 10, 0.0)
    g = GridSpec.from_bounds(0, 0, 10, 10, 0.1, max_cells=10_000)
    assert g.shape == (100, 100)


@pytest.mark.parametrize("min_chord", [0.3, 0.5, 1.0])
def test_min_chord_drops_corner_crossings_but_never_the_end_cell(grid, min_chord):
    rng = np.random.default_rng(5)
    n = 40
    starts = np.column_stack([rng.uniform(-0.9, 3.9, n), rng.uniform(-1.9, 3.9, n)])
    angles = rng.uniform(-np.pi, np.pi, n)
    ranges = rng.uniform(0.3, 3.0, n)
    scans = scans_from_rays(starts, angles, ranges)
    full = trace_rays(scans, grid)
    thin = trace_rays(scans, grid, min_chord=min_chord)
    assert thin.n_rays == full.n_rays and thin.n_edges < full.n_edges
    np.testing.assert_array_equal(thin.hit, full.hit)
    dropped = 0
    for f in range(n):
        cells = full.ray_cells[full.ray_ptr[f]:full.ray_ptr[f + 1]]
        dist = full.ray_dist[full.ray_ptr[f]:full.ray_ptr[f + 1]]
        x1 = starts[f, 0] + ranges[f] * np.cos(angles[f])
        y1 = starts[f, 1] + ranges[f] * np.sin(angles[f])
        _, span = sampled_cells(grid, starts[f, 0], starts[f, 1], *clip(grid, starts[f], x1, y1))
        length = ranges[f] * clip_frac(grid, starts[f], x1, y1)
        chord = np.array([(span[c][1] - span[c][0]) * length / grid.resolution if c in span else 0.0
                          for c in cells])
        # sampling resolves a chord to 2 samples; crossings that close to the threshold are left out of the check
        sure = np.abs(chord - min_chord) > 3 * length / SAMPLES / grid.resolution
        keep = chord >= min_chord
        keep[-1] = True
        got = thin.ray_cells[thin.ray_ptr[f]:thin.ray_ptr[f + 1]]
        got_dist = thin.ray_dist[thin.ray_ptr[f]:thin.ray_ptr[f + 1]]
        assert got[-1] == cells[-1], "the cell a ray ends in is always kept"
        assert set(cells[keep & sure]) <= set(got) and not (set(cells[~keep & sure]) & set(got))
        # what is kept keeps its order and its distance
        idx = [int(np.flatnonzero(cells == c)[0]) for c in got]
        assert idx == sorted(idx)
        np.testing.assert_array_equal(got_dist, dist[idx])
        dropped += len(cells) - len(got)
    assert dropped > 0


def test_refused_grid_names_a_resolution_that_fits():
    with pytest.raises(UserError, match=r"--resolution (\S+) would fit") as err:
        GridSpec.from_bounds(0, 0, 1000, 1000, 0.05)
    fit = float(re.search(r"--resolution (\S+) would fit", str(err.value)).group(1))
    assert GridSpec.from_bounds(0, 0, 1000, 1000, fit).n_cells <= 50_000_000
    assert "\n" not in str(err.value)


def test_stray_long_hits_do_not_stretch_the_grid():
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.5, 4.0, (400, 90))
    ranges[5, 3] = ranges[17, 40] = 70.0  # two hits through a window
    s = LaserScans(poses=np.zeros((400, 3)), ranges=ranges, angles=np.linspace(-np.pi, np.pi, 90, endpoint=False),
                   max_range=80.0)
    assert s.default_usable_range() == pytest.approx(5.0, abs=0.1)
    g = GridSpec.from_scans(s, 0.1)
    assert g.nx * g.resolution < 11 and g.ny * g.resolution < 11
    assert GridSpec.from_scans(s, 0.1, usable_range=80.0).nx < 120  # trimmed even when usable


def test_noise_scattered_no_returns_are_not_trusted_as_walls():
    """Stage's lasernoise reads a no-return as max_range x N(1, 0.05): the simulator's spread is the oracle."""
    from slam_ogm.sim.simulator import LaserConfig, simulate

    # a 4 m laser, so that the built-in cave gives it no-returns
    scans = simulate("cave", seconds=20, seed=2, laser=LaserConfig(noise_frac=0.05, max_range=4.0), progress=False)
    assert scans.no_return_spread() == pytest.approx(0.05 * scans.max_range, rel=0.1)
    assert scans.default_usable_range() == pytest.approx(scans.max_range * (1 - 2 * 0.05), rel=0.02)
    from slam_ogm.mapping.config import MappingConfig
    from slam_ogm.mapping.pipeline import noisy_no_returns_note

    assert f"hits beyond {scans.default_usable_range():.2f} m" in noisy_no_returns_note(scans, MappingConfig())
    assert noisy_no_returns_note(scans, MappingConfig(usable_range=3.9)) is None  # the user's choice stands
    exact = simulate("cave", seconds=20, seed=2, laser=LaserConfig(noise_sigma=0.02, max_range=4.0), progress=False)
    assert (exact.ranges >= exact.max_range).sum() > 1000  # no-returns, read exactly at max_range
    assert exact.no_return_spread() == 0.0 and exact.default_usable_range() == exact.max_range
    assert noisy_no_returns_note(exact, MappingConfig()) is None


def test_a_no_return_code_beyond_max_range_is_no_noise():
    """A SICK logged with max_range 50 reads its no-returns at 81.91, and a few at 81.83 (as csail and
    freiburg-101 do): codes, not a spread."""
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.5, 20.0, (400, 180))
    ranges[rng.random(ranges.shape) < 0.05] = 81.91
    ranges[0, :5] = 81.83
    s = LaserScans(poses=np.zeros((400, 3)), ranges=ranges, angles=np.linspace(-np.pi / 2, np.pi / 2, 180),
                   max_range=50.0)
    assert s.no_return_spread() == 0.0
    assert s.default_usable_range() == pytest.approx(25.0, abs=0.1)


def test_tracing_is_the_same_on_one_thread_and_on_all(monkeypatch):
    import numba

    from slam_ogm.graph import tracing

    rng = np.random.default_rng(4)
    s = LaserScans(poses=np.column_stack([rng.uniform(2, 8, 300), rng.uniform(2, 8, 300), rng.uniform(-3, 3, 300)]),
                   ranges=rng.uniform(0.2, 6.0, (300, 91)), angles=np.linspace(-np.pi / 2, np.pi / 2, 91),
                   max_range=5.0)
    grid = GridSpec.from_bounds(0, 0, 10, 10, 0.05)
    serial = trace_rays(s, grid, min_chord=0.5)  # dropped crossings: the blocks' gaps are closed
    assert serial.n_edges < tracing.PARALLEL_EDGES  # so `serial` took the one-core walk
    before = numba.get_num_threads()
    try:  # the parallel walk, on all threads and on one
        both = trace_rays(s, grid, min_chord=0.5, parallel=True)
        numba.set_num_threads(1)
        one = trace_rays(s, grid, min_chord=0.5, parallel=True)
    finally:
        numba.set_num_threads(before)
    monkeypatch.setattr(tracing, "_walk_blocks", lambda: 7)  # more blocks than threads: six gaps to close
    many = trace_rays(s, grid, min_chord=0.5, parallel=True)
    assert serial.n_edges < trace_rays(s, grid).n_edges  # some crossings were dropped
    for name in ("ray_ptr", "ray_cells", "ray_dist", "ray_chord", "ray_past", "hit", "ray_range", "scan_ptr"):
        for parallel in (one, many):
            np.testing.assert_array_equal(getattr(parallel, name), getattr(both, name))
        np.testing.assert_array_equal(getattr(serial, name), getattr(both, name))


def test_hit_rays_traced_past_their_readings(grid):
    """overshoot (a, b): a hit ray's cells are those of the segment to r + a + b r (dense sampling), its range
    is still r, its reading's cell is `free_ends`' edge, and the cells only the overshoot reaches are not
    counted as observed. No-return rays are traced as before."""
    rng = np.random.default_rng(4)
    n = 60
    starts = np.column_stack([rng.uniform(-0.9, 3.9, n), rng.uniform(-1.9, 3.9, n)])
    angles = rng.uniform(-np.pi, np.pi, n)
    ranges = rng.uniform(0.3, 3.0, n)
    ranges[:5] = 10.0  # no return
    a, b = 0.2, 0.1
    scans = scans_from_rays(starts, angles, ranges)
    g = trace_rays(scans, grid, overshoot=(a, b), usable_range=2.0)
    plain = trace_rays(scans, grid, usable_range=2.0)
    assert g.past_readings and not plain.past_readings
    np.testing.assert_array_equal(g.ray_range, plain.ray_range)
    ends = g.free_ends()
    for f in range(n):
        hit = ranges[f] <= 2.0  # farther hits count as no return at this usable range
        traced = ranges[f] + a + b * ranges[f] if hit else 2.0
        x1 = starts[f, 0] + traced * np.cos(angles[f])
        y1 = starts[f, 1] + traced * np.sin(angles[f])
        check_ray(g, f, grid, starts[f, 0], starts[f, 1], *clip(grid, starts[f], x1, y1),
                  traced * clip_frac(grid, starts[f], x1, y1))
        zx, zy = starts[f, 0] + ranges[f] * np.cos(angles[f]), starts[f, 1] + ranges[f] * np.sin(angles[f])
        inside = -1 < zx < 4 and -2 < zy < 4
        assert g.hit[f] == (hit and inside)  # the reading, not the overshoot's end, decides
        if g.hit[f]:
            iy, ix = grid.world_to_cell(np.array([[zx, zy]]))
            assert g.ray_cells[ends[f]] == grid.flat_index(iy, ix)[0]
    np.testing.assert_array_equal(g.observed, plain.observed)
    assert g.n_edges > plain.n_edges


@pytest.mark.parametrize("overshoot", [(0.0, 0.0), (0.05, 0.02)])
def test_a_graph_of_some_scans_is_those_scans_traced_alone(overshoot):
    from slam_ogm.sim.simulator import simulate

    scans = simulate("cave", seconds=4, seed=2, progress=False)
    grid = GridSpec.from_scans(scans, 0.2)
    graph = trace_rays(scans, grid, overshoot=overshoot)
    picked = np.arange(1, scans.n_scans, 3)
    part, alone = graph.of_scans(picked), trace_rays(scans.subset(picked), grid, overshoot=overshoot)
    for name in ("ray_ptr", "ray_cells", "ray_chord", "hit", "ray_range", "ray_past", "scan_ptr"):
        np.testing.assert_array_equal(getattr(part, name), getattr(alone, name), err_msg=name)
    np.testing.assert_allclose(part.edge_distance(), alone.edge_distance(), atol=2 * graph.dist_scale)
    assert part.overshoot == alone.overshoot and part.grid == alone.grid and part.n_rays < graph.n_rays / 2
