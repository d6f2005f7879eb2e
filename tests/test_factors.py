"""The per-ray factor kernels against brute force over all 2^n labellings of one ray."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.factors import (
    edge_signature,
    first_hit_energy,
    labels_energy,
    max_ray_length,
    ray_energies,
    warm_edge_values,
)
from slam_ogm.model.messages import ray_min_marginals, ray_slave_min, ray_slave_min_marginals, ray_sum_messages
from slam_ogm.model.sensor import SensorModel
from slam_ogm.model.tables import energy, graph_args
from slam_ogm.solvers.shadows import fill_shadows
from tests.energy_oracle import oracle_energy
from tests.oracle import all_labellings, tiny_beam_model, tiny_chord_model

MODELS = {"pcsm": SensorModel("pcsm"), "gsm": SensorModel("gsm", sigma=0.7, gsm_free_energy=6.0),
          "beam": tiny_beam_model(), "beam-chord": tiny_chord_model()}


def ray_table(model: SensorModel, n: int, hit: bool, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """(g, A) of one ray of n cells at random distances."""
    dists = np.sort(rng.uniform(0.1, n, size=n))
    graph = graph_from_rays([list(range(n))], n, hit=[hit], dists=[dists.tolist()])
    ga = graph_args(graph, model)
    g = np.empty(n)
    a = ray_energies(ga, 0, g)
    return g, a


def random_unaries(n: int, rng: np.random.Generator) -> np.ndarray:
    """A mix of small, large (beyond the factor's range), exactly zero and tied differences."""
    scale = rng.choice([0.5, 3.0, 1000.0, 2e4], size=n)
    d = rng.normal(size=n) * scale
    d[rng.random(n) < 0.15] = 0.0
    return d


def theta_table(g: np.ndarray, a: float, xs: np.ndarray) -> np.ndarray:
    n = xs.shape[1]
    first = np.where(xs.any(axis=1), xs.argmax(axis=1), n)
    return np.where(first < n, g[np.minimum(first, n - 1)], a)


def neg_logsumexp_neg(v: np.ndarray) -> float:
    lo = v.min()
    return float(lo - np.log(np.exp(-(v - lo)).sum()))


def brute_messages(g, a, d, soft: bool, include_own: bool) -> tuple[np.ndarray, float]:
    n = d.shape[0]
    xs = all_labellings(n)
    theta = theta_table(g, a, xs)
    reduce = neg_logsumexp_neg if soft else np.min
    out = np.empty(n)
    for k in range(n):
        dk = d.copy()
        if not include_own:
            dk[k] = 0.0
        cost = theta + xs @ dk
        out[k] = reduce(cost[xs[:, k] == 1]) - reduce(cost[xs[:, k] == 0])
    return out, reduce(theta + xs @ d)


CASES = [(kind, hit, n, seed) for kind in MODELS for hit in (True, False) for n in (1, 2, 3, 5, 10) for seed in range(4)]


@pytest.mark.parametrize("kind,hit,n,seed", CASES)
@pytest.mark.parametrize("soft", [False, True], ids=["max", "sum"])
@pytest.mark.parametrize("include_own", [False, True], ids=["leave-one-out", "with-own"])
def test_messages_match_brute_force(kind, hit, n, seed, soft, include_own):
    rng = np.random.default_rng([seed, n, hit, soft])
    g, a = ray_table(MODELS[kind], n, hit, rng)
    d = random_unaries(n, rng)
    out = np.full(n, np.nan)
    r = np.empty(2 * n + 2)
    kernel = ray_sum_messages if soft else ray_min_marginals
    total = kernel(g, a, d, n, include_own, out, r)
    want, want_total = brute_messages(g, a, d, soft, include_own)
    scale = 1.0 + np.abs(d).sum() + np.abs(g).max()
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-12 * scale)
    assert total == pytest.approx(want_total, abs=1e-12 * scale)


