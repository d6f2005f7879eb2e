"""The splits that let kernels use every core with the same numbers on any thread count."""

import numpy as np
import pytest

from slam_ogm.graph.parallel import (
    _cell_sums,
    _cell_tally,
    _edge_values,
    cell_sums,
    edge_values,
    ordered_sum,
    ray_blocks,
)
from slam_ogm.solvers.ism import ism_update


def _edges(seed=0, n_cells=37, n_edges=5000):
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, n_cells, n_edges).astype(np.int32)
    values = (rng.standard_normal(n_edges) * 10.0 ** rng.integers(-6, 6, n_edges)).astype(np.float32)
    return cells, values, n_cells


def _in_edge_order(cells, values, n_cells):
    """The oracle: a plain Python loop adding each edge to its cell, edges in order."""
    out = [0.0] * n_cells
    for c, v in zip(cells.tolist(), values.astype(np.float64).tolist()):
        out[c] += v
    return np.array(out)


@pytest.mark.parametrize("n_parts", [1, 2, 3, 8, 37, 50])
def test_cell_sums_add_in_edge_order_whatever_the_parts(n_parts):
    cells, values, n = _edges()
    out = np.full(n, np.nan)
    _cell_sums(cells, values, out, n_parts)
    np.testing.assert_array_equal(out, _in_edge_order(cells, values, n))  # bit for bit, not approx


def test_cell_sums_on_the_current_threads_and_tally_columns():
    cells, values, n = _edges(1)
    want = _in_edge_order(cells, values, n)
    out = np.zeros(n)
    cell_sums(cells, values, out)
    np.testing.assert_array_equal(out, want)
    x = (values > 0).astype(np.uint8)
    mm = values[::-1].copy()
    for n_parts in (1, 3):
        tally = np.full((n, 3), np.nan)
        _cell_tally(cells, x, values, mm, True, tally, n_parts)
        np.testing.assert_array_equal(tally[:, 0], np.bincount(cells, weights=x, minlength=n))
        np.testing.assert_array_equal(tally[:, 1], want)
        np.testing.assert_array_equal(tally[:, 2], _in_edge_order(cells, mm, n))
        _cell_tally(cells, x, values, mm, False, tally, n_parts)
        assert not tally[:, 2].any()


def test_ray_blocks_cover_every_ray_once_with_balanced_edges():
    rng = np.random.default_rng(2)
    lengths = rng.integers(1, 400, 3000)
    lengths[:100] = 5000  # a heavy start: equal ray counts would give the first block far more work
    ray_ptr = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64)
    blocks = ray_blocks(ray_ptr, 16)
    assert blocks[0] == 0 and blocks[-1] == 3000 and np.all(np.diff(blocks) > 0)
    per_block = np.diff(ray_ptr[blocks])
    assert per_block.max() <= ray_ptr[-1] / 16 + lengths.max()
    assert list(ray_blocks(ray_ptr[:4], 64)) == [0, 1, 2, 3]  # at most one block a ray


def test_ray_blocks_of_some_rays_balance_their_edges_alone():
    rng = np.random.default_rng(3)
    lengths = rng.integers(1, 400, 3000)
    ray_ptr = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64)
    working = np.zeros(3000, dtype=np.uint8)
    working[2000:] = 1  # the last third works (an online update's newest scans), the others are skipped
    blocks = ray_blocks(ray_ptr, 16, rays=working)
    assert blocks[0] == 0 and blocks[-1] == 3000 and np.all(np.diff(blocks) > 0)
    work = np.array([(lengths[lo:hi] * working[lo:hi]).sum() for lo, hi in zip(blocks[:-1], blocks[1:])])
    assert work.max() <= work.sum() / 16 + lengths.max()
    # the first of the threads' halves of the blocks gets half the work, not none of it
    assert work[:len(work) // 2].sum() >= 0.4 * work.sum()
    assert np.array_equal(ray_blocks(ray_ptr, 16, rays=np.ones(3000, bool)), ray_blocks(ray_ptr, 16))


def test_ordered_sum_is_the_left_to_right_sum():
    v = np.array([1e16, 1.0, -1e16, 1.0])
    assert ordered_sum(v) == ((1e16 + 1.0) - 1e16) + 1.0 == 1.0


def test_ism_update_is_the_same_for_any_number_of_cell_parts():
    rng = np.random.default_rng(3)
    lengths = rng.integers(1, 30, 400)
    ray_ptr = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64)
    cells = rng.integers(0, 50, ray_ptr[-1]).astype(np.int32)
    hit = rng.random(400) < 0.7
    args = (np.float32(0.85), np.float32(-0.4), np.float32(-2.0), np.float32(3.5))
    ref = np.zeros(50, np.float32)
    for f in range(400):  # the oracle: rays in order, clamped after every update
        s, e = ray_ptr[f], ray_ptr[f + 1]
        for c in cells[s:e - 1 if hit[f] else e]:
            ref[c] = max(ref[c] + args[1], args[2])
        if hit[f]:
            ref[cells[e - 1]] = min(ref[cells[e - 1]] + args[0], args[3])
    for n_parts in (1, 2, 7):
        lo = np.zeros(50, np.float32)
        ism_update(ray_ptr, cells, hit, ray_ptr[1:] - hit, *args, lo, n_parts)
        np.testing.assert_array_equal(lo, ref)


def test_a_graph_with_no_rays_gets_one_empty_block():
    assert ray_blocks(np.zeros(1, dtype=np.int64)).tolist() == [0, 0]


@pytest.mark.parametrize("n_chunks", [1, 3, 64, 5000])
def test_edge_values_are_each_edges_cell_value(n_chunks):
    rng = np.random.default_rng(4)
    cells = rng.integers(0, 700, 4321).astype(np.int32)
    per_cell = rng.normal(size=700).astype(np.float32)
    out = np.full(cells.size, np.nan, dtype=np.float32)
    _edge_values(cells, per_cell, out, n_chunks)  # more chunks than edges too: every edge written once
    np.testing.assert_array_equal(out, per_cell[cells])
    np.testing.assert_array_equal(edge_values(cells, per_cell), per_cell[cells])


def test_idle_kernel_threads_sleep_rather_than_spin():
    """After a parallel kernel, its idle thread burns no CPU while the main thread waits (slam_ogm's
    OMP_WAIT_POLICY): spinning, it burnt 1-9 ms of CPU after each one."""
    import os
    import subprocess
    import sys

    code = """
import time
import numpy as np
import slam_ogm.graph.parallel as parallel
cells, values, out = np.zeros(10_000, np.int32), np.ones(10_000, np.float32), np.zeros(4)
parallel.cell_sums(cells, values, out)
spent = 0.0
for _ in range(10):
    parallel.cell_sums(cells, values, out)
    cpu = time.process_time()
    time.sleep(0.02)
    spent += time.process_time() - cpu
import numba
print(numba.threading_layer(), spent)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    env["NUMBA_NUM_THREADS"] = "2"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    layer, spent = run.stdout.split()
    if layer != "omp":
        pytest.skip(f"numba runs its threads on {layer}, not OpenMP")
    assert float(spent) < 0.005  # spinning: 10-90 ms over the ten waits
