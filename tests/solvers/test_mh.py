"""Metropolis–Hastings: O(1) flip bookkeeping, correct stationary distribution, heat-map bias."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.graph.tracing import trace_rays
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.factors import first_hit_energy
from slam_ogm.model.tables import energy, graph_args
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import Stop, get_method
from slam_ogm.solvers.mh import C_RESCANS, RAY_STATE, Chain, MHOptions, MHState, _init_rays, _theta_at, solve
from tests.oracle import exact_marginals, tiny_beam_model, tiny_chord_model

SOFT_PCSM = SensorModel("pcsm", e_hit_last=0.5, e_hit_free=1.5, e_other=2.0, e_miss_free=0.5)
SOFT_GSM = SensorModel("gsm", sigma=1.5, gsm_free_energy=2.0)


def tiny_graph():
    """9 cells, 5 rays sharing cells in different positions; one no-return ray; cell 8 unobserved."""
    return graph_from_rays([[0, 1, 2, 3], [4, 1, 5], [6, 2, 7, 3], [0, 5, 7], [6, 4]], 9,
                           hit=[True, True, True, False, True])


def traced_graph(seed=3, n_rays=60):
    """Random beams in a 3 m x 3 m grid at 0.25 m: real geometry, real distances, many shared cells."""
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(0.5, 2.5, n_rays), rng.uniform(0.5, 2.5, n_rays),
                             rng.uniform(-np.pi, np.pi, n_rays)])
    ranges = rng.uniform(0.3, 2.5, (n_rays, 1)).astype(np.float32)
    ranges[::7] = 10.0  # some no-return beams
    scans = LaserScans(poses=poses, ranges=ranges, angles=np.zeros(1), max_range=10.0)
    grid = GridSpec(origin=(0.0, 0.0), resolution=0.25, shape=(12, 12))
    return trace_rays(scans, grid, usable_range=2.0)


GRAPHS = {"tiny": tiny_graph, "traced": traced_graph}
MODELS = {"pcsm": SensorModel("pcsm"), "soft-pcsm": SOFT_PCSM, "gsm": SensorModel("gsm", sigma=0.2),
          "soft-gsm": SOFT_GSM, "beam": tiny_beam_model(), "beam-chord": tiny_chord_model()}


def cached_energies_match_factors(graph, model, chain):
    """Every ray's cached energy equals factors.first_hit_energy at its first hit, bit for bit."""
    ga = graph_args(graph, model)
    want = [first_hit_energy(ga, f, chain.rays["first"][f])
            for f in range(graph.n_rays)]
    np.testing.assert_array_equal(chain.rays["theta"], want)


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make_graph", GRAPHS.values(), ids=GRAPHS.keys())
def test_theta_matches_first_hit_energy_for_every_position(make_graph, model):
    graph = make_graph()
    ga = graph_args(graph, model)
    params, ray_ptr, _, hit, ray_range, ray_dist, dist_scale, ray_chord = ga[:8]
    for f in range(graph.n_rays):
        start, n = ray_ptr[f], ray_ptr[f + 1] - ray_ptr[f]
        for m in range(n + 1):
            assert (_theta_at(params, hit[f], ray_range[f], ray_dist, ray_chord, dist_scale, start, n, m)
                    == first_hit_energy(ga, f, m))


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make_graph", GRAPHS.values(), ids=GRAPHS.keys())
def test_flip_delta_equals_energy_difference_from_scratch(make_graph, model):
    graph = make_graph()
    rng = np.random.default_rng(11)
    chain = Chain(graph, model, rng.random(graph.n_cells) < 0.5)
    cells = np.flatnonzero(graph.observed)
    before = energy(graph, model, chain.x)
    assert chain.energy == pytest.approx(before, rel=1e-12, abs=1e-9)
    for i in rng.choice(cells, 400):
        de = chain.flip(int(i))
        after = energy(graph, model, chain.x)
        assert de == pytest.approx(after - before, rel=1e-9, abs=1e-9)
        assert chain.energy == pytest.approx(after, rel=1e-9, abs=1e-9)
        before = after
    expected = np.empty(graph.n_rays, dtype=RAY_STATE)
    _init_rays(graph_args(graph, model), chain.x, expected)
    for name in ("count", "first"):
        np.testing.assert_array_equal(chain.rays[name], expected[name])
    cached_energies_match_factors(graph, model, chain)
    assert chain.counters[C_RESCANS] > 0, "the forward rescan path was never exercised"