@pytest.mark.parametrize("kind,hit,n,seed", CASES)
def test_slave_minimum_and_argmin_match_brute_force(kind, hit, n, seed):
    rng = np.random.default_rng([seed, n, hit, 7])
    g, a = ray_table(MODELS[kind], n, hit, rng)
    d = random_unaries(n, rng)
    x = np.full(n, 9, dtype=np.uint8)
    value = ray_slave_min(g, a, d, n, x)
    xs = all_labellings(n)
    costs = theta_table(g, a, xs) + xs @ d
    scale = 1.0 + np.abs(d).sum() + np.abs(g).max()
    assert value == pytest.approx(costs.min(), abs=1e-12 * scale)
    assert set(np.unique(x)) <= {0, 1}
    mine = theta_table(g, a, x[None, :].astype(np.uint8))[0] + x @ d
    assert mine == pytest.approx(value, abs=1e-12 * scale)
    # the fused kernel: same labelling, same minimum, and the min-marginals with own d
    x2 = np.full(n, 9, dtype=np.uint8)
    out = np.empty(n)
    value2 = ray_slave_min_marginals(g, a, d, n, x2, out, np.empty(2 * n + 2))
    np.testing.assert_array_equal(x2, x)
    assert value2 == pytest.approx(value, abs=1e-12 * scale)
    want, _ = brute_messages(g, a, d, False, True)
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-12 * scale)


def test_extreme_energies_do_not_underflow_in_the_sum_product():
    # PCSM 1/900/1000 with confident cells: probabilities like e^-1000 are far below float64's range
    g = np.full(6, 1000.0)
    g[-1] = 1.0
    d = np.array([900.0, -3.0, 0.0, 5000.0, -5000.0, 2.0])
    out = np.empty(6)
    total = ray_sum_messages(g, 900.0, d, 6, False, out, np.empty(14))
    want, want_total = brute_messages(g, 900.0, d, True, False)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, want, atol=1e-9)
    assert total == pytest.approx(want_total, abs=1e-9)


@pytest.mark.parametrize("kind", MODELS)
def test_first_hit_energy_and_labels_energy_agree_with_the_table(kind):
    rng = np.random.default_rng(3)
    rays = [list(rng.permutation(12)[: rng.integers(1, 9)]) for _ in range(9)]
    graph = graph_from_rays(rays, 12, hit=[bool(b) for b in rng.random(9) < 0.6])
    model = MODELS[kind]
    args = graph_args(graph, model)
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, scale, ray_chord = args[:8]
    g = np.empty(max_ray_length(ray_ptr))
    for f in range(graph.n_rays):
        a = ray_energies(args, f, g)
        n = int(ray_ptr[f + 1] - ray_ptr[f])
        got = [first_hit_energy(args, f, m) for m in range(n + 1)]
        assert got == list(g[:n]) + [a]
    for _ in range(5):  # against the paper's equations written out apart (energy() only wraps labels_energy)
        labels = (rng.random(12) < 0.3).astype(np.uint8)
        assert labels_energy(args, labels) == pytest.approx(oracle_energy(graph, model, labels), rel=1e-12)


def test_warm_edge_values_accept_a_prefix_graph_and_refuse_another():
    small = graph_from_rays([[0, 1, 2], [3, 2]], 5)
    big = graph_from_rays([[0, 1, 2], [3, 2], [4, 1, 0]], 5)
    other = graph_from_rays([[0, 1, 2], [3, 4], [4, 1, 0]], 5)
    values, signature = np.arange(5, dtype=np.float32), edge_signature(small)
    np.testing.assert_array_equal(warm_edge_values(big, values, signature), [0, 1, 2, 3, 4, 0, 0, 0])
    with pytest.raises(UserError, match="other cells"):
        warm_edge_values(other, values, signature)
    with pytest.raises(UserError, match="not a prefix"):
        warm_edge_values(graph_from_rays([[0, 1]], 5), values, signature)
    with pytest.raises(UserError, match="without the signature"):
        warm_edge_values(big, values, None)


