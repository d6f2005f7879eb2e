"""The splice against a per-ray reference written apart: rays and their edge values, sorted by (rank, beam)."""

from __future__ import annotations

import numpy as np

from slam_ogm.core.grid import GridSpec
from slam_ogm.graph.raygraph import RayGraph
from slam_ogm.graph.splice import RayTable, grid_offset, shift_cell_values, shift_cells, splice

GRID = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(10, 10))


def random_table(rng, ids) -> RayTable:
    lengths = rng.integers(1, 6, len(ids))
    ptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    graph = RayGraph(grid=GRID, ray_ptr=ptr, ray_cells=rng.integers(0, 100, ptr[-1]).astype(np.int32),
                     ray_dist=rng.integers(0, 60000, ptr[-1]).astype(np.uint16), dist_scale=1.0,
                     hit=rng.random(len(ids)) < 0.5, ray_range=rng.random(len(ids)).astype(np.float32),
                     scan_ptr=np.zeros(1, np.int64))
    return RayTable(graph, np.array([i[0] for i in ids], np.int32), np.array([i[1] for i in ids], np.int32))


def reference_rays(kept, kept_values, keep, fresh, fresh_values, rank, n_beams):
    """(order key, cells, values, hit) of every ray a splice must hold, sorted, each a copy."""
    reference = []
    for source, values, rays in ((kept, kept_values, np.flatnonzero(keep)),
                                 (fresh, fresh_values, range(fresh.graph.n_rays))):
        for j in rays:
            a, b = source.graph.ray_ptr[j], source.graph.ray_ptr[j + 1]
            reference.append((rank[source.slot[j]] * n_beams + source.beam[j], source.graph.ray_cells[a:b].copy(),
                              values[a:b].copy(), bool(source.graph.hit[j])))
    reference.sort(key=lambda r: r[0])
    return reference


def assert_holds(table, edges, reference):
    assert np.array_equal(table.graph.ray_cells, np.concatenate([r[1] for r in reference]))
    assert np.array_equal(edges["x"], np.concatenate([r[2] for r in reference]))
    assert table.graph.hit.tolist() == [r[3] for r in reference]
    assert np.array_equal(np.diff(table.graph.ray_ptr), [len(r[1]) for r in reference])


def test_splice_keeps_unmoved_rays_adds_fresh_ones_in_rank_order_with_their_edge_values():
    rng = np.random.default_rng(0)
    n_scans, n_beams = 6, 4
    for _ in range(40):
        kept = random_table(rng, [(s, b) for s in range(n_scans) for b in range(n_beams) if rng.random() < 0.8])
        moved = rng.random(n_scans) < 0.4
        fresh = random_table(rng, [(s, b) for s in np.flatnonzero(moved) for b in range(n_beams) if rng.random() < 0.8])
        rank = rng.permutation(n_scans)
        kept_x = {"x": rng.random(kept.graph.n_edges).astype(np.float32)}
        fresh_x = {"x": rng.random(fresh.graph.n_edges).astype(np.float32)}
        reference = reference_rays(kept, kept_x["x"], ~moved[kept.slot], fresh, fresh_x["x"], rank, n_beams)
        table, edges, _ = splice(kept, ~moved[kept.slot], fresh, rank, n_beams, kept_x, fresh_x)
        assert_holds(table, edges, reference)