@pytest.mark.parametrize("model", [SOFT_PCSM, SOFT_GSM], ids=["pcsm", "gsm"])
def test_tracked_energy_after_a_run_matches_factors_energy(model):
    graph = traced_graph()
    chain = Chain(graph, model, np.random.default_rng(0).random(graph.n_cells) < 0.5, heat_map=True)
    chain.run(50 * chain.n_proposable, seed=5)
    assert chain.n_accepted > 100
    assert chain.energy == pytest.approx(energy(graph, model, chain.x), rel=1e-10)
    cached_energies_match_factors(graph, model, chain)
    assert chain.resync() < 1e-8


@pytest.mark.parametrize("heat_map", [False, True], ids=["mh", "mh-heat"])
@pytest.mark.parametrize("model", [SOFT_PCSM, SOFT_GSM], ids=["pcsm", "gsm"])
def test_marginals_approach_the_exact_marginals(model, heat_map):
    # Both proposals leave P(x) ~ exp(-E) stationary, so both must reach the brute-force marginals.
    graph = tiny_graph()
    result = solve(graph, model, MHOptions(trace_every=500, seed=4, heat_map=heat_map),
                   Stop(max_iters=40000, converge_tol=0.0))
    exact = exact_marginals(graph, model)
    assert 0.05 < exact[:8].min() and exact[:8].max() < 0.95, "test distribution should not be degenerate"
    assert np.abs(result.marginals - exact).max() < 0.03
    assert result.marginals[8] == 0.5 and result.labels[8] == 0  # cell without a factor
    assert result.info["samples"] == 20000 * 8


def test_lazy_marginal_accumulation_counts_every_state():
    graph = tiny_graph()
    chain = Chain(graph, SOFT_PCSM, np.ones(graph.n_cells, dtype=np.uint8))
    chain.run(20, seed=1)
    chain.start_sampling()
    total = np.zeros(graph.n_cells)
    for k in range(500):
        total += chain.x  # the state before each proposal is a sample
        chain.run(1, seed=k)
    observed = graph.observed
    np.testing.assert_allclose(chain.marginals()[observed], (total / 500)[observed], rtol=0, atol=1e-6)


def test_heat_map_cells_are_proposed_heat_ratio_times_as_often():
    graph = traced_graph()
    chain = Chain(graph, SOFT_PCSM, np.zeros(graph.n_cells), heat_map=True, heat_ratio=4.0)
    assert len(chain.heat) > 10 and len(chain.other) > 10
    assert set(chain.heat) == set(graph.last_cells)
    counts = chain.draw_cells(400_000, seed=2)
    ratio = counts[chain.heat].mean() / counts[chain.other].mean()
    assert ratio == pytest.approx(4.0, rel=0.03)
    assert counts[~graph.observed].sum() == 0
    plain = Chain(graph, SOFT_PCSM, np.zeros(graph.n_cells)).draw_cells(400_000, seed=2)
    assert plain[chain.heat].mean() / plain[chain.other].mean() == pytest.approx(1.0, rel=0.03)


def test_same_seed_same_chain_and_different_seed_different_chain():
    graph = traced_graph()
    a, b, c = (solve(graph, SOFT_GSM, MHOptions(seed=s, heat_map=True),
                     Stop(max_iters=30, converge_tol=0.0)) for s in (7, 7, 8))
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.marginals, b.marginals)
    np.testing.assert_array_equal(a.trace[:, 3], b.trace[:, 3])
    assert not np.array_equal(a.marginals, c.marginals)


