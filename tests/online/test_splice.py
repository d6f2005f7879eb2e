"""The splice against a per-ray reference written apart: rays and their edge values, sorted by (rank, beam)."""

from __future__ import annotations

import numpy as np

from slam_ogm.grid import GridSpec
from slam_ogm.online.splice import RayTable, grid_offset, shift_cell_values, shift_cells, splice
from slam_ogm.raytrace import RayGraph

GRID = GridSpec(origin=(0.0, 0.0), resolution=1.0, shape=(10, 10))


def random_table(rng, ids) -> RayTable:
    lengths = rng.integers(1, 6, len(ids))
    ptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    graph = RayGraph(grid=GRID, ray_ptr=ptr, ray_cells=rng.integers(0, 100, ptr[-1]).astype(np.int32),
                     ray_dist=rng.integers(0, 60000, ptr[-1]).astype(np.uint16), dist_scale=1.0,
                     hit=rng.random(len(ids)) < 0.5, ray_range=rng.random(len(ids)).astype(np.float32),
                     scan_ptr=np.zeros(1, np.int64))
    return RayTable(graph, np.array([i[0] for i in ids], np.int32), np.array([i[1] for i in ids], np.int32))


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
        table, edges = splice(kept, ~moved[kept.slot], fresh, rank, n_beams, kept_x, fresh_x)
        reference = []  # (order key, cells, values, hit) of every ray the result must hold
        for source, values, rays in ((kept, kept_x["x"], np.flatnonzero(~moved[kept.slot])),
                                     (fresh, fresh_x["x"], range(fresh.graph.n_rays))):
            for j in rays:
                a, b = source.graph.ray_ptr[j], source.graph.ray_ptr[j + 1]
                reference.append((rank[source.slot[j]] * n_beams + source.beam[j], source.graph.ray_cells[a:b],
                                  values[a:b], source.graph.hit[j]))
        reference.sort(key=lambda r: r[0])
        assert np.array_equal(table.graph.ray_cells, np.concatenate([r[1] for r in reference]))
        assert np.array_equal(edges["x"], np.concatenate([r[2] for r in reference]))
        assert table.graph.hit.tolist() == [r[3] for r in reference]
        assert np.array_equal(np.diff(table.graph.ray_ptr), [len(r[1]) for r in reference])


def test_cells_and_cell_values_move_by_the_grid_offset():
    grown = GridSpec(origin=(-3.0, -2.0), resolution=1.0, shape=(15, 14))
    assert grid_offset(GRID, grown) == (3, 2)
    cells = np.array([0, 9, 10 * 9 + 5], dtype=np.int32)  # (0, 0), (0, 9), (9, 5) as (row, column)
    assert shift_cells(cells, GRID, grown).tolist() == [2 * 14 + 3, 2 * 14 + 12, 11 * 14 + 8]
    values = np.arange(100.0)
    placed = shift_cell_values(values, GRID, grown).reshape(15, 14)
    assert placed[2, 3] == 0 and placed[11, 8] == 95 and placed.sum() == values.sum()