def test_splices_in_a_row_rewrite_only_what_follows_the_first_change_in_their_buffers():
    """An online run's pattern: new scans appended, recent ones moved, now and then an old one. Each splice
    must hold what a splice from scratch holds, reuse its buffers while they have room (so the rays before
    the first change were not moved), sign its cells without reading them all, and find the rays
    through a cell from the last graph's transpose and a sort of its own new edges."""
    from slam_ogm.model.factors import edge_signature

    rng = np.random.default_rng(1)
    n_beams = 3
    table = RayTable(random_table(rng, []).graph, np.zeros(0, np.int32), np.zeros(0, np.int32))
    values = {"x": np.zeros(0, np.float32)}
    n_scans, reused, carried = 0, 0, 0
    for step in range(60):
        new = int(rng.integers(0, 4))
        n_scans += new
        moved = np.zeros(n_scans, dtype=bool)
        moved[n_scans - new:] = True
        moved[max(0, n_scans - new - 3):n_scans - new] = rng.random(min(3, n_scans - new)) < 0.5
        if step % 7 == 6:
            moved[rng.integers(0, n_scans)] = True  # a loop closure moves an old scan
        fresh = random_table(rng, [(s, b) for s in np.flatnonzero(moved) for b in range(n_beams) if rng.random() < 0.9])
        fresh_x = {"x": rng.random(fresh.graph.n_edges).astype(np.float32)}
        rank = np.arange(n_scans)
        keep = ~moved[table.slot]
        reference = reference_rays(table, values["x"], keep, fresh, fresh_x["x"], rank, n_beams)
        before = table.buffers.get("ray_cells")
        if step % 5 == 4:
            table.graph._ray_hash = None  # as after the grid grew: the splice must hash the cells it is about to move
        table, values, _ = splice(table, keep, fresh, rank, n_beams, values, fresh_x)
        assert_holds(table, values, reference)
        reused += before is not None and np.shares_memory(table.graph.ray_cells, before)
        g = table.graph  # signed from the hashes the splice carried, as a graph signed from scratch is
        anew = RayGraph(grid=g.grid, ray_ptr=g.ray_ptr.copy(), ray_cells=g.ray_cells.copy(), ray_dist=g.ray_dist,
                        dist_scale=g.dist_scale, hit=g.hit, ray_range=g.ray_range, scan_ptr=g.scan_ptr)
        assert edge_signature(g) == edge_signature(anew)
        cells = rng.integers(0, GRID.n_cells, 5)
        marks = np.zeros(table.graph.n_rays, dtype=np.uint8)
        table.graph.rays_through(cells, marks)  # from the transpose carried from the last graph, where it can
        carried += table.graph._transpose is None
        through = [f for f in range(table.graph.n_rays)
                   if np.isin(table.graph.ray_cells[table.graph.ray_ptr[f]:table.graph.ray_ptr[f + 1]], cells).any()]
        assert np.flatnonzero(marks).tolist() == through
    assert reused > 30 and carried > 10


def test_cells_and_cell_values_move_by_the_grid_offset():
    grown = GridSpec(origin=(-3.0, -2.0), resolution=1.0, shape=(15, 14))
    assert grid_offset(GRID, grown) == (3, 2)
    cells = np.array([0, 9, 10 * 9 + 5], dtype=np.int32)  # (0, 0), (0, 9), (9, 5) as (row, column)
    assert shift_cells(cells, GRID, grown).tolist() == [2 * 14 + 3, 2 * 14 + 12, 11 * 14 + 8]
    values = np.arange(100.0)
    placed = shift_cell_values(values, GRID, grown).reshape(15, 14)
    assert placed[2, 3] == 0 and placed[11, 8] == 95 and placed.sum() == values.sum()


def test_runs_moved_within_one_buffer_land_as_copied_from_the_original():
    from slam_ogm.graph.splice import _move_runs

    rng = np.random.default_rng(2)
    for _ in range(200):
        n = int(rng.integers(1, 8))
        lengths = rng.integers(1, 6, n)
        src = np.cumsum(rng.integers(0, 4, n)) + np.concatenate([[0], np.cumsum(lengths)[:-1]])  # in order, apart
        dst = np.cumsum(rng.integers(0, 4, n)) + np.concatenate([[0], np.cumsum(lengths)[:-1]])
        original = rng.integers(0, 1000, int(max(src[-1], dst[-1]) + lengths[-1] + 3)).astype(np.int32)
        buf = original.copy()
        _move_runs(buf, buf, src, dst, lengths)
        for s, d, k in zip(src, dst, lengths):
            assert np.array_equal(buf[d:d + k], original[s:s + k])