def test_solver_result_is_consistent():
    graph = traced_graph()
    model = SensorModel("pcsm")
    result = get_method("mh-heat").solve(graph, model, {"seed": 0}, Stop(max_iters=40, converge_tol=0.0))
    assert result.method == "mh-heat"
    assert result.energy == pytest.approx(energy(graph, model, result.labels))
    assert result.info["labels_from"] == "marginals"
    assert result.info["burn_in_sweeps"] == 20
    np.testing.assert_array_equal(result.trace[:, 2], np.arange(41))
    assert result.trace[-1, 3] == pytest.approx(energy(graph, model, result.state.sample))
    assert result.info["best_sample_energy"] == pytest.approx(energy(graph, model, result.state.best_sample))
    assert result.info["best_sample_energy"] <= result.trace[:, 3].min() + 1e-9
    assert np.all(result.labels[~graph.observed] == 0)
    # The hard default model drives the random start far downhill.
    assert result.trace[-1, 3] < 0.5 * result.trace[0, 3]


def test_labels_from_and_warm_start():
    graph = traced_graph()
    model = SOFT_PCSM
    first = solve(graph, model, MHOptions(seed=1, labels_from="sample"), Stop(max_iters=10, converge_tol=0.0))
    np.testing.assert_array_equal(first.labels, first.state.sample)
    best = solve(graph, model, MHOptions(seed=1, labels_from="best"), Stop(max_iters=10, converge_tol=0.0))
    assert best.energy == pytest.approx(best.info["best_sample_energy"])
    warm = solve(graph, model, MHOptions(seed=2, burn_in=0.0),
                 Stop(max_iters=1, converge_tol=0.0), init_state=MHState(sample=first.state.sample))
    assert warm.trace[0, 3] == pytest.approx(first.trace[-1, 3])


def test_callback_stops_and_no_samples_falls_back_to_the_sample():
    graph = tiny_graph()
    seen = []
    result = solve(graph, SOFT_PCSM, MHOptions(seed=0),
                   Stop(max_iters=100, converge_tol=0.0), callback=lambda it, e, b: seen.append(it) or it < 3)
    assert seen == [0, 1, 2, 3]
    assert result.marginals is None and result.info["labels_from"] == "sample"
    np.testing.assert_array_equal(result.labels, result.state.sample)


@pytest.mark.parametrize("options", [dict(heat_ratio=0.0), dict(burn_in=1.0), dict(trace_every=0),
                                     dict(init="zeros"), dict(init=np.zeros(3)), dict(labels_from="mode"),
                                     dict(heat_ratio=float("inf")), dict(seed=1.5)])
def test_bad_options_raise_user_errors(options):
    with pytest.raises(UserError):
        MHOptions(**options)


@pytest.mark.parametrize("stop", [dict(max_iters=0), dict(max_iters=float("inf")), dict(max_seconds=0.0),
                                  dict(converge_window=0), dict(gap_tol=-1.0)])
def test_bad_stop_rules_raise_user_errors(stop):
    with pytest.raises(UserError):
        Stop(**stop)


def test_mh_has_no_bound_and_a_sample_of_another_grid_is_refused():
    with pytest.raises(UserError, match="gap"):
        solve(tiny_graph(), SOFT_PCSM, stop=Stop(gap_tol=0.1))
    with pytest.raises(UserError, match="initial map has 3 cells"):
        solve(tiny_graph(), SOFT_PCSM, init_state=MHState(sample=np.zeros(3)))


def test_time_limit_stops_the_chain_and_times_the_burn_in():
    graph = traced_graph()
    result = solve(graph, SOFT_PCSM, MHOptions(seed=0, trace_every=5),
                   Stop(max_iters=10**9, max_seconds=0.2, converge_tol=0.0))
    wall = result.trace[:, 1]  # the budget is wall-clock time
    assert 0.2 <= wall[-1] + 1e-3 < 2.0  # the row is stamped just before the stop rule reads the clock
    assert result.info["burn_in_sweeps"] > 0 and result.marginals is not None
    # burn-in ended at the first sweep boundary after half the time budget
    row = int(np.flatnonzero(result.trace[:, 2] == result.info["burn_in_sweeps"])[0])
    assert wall[row - 1] < 0.1 <= wall[row] + 1e-3
