"""Subgradient dual decomposition: a valid bound, exact on trees, projected multipliers, warm starts."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.tables import energy
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import Stop, bp, get_method
from slam_ogm.solvers.bp import BPOptions
from slam_ogm.solvers.dd import DDOptions, solve
from tests.oracle import exact_minimum, tiny_beam_model, tiny_chord_model

SOFT_PCSM = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=3.0, e_other=5.0, e_miss_free=1.0)
SOFT_GSM = SensorModel("gsm", sigma=1.2, gsm_free_energy=3.0)
MODELS = {"pcsm": SensorModel("pcsm"), "soft-pcsm": SOFT_PCSM, "gsm": SensorModel("gsm", sigma=0.4),
          "soft-gsm": SOFT_GSM, "beam": tiny_beam_model(), "beam-chord": tiny_chord_model()}
STEPS = {"constant": {"step": "constant", "alpha": 1.0}, "diminishing": {"step": "diminishing", "alpha": 2.0},
         "polyak": {"step": "polyak"}}


def random_graph(seed: int, n_cells: int = 14, n_rays: int = 7):
    """Rays of 2-7 distinct cells drawn from a small pool, so they share cells and form cycles."""
    rng = np.random.default_rng(seed)
    rays = [list(rng.permutation(n_cells - 1)[: rng.integers(2, 8)]) for _ in range(n_rays)]  # last cell unseen
    return graph_from_rays(rays, n_cells, hit=[bool(h) for h in rng.random(n_rays) < 0.7])


TREES = {
    "one-ray": lambda: graph_from_rays([[0, 1, 2, 3, 4]], 5),
    "two-rays-one-cell": lambda: graph_from_rays([[0, 1, 2, 3], [4, 5, 2, 6, 7]], 9, hit=[True, False]),
    "star": lambda: graph_from_rays([[0, 1, 2], [3, 4, 2], [5, 2, 6]], 7, hit=[True, True, False]),
    # each ray's hit cell is crossed by the next ray: the slaves disagree from the start
    "crossings": lambda: graph_from_rays([[0, 1, 2], [3, 2, 4, 5], [6, 5, 7], [8, 7]], 9),
}


@pytest.mark.parametrize("primal", ["minmarginal", "majority"])
@pytest.mark.parametrize("step", STEPS.values(), ids=STEPS.keys())
@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("seed", range(4))
def test_bound_below_minimum_below_every_solvers_energy(seed, model, step, primal):
    graph = random_graph(seed)
    best, _ = exact_minimum(graph, model)
    res = solve(graph, model, DDOptions(primal=primal, **step), Stop(max_iters=150, converge_tol=0.0))
    tol = 1e-6 * max(1.0, abs(best))
    assert res.bound <= best + tol
    assert np.all(res.trace[:, 4] <= best + tol)  # every iteration's bound, not only the best
    assert res.energy == pytest.approx(energy(graph, model, res.labels))
    assert res.energy >= best - tol
    for semiring in ("sum", "max"):
        assert bp.solve(graph, model, BPOptions(semiring=semiring),
                        Stop(max_iters=30, converge_tol=0.0)).energy >= res.bound - tol


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make", TREES.values(), ids=TREES.keys())
def test_trees_reach_the_exact_minimum(make, model):
    graph = make()
    best, _ = exact_minimum(graph, model)
    res = solve(graph, model, DDOptions(step="polyak"), Stop(max_iters=400, converge_tol=0.0))
    assert res.energy == pytest.approx(best, abs=1e-9)
    assert res.bound == pytest.approx(best, abs=1e-3 * max(1.0, abs(best)))  # the LP is tight on a tree


def test_multipliers_sum_to_zero_over_each_cells_factors():
    graph = random_graph(1)
    res = solve(graph, SensorModel("pcsm"), DDOptions(alpha=50.0), Stop(max_iters=40, converge_tol=0.0))
    sums = np.bincount(graph.ray_cells, weights=res.state.multipliers.astype(np.float64),
                       minlength=graph.n_cells)
    assert np.abs(res.state.multipliers).max() > 1.0  # they did move
    np.testing.assert_allclose(sums, 0.0, atol=1e-3)


def test_agreement_stops_the_run_with_a_zero_gap():
    graph = TREES["two-rays-one-cell"]()
    res = solve(graph, SOFT_PCSM, DDOptions(alpha=1.0), Stop(max_iters=500, converge_tol=0.0))
    assert res.info["agreed"] and res.info["iterations"] < 500
    assert res.info["disagreeing"][-1] == 0 and res.energy == pytest.approx(res.bound)


def test_info_tracks_every_iteration():
    res = solve(random_graph(2), SOFT_GSM, DDOptions(alpha=0.5), Stop(max_iters=25, converge_tol=0.0))
    k = res.info["iterations"]
    for key in ("dual", "disagreeing", "step_sizes"):
        assert res.info[key].shape == (k,)
    assert res.info["step_sizes"][0] == 0.0 and np.all(res.info["step_sizes"][1:] == 0.5)
    assert res.trace.shape == (k, 5)
    assert res.bound == pytest.approx(res.trace[:, 4].max())
    assert res.energy == pytest.approx(res.trace[:, 3].min())


def test_diminishing_steps_shrink_as_one_over_sqrt_t():
    res = solve(random_graph(3), SOFT_PCSM, DDOptions(step="diminishing", alpha=3.0),
                Stop(max_iters=10, converge_tol=0.0))
    t = np.arange(1, res.info["iterations"])
    np.testing.assert_allclose(res.info["step_sizes"][1:], 3.0 / np.sqrt(t))


def test_the_primal_rule_changes_labels_but_not_the_dual():
    graph = random_graph(0)
    a, b = (solve(graph, SensorModel("pcsm"), DDOptions(primal=p),
                  Stop(max_iters=30, converge_tol=0.0)) for p in ("minmarginal", "majority"))
    np.testing.assert_array_equal(a.info["dual"], b.info["dual"])
    assert a.info["primal"] == "minmarginal" and b.info["primal"] == "majority"


def gap_at_rows(res):
    """Relative gap of the best energy and best bound so far, at every trace row."""
    best = np.minimum.accumulate(res.trace[:, 3])
    bound = np.fmax.accumulate(res.trace[:, 4])
    return (best - bound) / np.abs(best)


@pytest.mark.parametrize("solver", ["dd", "srmp"])
def test_gap_tol_stops_at_the_first_row_within_it(solver):
    # measured: DD's gap falls from 0.998 to 0.094 over 60 iterations here, SRMP's from 0.395 to 0.061
    graph = random_graph(1, n_cells=24, n_rays=16)
    model = SensorModel("pcsm")
    run = get_method(solver).solve
    full = run(graph, model, None, Stop(max_iters=60, converge_tol=0.0))
    gaps = gap_at_rows(full)
    tol = float(gaps[0] + gaps[-1]) / 2  # a gap the full run crosses part-way
    assert gaps[0] > tol > gaps[-1]
    loose = run(graph, model, None, Stop(max_iters=60, gap_tol=tol, converge_tol=0.0))
    stop_row = int(np.argmax(gaps <= tol))  # where the full run first met the tolerance
    assert loose.info["stopped_by"] == "gap"
    # the same run up to that row; DD measures its primal one pass late, so one row may follow
    assert stop_row + 1 <= len(loose.trace) <= stop_row + 2 < len(full.trace)
    np.testing.assert_array_equal(loose.trace[:stop_row + 1, 2:], full.trace[:stop_row + 1, 2:])


def test_same_inputs_give_identical_results():
    graph = random_graph(6)
    a, b = (solve(graph, SOFT_GSM, DDOptions(alpha=0.5), Stop(max_iters=30, converge_tol=0.0)) for _ in range(2))
    with pytest.raises(UserError, match="seed"):  # deterministic: it takes no seed
        get_method("dd").options({"seed": 1})
    np.testing.assert_array_equal(a.state.multipliers, b.state.multipliers)
    np.testing.assert_array_equal(a.trace[:, 3:], b.trace[:, 3:])


def test_warm_start_resumes_from_the_last_multipliers():
    graph = random_graph(7)
    first = solve(graph, SensorModel("pcsm"), DDOptions(alpha=50.0), Stop(max_iters=15, converge_tol=0.0))
    again = solve(graph, SensorModel("pcsm"), DDOptions(), Stop(max_iters=1, converge_tol=0.0), init_state=first.state)
    assert again.info["dual"][0] == pytest.approx(first.info["dual"][-1], rel=1e-9)
    assert again.energy <= first.energy  # the earlier best labels are the first candidate


def test_warm_start_from_a_prefix_graph_and_a_foreign_one():
    rays = [[0, 1, 2, 3], [4, 1, 5, 6], [7, 2, 5, 8]]
    small = solve(graph_from_rays(rays, 10), SOFT_PCSM, DDOptions(alpha=1.0), Stop(max_iters=20, converge_tol=0.0))
    bigger = graph_from_rays(rays + [[0, 4, 7]], 10)
    res = solve(bigger, SOFT_PCSM, DDOptions(alpha=1.0), Stop(max_iters=20, converge_tol=0.0), init_state=small.state)
    best, _ = exact_minimum(bigger, SOFT_PCSM)
    assert res.bound <= best + 1e-6 and res.state.multipliers.shape == (bigger.n_edges,)
    with pytest.raises(UserError):
        solve(graph_from_rays([[0, 1, 2, 3], [4, 1, 6, 5]], 10), SOFT_PCSM, init_state=small.state)


def test_registered_as_dd():
    res = get_method("dd").solve(TREES["one-ray"](), SOFT_PCSM)
    assert res.method == "dd" and not np.isnan(res.bound)


@pytest.mark.parametrize("options", [{"step": "adaptive"}, {"alpha": 0.0}, {"alpha": float("nan")},
                                     {"alpha": float("inf")}, {"polyak_scale": -1.0}, {"primal": "vote"}])
def test_bad_options_are_user_errors(options):
    with pytest.raises(UserError):
        DDOptions(**options)


def test_each_trace_row_is_the_energy_of_that_iterations_primal():
    # from the second iteration on, a primal's energy is measured during the next pass
    graph = random_graph(8)
    long = solve(graph, SOFT_GSM, DDOptions(alpha=0.3), Stop(max_iters=8, converge_tol=0.0))
    assert long.info["iterations"] == 8
    np.testing.assert_array_equal(long.trace[:, 2], np.arange(1, 9))
    for t in range(1, 8):
        short = solve(graph, SOFT_GSM, DDOptions(alpha=0.3), Stop(max_iters=t, converge_tol=0.0))
        np.testing.assert_array_equal(long.trace[t - 1, 3:], short.trace[-1, 3:])


def test_dd_is_the_same_on_one_thread_and_on_all():
    import numba

    from slam_ogm.core.grid import GridSpec
    from slam_ogm.graph.tracing import trace_rays
    from slam_ogm.model.sensor import SensorModel
    from slam_ogm.sim.simulator import simulate
    from slam_ogm.solvers import Stop, solve

    scans = simulate("cave", seconds=6, seed=2, progress=False)
    graph = trace_rays(scans, GridSpec.from_scans(scans, 0.1))
    both = solve("dd", graph, SensorModel(), stop=Stop(max_iters=6))
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one = solve("dd", graph, SensorModel(), stop=Stop(max_iters=6))
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one.labels, both.labels)
    np.testing.assert_array_equal(one.state.multipliers, both.state.multipliers)
    assert one.bound == both.bound and one.energy == both.energy


@pytest.mark.parametrize("seed", range(3))
def test_bp_max_warm_start_is_the_first_primal_and_dd_only_improves_on_it(seed):
    graph = random_graph(seed)
    model = tiny_beam_model()
    bp_max = bp.solve(graph, model, BPOptions(semiring="max"), Stop(max_iters=2, converge_tol=0.0))
    res = solve(graph, model, DDOptions(step="polyak", warm_start="bp-max", warm_iters=2),
                Stop(max_iters=4, converge_tol=0.0))
    assert res.trace[0, 2] == 0 and res.trace[0, 3] == pytest.approx(bp_max.energy)
    assert res.energy <= bp_max.energy + 1e-9
    assert res.energy == pytest.approx(energy(graph, model, res.labels))
    assert res.bound <= exact_minimum(graph, model)[0] + 1e-6


@pytest.fixture(scope="module")
def cave_graph():
    from slam_ogm.core.grid import GridSpec
    from slam_ogm.graph.tracing import trace_rays
    from slam_ogm.sim.simulator import simulate

    scans = simulate("cave", seconds=6, seed=2, progress=False)
    return trace_rays(scans, GridSpec.from_scans(scans, 0.1)), SensorModel("beam", z_max=float(scans.max_range))


@pytest.mark.parametrize("window", [None, 25])
def test_the_convergence_window_counts_only_dds_own_passes(cave_graph, window):
    # `map --method dd` with the beam model: Polyak steps from BP-max's labels, traced as row 0 without a bound.
    # DD's primal does not beat BP-max's in 30 passes while its bound climbs all along: no convergence. (The window
    # reaching back to row 0 saw an unmoved best energy and "no bound yet", and stopped after window + 1 passes.)
    graph, model = cave_graph
    options = DDOptions(step="polyak", warm_start="bp-max")
    res = solve(graph, model, options, Stop(max_iters=30, converge_window=window))
    assert res.info["iterations"] == 30 and res.info["stopped_by"] == "max_iters"
    assert res.trace[0, 2] == 0 and np.isnan(res.trace[0, 4])  # the warm start's row is still traced
    dd_bounds = res.trace[1:, 4]
    assert dd_bounds[-1] - dd_bounds[-11] > 1e-5 * res.energy   # the bound still climbs: not converged
    # the same passes as with convergence off: the same map and trace
    off = solve(graph, model, options, Stop(max_iters=30, converge_tol=0.0))
    np.testing.assert_array_equal(res.labels, off.labels)
    np.testing.assert_array_equal(res.trace[:, 2:], off.trace[:, 2:])


@pytest.mark.parametrize("warm_start", ["none", "bp-max"])
def test_convergence_looks_back_a_full_window_of_dd_passes(cave_graph, warm_start):
    # A tolerance every row meets: the rule holds at the first DD row a full window after DD's first (row 6 of
    # window 5, measured during pass 7, which ends the solve), with or without a warm start's row 0 before it.
    graph, model = cave_graph
    res = solve(graph, model, DDOptions(step="polyak", warm_start=warm_start),
                Stop(max_iters=30, converge_tol=10.0, converge_window=5))
    assert res.info["stopped_by"] == "converged" and res.info["iterations"] == 7