def test_rays_through_a_closures_graph_sorts_only_the_new_edges_of_rays_not_yet_marked():
    """A loop closure re-traces half the rays: more new edges than the carried transpose lets be sorted beside it.
    Asked with those rays marked (as BP and the shadows ask), the rays through the cells are found from the
    carried transpose and a sort of the new edges of the rays not marked, without the whole transpose; asked with
    other marks, the same rays are found."""
    rng = np.random.default_rng(3)
    n_scans, n_beams = 40, 4
    kept = random_table(rng, [(s, b) for s in range(n_scans) for b in range(n_beams)])
    kept.graph.transpose()
    moved = np.zeros(n_scans, dtype=bool)
    moved[rng.permutation(n_scans)[:n_scans // 2]] = True
    fresh = random_table(rng, [(s, b) for s in np.flatnonzero(moved) for b in range(n_beams)])
    table, _, _ = splice(kept, ~moved[kept.slot], fresh, np.arange(n_scans), n_beams, {}, {})
    g = table.graph
    retraced = moved[table.slot]
    assert g._transpose_carried is not None and retraced.mean() > 0.4

    def through(cells, marks):
        out = marks.copy()
        for f in range(g.n_rays):
            out[f] |= np.isin(g.ray_cells[g.ray_ptr[f]:g.ray_ptr[f + 1]], cells).any()
        return out

    for share_marked in (1.0, 0.9):  # every re-traced ray marked, or all but a few
        g._transpose_rest = None
        start = (retraced & (rng.random(g.n_rays) < share_marked)).astype(np.uint8)
        for _ in range(3):  # later calls reuse what the first one sorted, marks growing as BP's do
            cells = rng.integers(0, GRID.n_cells, 3)
            marks = start.copy()
            g.rays_through(cells, marks)
            assert np.array_equal(marks, through(cells, start))
            start = marks
        assert g._transpose is None  # the whole transpose was not built
    cells = rng.integers(0, GRID.n_cells, 3)
    marks = np.zeros(g.n_rays, dtype=np.uint8)  # marks that leave out rays the sort left out
    g.rays_through(cells, marks)
    assert np.array_equal(marks, through(cells, np.zeros_like(marks)))


def test_transfer_takes_each_new_edge_the_value_of_the_old_edge_a_walk_along_the_old_ray_stops_at():
    """The rule, edge by edge in Python: from the last old edge taken, step on while the next one's distance
    is as near the new edge's (so of equally near edges the farther one); distances with many ties, rays
    without a namesake (zeros) and namesakes longer and shorter than the new rays."""
    from slam_ogm.graph.splice import transfer_edge_values
    from slam_ogm.graph.tinygraph import graph_from_rays

    rng = np.random.default_rng(5)

    def rays(n):
        lengths = rng.integers(1, 9, n)
        cells = [list(rng.integers(0, 30, k)) for k in lengths]
        dists = [sorted(rng.integers(1, 12, k) / 4.0) for k in lengths]  # quarter steps: ties between the graphs
        return cells, [d + [12.0] if i == 0 else d for i, d in enumerate(dists)]  # one scale for both graphs

    (old_cells, old_dists), (new_cells, new_dists) = rays(60), rays(50)
    old_cells[0].append(0)
    new_cells[0].append(0)
    old = graph_from_rays(old_cells, 30, dists=old_dists)
    new = graph_from_rays(new_cells, 30, dists=new_dists)
    match = rng.integers(-1, 60, 50).astype(np.int64)
    values = rng.standard_normal(old.n_edges).astype(np.float32)
    out = transfer_edge_values(RayTable(old, np.zeros(60, np.int32), np.arange(60, dtype=np.int32)), values,
                               RayTable(new, np.zeros(50, np.int32), np.arange(50, dtype=np.int32)), match)
    want = np.zeros(new.n_edges, np.float32)
    for f, j in enumerate(match):
        if j < 0:
            continue
        p, last = int(old.ray_ptr[j]), int(old.ray_ptr[j + 1]) - 1
        for e in range(new.ray_ptr[f], new.ray_ptr[f + 1]):
            d = int(new.ray_dist[e])
            while p < last and abs(int(old.ray_dist[p + 1]) - d) <= abs(int(old.ray_dist[p]) - d):
                p += 1
            want[e] = values[p]
    assert old.dist_scale == new.dist_scale
    assert np.array_equal(out, want)


def test_transfer_between_two_distance_scales_matches_distances_in_metres():
    """An online mapper that decides its usable range (or overshoot) anew traces on another distance scale: the
    same rays, their distances in other units, must carry every edge's value to itself."""
    from slam_ogm.graph.splice import transfer_edge_values
    from slam_ogm.graph.tinygraph import graph_from_rays

    rng = np.random.default_rng(8)
    cells = [list(rng.integers(0, 30, 6)) for _ in range(40)]
    dists = [list(np.arange(1, 7) * 0.5) for _ in range(40)]
    old = graph_from_rays(cells, 30, dists=dists)
    new = graph_from_rays(cells + [[0]], 30, dists=dists + [[10.0]])  # a longer ray: another scale
    assert new.dist_scale > 2 * old.dist_scale
    values = rng.standard_normal(old.n_edges).astype(np.float32)
    match = np.append(np.arange(40), -1).astype(np.int64)
    out = transfer_edge_values(RayTable(old, np.zeros(40, np.int32), np.arange(40, dtype=np.int32)), values,
                               RayTable(new, np.zeros(41, np.int32), np.arange(41, dtype=np.int32)), match)
    assert np.array_equal(out[:-1], values) and out[-1] == 0.0