def test_fill_shadows_occupies_only_cells_no_ray_sees_and_keeps_the_energy():
    # ray 0 returns in cell 3 and crosses 0 1 2 3; ray 1 crosses 4 then 2; ray 2 (no return) crosses 5 then 1
    graph = graph_from_rays([[0, 1, 2, 3], [4, 2], [5, 1]], 6, hit=[True, True, False])
    labels = np.array([0, 1, 0, 0, 1, 0], np.uint8)
    filled = fill_shadows(graph, labels)
    # 2 and 3 lie behind occupied cell 1 on ray 0 and behind 4 on ray 1: shadowed; 5 is seen free by ray 2;
    # 0 is seen free by ray 0
    np.testing.assert_array_equal(filled, [0, 1, 1, 1, 1, 0])
    for model in MODELS.values():
        assert energy(graph, model, filled) == energy(graph, model, labels)
    # a cell behind an obstacle only on a no-return ray stays as it was
    graph = graph_from_rays([[0, 1, 2]], 3, hit=[False])
    np.testing.assert_array_equal(fill_shadows(graph, np.array([1, 0, 0], np.uint8)), [1, 0, 0])
    # and so does one more than reach_cells (2 cells of 1 m here) before the return
    graph = graph_from_rays([[0, 1, 2, 3, 4]], 5, hit=[True])
    np.testing.assert_array_equal(fill_shadows(graph, np.array([1, 0, 0, 0, 0], np.uint8)), [1, 0, 1, 1, 1])
    # a ray traced past its reading (cell 3 of 0-7): the cells behind the reading are not the obstacle's
    graph = graph_from_rays([list(range(8))], 8, hit=[True])
    graph.ray_past = np.array([4], np.uint16)
    graph.ray_range = np.array([3.5], np.float32)
    graph.overshoot = (4.0, 0.0)
    np.testing.assert_array_equal(fill_shadows(graph, np.array([0, 0, 1, 0, 0, 0, 0, 0], np.uint8)),
                                  [0, 0, 1, 1, 0, 0, 0, 0])


@pytest.mark.parametrize("shape", ["normal", "chord"])
def test_stored_tables_hold_the_computed_energies_and_solve_alike(shape, monkeypatch):
    """graph_args' float32 tables (the default on large GSM and beam graphs) hold ray_energies' own values
    to float32 rounding, on any thread count, and a solver run on them ends where the computed path does."""
    import math

    import numba

    from slam_ogm.mapping.config import MappingConfig
    from slam_ogm.mapping.pipeline import build_graph
    from slam_ogm.mapping.solve import run_solver
    from slam_ogm.model.sensor import hit_shape_fields
    from slam_ogm.sim.simulator import simulate

    model = SensorModel("beam", sigma0=0.02, sigma1=0.01, z_max=8.0, **hit_shape_fields(shape))
    scans = simulate("cave", seconds=8.0, seed=5, progress=False)
    graph = build_graph(scans, MappingConfig(resolution=0.05, model=model))
    computed = graph_args(graph, model, tables=False)
    stored = graph_args(graph, model, tables=True)
    assert computed.table.size == 0 and stored.table.size == graph.n_edges
    g = np.empty(max_ray_length(graph.ray_ptr))
    for f in range(0, graph.n_rays, 97):
        n = graph.ray_ptr[f + 1] - graph.ray_ptr[f]
        a = ray_energies(computed, f, g)
        want = g[:n].copy()
        assert ray_energies(stored, f, g) == pytest.approx(a, rel=1e-6)
        np.testing.assert_allclose(g[:n], want, rtol=1e-6)
    graph.__dict__.pop("_energy_tables")
    numba.set_num_threads(1)
    try:
        one = graph_args(graph, model, tables=True).table.copy()
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    graph.__dict__.pop("_energy_tables")
    np.testing.assert_array_equal(graph_args(graph, model, tables=True).table, one)
    from slam_ogm.model import tables

    config = MappingConfig(method="bp-max", model=model, max_iters=15, max_seconds=math.inf, converge_tol=0.0)
    assert graph.n_edges < tables.TABLE_MIN_EDGES  # so that this run takes the computed path
    without = run_solver(graph, config).energy
    monkeypatch.setattr(tables, "TABLE_MIN_EDGES", 0)  # and this one the tables
    assert graph_args(graph, model).table.size == graph.n_edges
    with_tables = run_solver(graph, config).energy
    assert with_tables == pytest.approx(without, rel=1e-4)
