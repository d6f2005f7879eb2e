"""Ray blocks (solvers/rayblocks.py): blocks of a phase touch disjoint cells, every ray once."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.solvers import rayblocks


@pytest.fixture(scope="module")
def cave_graph():
    from slam_ogm.core.grid import GridSpec
    from slam_ogm.graph.tracing import trace_rays
    from slam_ogm.sim.simulator import simulate

    scans = simulate("cave", seconds=6, seed=2, progress=False)
    return trace_rays(scans, GridSpec.from_scans(scans, 0.05))


def check_plan(graph, plan):
    np.testing.assert_array_equal(np.sort(plan.order), np.arange(graph.n_rays))  # every ray once
    assert plan.block_ptr[0] == 0 and plan.block_ptr[-1] == graph.n_rays and np.all(np.diff(plan.block_ptr) > 0)
    lengths = np.diff(graph.ray_ptr)
    for p in range(plan.n_phases):
        owner = np.full(graph.n_cells, -1)
        for b in range(plan.phase_ptr[p], plan.phase_ptr[p + 1]):
            rays = plan.order[plan.block_ptr[b]:plan.block_ptr[b + 1]]
            assert np.all(np.diff(rays) > 0)  # graph order within a block
            assert plan.block_edges[b] == lengths[rays].sum()
            cells = np.unique(np.concatenate([graph.ray_cells[graph.ray_ptr[f]:graph.ray_ptr[f + 1]] for f in rays]))
            assert np.all((owner[cells] == -1) | (owner[cells] == b)), f"phase {p}: blocks share a cell"
            owner[cells] = b
    for threads in (1, 2, 3):
        bins = plan.bins(threads)
        assert len(bins) == plan.n_phases
        for p, workers in enumerate(bins):
            assert len(workers) <= threads
            np.testing.assert_array_equal(np.sort(np.concatenate(workers)),
                                          np.arange(plan.phase_ptr[p], plan.phase_ptr[p + 1]))


def test_blocks_of_a_phase_touch_disjoint_cells(cave_graph):
    plan = rayblocks.plan_blocks(cave_graph)
    check_plan(cave_graph, plan)
    assert max(np.diff(plan.phase_ptr)) >= 2  # something runs in parallel
    last = plan.phase_ptr[-2]  # the sequential rest is a small part
    assert plan.block_edges[last:].sum() < 0.25 * cave_graph.n_edges


def test_rays_that_are_not_segments_are_still_split_safely():
    """Tiny graphs list arbitrary cells: the boxes come from every cell, not the end points."""
    rng = np.random.default_rng(0)
    rays = [rng.permutation(40)[: rng.integers(1, 6)].tolist() for _ in range(60)]
    graph = graph_from_rays(rays, 40)
    check_plan(graph, rayblocks.plan_blocks(graph))


def test_workers_run_every_share():
    seen = []
    with rayblocks.Workers(2) as workers:
        workers.run(lambda b: seen.append(int(b[0])), [np.array([0]), np.array([1]), np.array([2])])
    assert sorted(seen) == [0, 1, 2]
