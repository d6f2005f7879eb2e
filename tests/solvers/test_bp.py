"""Belief propagation: exact on trees, sane on loopy graphs, reproducible, warm-startable."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.factors import edge_signature
from slam_ogm.model.sensor import SensorModel
from slam_ogm.model.tables import energy
from slam_ogm.solvers import Stop, bp, get_method
from slam_ogm.solvers.bp import BPOptions, BPState, solve
from tests.oracle import all_energies, exact_marginals, exact_minimum, tiny_beam_model, tiny_chord_model

# Small energies keep every labelling's probability visible, so marginals are a real test.
SOFT_PCSM = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=3.0, e_other=5.0, e_miss_free=1.0)
SOFT_GSM = SensorModel("gsm", sigma=1.2, gsm_free_energy=3.0)
MODELS = {"pcsm": SensorModel("pcsm"), "soft-pcsm": SOFT_PCSM, "soft-gsm": SOFT_GSM, "beam": tiny_beam_model(), "beam-chord": tiny_chord_model()}

TREES = {
    "one-ray": lambda: graph_from_rays([[0, 1, 2, 3, 4]], 5),
    "one-no-return-ray": lambda: graph_from_rays([[3, 1, 4, 0]], 5, hit=[False]),
    "two-rays-one-cell": lambda: graph_from_rays([[0, 1, 2, 3], [4, 5, 2, 6, 7]], 9, hit=[True, False]),
    "star": lambda: graph_from_rays([[0, 1, 2], [3, 4, 2], [5, 2, 6]], 7, hit=[True, True, False]),
}


def loopy_graph():
    """10 cells, 6 rays crossing each other in several cells (cycles in the factor graph); cell 9 unobserved."""
    return graph_from_rays([[0, 1, 2, 3], [4, 1, 5, 6], [7, 2, 5, 8], [0, 4, 7], [3, 6, 8], [8, 5, 1]], 10,
                           hit=[True, True, True, False, True, True])


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make", TREES.values(), ids=TREES.keys())
@pytest.mark.parametrize("schedule,damping", [("flood", 0.0), ("flood", 0.5), ("random", 0.3)])
def test_sum_product_marginals_are_exact_on_trees(make, model, schedule, damping):
    graph = make()
    res = solve(graph, model, BPOptions(semiring="sum", schedule=schedule, damping=damping, tol=1e-7),
                Stop(max_iters=200, converge_tol=0.0))
    assert res.info["converged"]
    np.testing.assert_allclose(res.marginals, exact_marginals(graph, model), atol=2e-6)
    np.testing.assert_array_equal(res.labels, (res.marginals > 0.5).astype(np.uint8))
    assert res.energy == pytest.approx(energy(graph, model, res.labels))


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make", TREES.values(), ids=TREES.keys())
def test_max_product_gives_exact_min_marginals_and_the_minimum_on_trees(make, model):
    graph = make()
    res = solve(graph, model, BPOptions(semiring="max", tol=1e-6), Stop(max_iters=100, converge_tol=0.0))
    assert res.info["converged"]
    xs, es = all_energies(graph, model)
    seen = np.unique(graph.ray_cells)
    want = [es[xs[:, i] == 1].min() - es[xs[:, i] == 0].min() for i in seen]
    beliefs = np.bincount(graph.ray_cells, weights=res.state.messages, minlength=graph.n_cells)
    np.testing.assert_allclose(beliefs[seen], want, atol=1e-4 * max(1.0, np.abs(want).max()))
    assert res.energy == pytest.approx(es.min(), abs=1e-9)  # these trees have a unique minimum
    # its probabilities are the max-marginals read as log-odds: min energy occupied less free, by enumeration
    want_p = 1.0 / (1.0 + np.exp(np.clip(np.asarray(want), -80, 80)))
    np.testing.assert_allclose(res.marginals[seen], want_p, atol=1e-4)


def test_flood_without_damping_converges_on_a_chain_in_two_sweeps():
    # one factor: its messages depend on no other message, so the second sweep changes nothing
    res = solve(TREES["one-ray"](), SOFT_PCSM, BPOptions(semiring="sum", damping=0.0, tol=1e-9))
    assert res.info["iterations"] == 2 and res.info["max_change"][-1] == 0.0


@pytest.mark.parametrize("semiring", ["sum", "max"])
@pytest.mark.parametrize("schedule", ["flood", "random"])
def test_loopy_graph_energies_are_true_energies_and_not_below_the_minimum(semiring, schedule):
    graph = loopy_graph()
    model = SOFT_PCSM
    res = solve(graph, model, BPOptions(semiring=semiring, schedule=schedule), Stop(max_iters=60, converge_tol=0.0))
    best, _ = exact_minimum(graph, model)
    assert res.energy == pytest.approx(energy(graph, model, res.labels))
    assert res.energy >= best - 1e-9
    trace = res.trace
    assert trace.shape == (res.info["iterations"], 5) and np.all(np.isnan(trace[:, 4]))
    assert np.all(trace[:, 3] >= best - 1e-9)
    assert res.labels[9] == 0  # no ray sees cell 9
    if semiring == "sum":
        assert res.marginals[9] == 0.5
        assert np.all((res.marginals >= 0) & (res.marginals <= 1))


def test_same_seed_gives_identical_results_and_seeds_change_the_random_order():
    graph = loopy_graph()
    runs = [solve(graph, SOFT_GSM, BPOptions(schedule="random", seed=s, tol=0.0),
                  Stop(max_iters=7, converge_tol=0.0)) for s in (4, 4, 5)]
    np.testing.assert_array_equal(runs[0].state.messages, runs[1].state.messages)
    np.testing.assert_array_equal(runs[0].trace[:, 3], runs[1].trace[:, 3])
    assert not np.array_equal(runs[0].state.messages, runs[2].state.messages)


def test_warm_start_continues_where_the_run_stopped():
    graph = loopy_graph()
    whole = solve(graph, SOFT_PCSM, BPOptions(tol=0.0), Stop(max_iters=12, converge_tol=0.0))
    first = solve(graph, SOFT_PCSM, BPOptions(tol=0.0), Stop(max_iters=5, converge_tol=0.0))
    rest = solve(graph, SOFT_PCSM, BPOptions(tol=0.0), Stop(max_iters=7, converge_tol=0.0), init_state=first.state)
    np.testing.assert_allclose(rest.state.messages, whole.state.messages, atol=1e-5)
    np.testing.assert_allclose(rest.marginals, whole.marginals, atol=1e-6)
    assert (first.info["start"], rest.info["start"]) == ("cold", "warm")


def test_warm_start_from_a_prefix_graph_and_a_foreign_one():
    rays = [[0, 1, 2, 3], [4, 1, 5, 6], [7, 2, 5, 8]]
    small = solve(graph_from_rays(rays, 10), SOFT_PCSM, BPOptions(), Stop(max_iters=20, converge_tol=0.0))
    bigger = graph_from_rays(rays + [[0, 4, 7]], 10)
    res = solve(bigger, SOFT_PCSM, BPOptions(), Stop(max_iters=20, converge_tol=0.0), init_state=small.state)
    np.testing.assert_array_equal(res.state.messages.shape, (bigger.n_edges,))
    with pytest.raises(UserError):
        solve(graph_from_rays([[0, 1, 2, 3], [4, 1, 6, 5]], 10), SOFT_PCSM, init_state=small.state)


def test_energy_every_thins_the_trace_but_keeps_the_last_sweep():
    res = solve(loopy_graph(), SOFT_PCSM, BPOptions(tol=0.0, energy_every=4), Stop(max_iters=10, converge_tol=0.0))
    np.testing.assert_array_equal(res.trace[:, 2], [4, 8, 10])


def test_registered_variants_choose_the_semiring():
    graph = TREES["one-ray"]()
    assert get_method("bp-sum").solve(graph, SOFT_PCSM).method == "bp-sum"
    res = get_method("bp-max").solve(graph, SOFT_PCSM)
    assert res.method == "bp-max" and res.info["probabilities"].startswith("max-marginals")


@pytest.mark.parametrize("options", [{"semiring": "mean"}, {"schedule": "sweep"}, {"damping": 1.0},
                                     {"damping": -0.1}, {"tol": -1.0}, {"energy_every": 0}, {"seed": -1}])
def test_bad_options_are_user_errors(options):
    with pytest.raises(UserError):
        BPOptions(**options)


def test_bp_has_no_bound_so_a_gap_tolerance_is_refused():
    with pytest.raises(UserError, match="gap"):
        solve(TREES["one-ray"](), SOFT_PCSM, stop=Stop(gap_tol=0.01))


@pytest.mark.parametrize("schedule", ["flood", "random"])
def test_each_trace_row_is_the_energy_of_that_sweeps_labels(schedule):
    # flooding measures sweep t's labels during sweep t+1: check it against stopping right at t
    graph = loopy_graph()
    long = solve(graph, SOFT_GSM, BPOptions(schedule=schedule, tol=0.0), Stop(max_iters=6, converge_tol=0.0))
    np.testing.assert_array_equal(long.trace[:, 2], np.arange(1, 7))
    for t in range(1, 6):
        short = solve(graph, SOFT_GSM, BPOptions(schedule=schedule, tol=0.0), Stop(max_iters=t, converge_tol=0.0))
        assert long.trace[t - 1, 3] == pytest.approx(short.trace[-1, 3], rel=1e-12)
        b = np.bincount(graph.ray_cells, weights=short.state.messages, minlength=graph.n_cells)
        assert short.trace[-1, 3] == pytest.approx(energy(graph, SOFT_GSM, (b < 0).astype(np.uint8)), rel=1e-9)


@pytest.mark.parametrize("semiring", ["sum", "max"])
def test_flooding_is_the_same_on_one_thread_and_on_all(semiring):
    import numba

    from slam_ogm.core.grid import GridSpec
    from slam_ogm.graph.tracing import trace_rays
    from slam_ogm.model.sensor import SensorModel
    from slam_ogm.sim.simulator import simulate
    from slam_ogm.solvers import Stop, solve

    scans = simulate("cave", seconds=6, seed=2, progress=False)
    graph = trace_rays(scans, GridSpec.from_scans(scans, 0.1))
    both = solve(f"bp-{semiring}", graph, SensorModel(), stop=Stop(max_iters=5))
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        one = solve(f"bp-{semiring}", graph, SensorModel(), stop=Stop(max_iters=5))
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(one.state.messages, both.state.messages)
    np.testing.assert_array_equal(one.labels, both.labels)
    assert one.energy == both.energy


def test_warm_sweeps_are_max_product_sweeps_then_sum_product_from_their_messages():
    graph = loopy_graph()
    opts = {"tol": 0.0}
    warm = solve(graph, SOFT_PCSM, BPOptions(semiring="sum", warm_sweeps=3, **opts), Stop(max_iters=10, converge_tol=0.0))
    first = solve(graph, SOFT_PCSM, BPOptions(semiring="max", **opts), Stop(max_iters=3, converge_tol=0.0))
    rest = solve(graph, SOFT_PCSM, BPOptions(semiring="sum", **opts), Stop(max_iters=7, converge_tol=0.0),
                 init_state=first.state)
    np.testing.assert_allclose(warm.state.messages, rest.state.messages, atol=1e-5)
    np.testing.assert_allclose(warm.marginals, rest.marginals, atol=1e-6)
    cold = solve(graph, SOFT_PCSM, BPOptions(semiring="sum", **opts), Stop(max_iters=10, converge_tol=0.0))
    assert not np.allclose(warm.state.messages, cold.state.messages, atol=1e-5)


def test_warm_sweeps_reach_the_exact_marginals_on_a_tree():
    graph = graph_from_rays([[0, 1, 2], [3, 4, 2], [5, 2, 6]], 7, hit=[True, True, False])
    res = solve(graph, SOFT_PCSM, BPOptions(semiring="sum", warm_sweeps=2, damping=0.0, tol=1e-7),
                Stop(max_iters=200, converge_tol=0.0))
    assert res.info["converged"] and res.info["iterations"] > 2
    np.testing.assert_allclose(res.marginals, exact_marginals(graph, SOFT_PCSM), atol=2e-6)


def _ray_of_edges(graph) -> np.ndarray:
    return np.repeat(np.arange(graph.n_rays), np.diff(graph.ray_ptr))


@pytest.mark.parametrize("semiring", ["max", "sum"])
def test_active_rays_update_those_factors_alone_and_then_those_through_flipped_cells(semiring):
    graph = loopy_graph()
    first = solve(graph, SOFT_PCSM, BPOptions(semiring=semiring), Stop(max_iters=3, converge_tol=0.0))
    every = np.ones(graph.n_rays, dtype=bool)
    one = Stop(max_iters=1, converge_tol=0.0)
    plain = solve(graph, SOFT_PCSM, BPOptions(semiring=semiring), one, init_state=first.state)
    all_active = solve(graph, SOFT_PCSM, BPOptions(semiring=semiring), one,
                       init_state=replace(first.state, active_rays=every))
    np.testing.assert_array_equal(all_active.state.messages, plain.state.messages)
    active = np.zeros(graph.n_rays, dtype=bool)
    active[[0, 3]] = True
    res = solve(graph, SOFT_PCSM, BPOptions(semiring=semiring, tol=0.0), one,
                init_state=replace(first.state, active_rays=active))
    kept = ~active[_ray_of_edges(graph)]
    np.testing.assert_array_equal(res.state.messages[kept], first.state.messages[kept])  # untouched
    assert not np.array_equal(res.state.messages[~kept], first.state.messages[~kept])
    if semiring == "max":  # the flood's own sum over active and kept factors, traced at its second sweep
        two = solve(graph, SOFT_PCSM, BPOptions(semiring=semiring, tol=0.0), Stop(max_iters=2, converge_tol=0.0),
                    init_state=replace(first.state, active_rays=active))
        assert two.trace[two.trace[:, 2] == 1, 3][0] == pytest.approx(energy(graph, SOFT_PCSM, res.labels))


def test_active_rays_spread_through_the_cells_a_sweep_flips():
    # ray 0 alone is active; its reading at cell 3 flips that cell, which ray 1 crosses: ray 1 takes part
    # from the second sweep on; ray 2 shares no cell with either and keeps its messages
    graph = graph_from_rays([[0, 1, 2, 3], [4, 3, 5], [6, 7, 8]], 9)
    state = BPState(messages=np.zeros(graph.n_edges, dtype=np.float32), signature=edge_signature(graph))
    active = np.array([True, False, False])
    one = solve(graph, SOFT_PCSM, BPOptions(tol=0.0), Stop(max_iters=1, converge_tol=0.0),
                init_state=replace(state, active_rays=active))
    two = solve(graph, SOFT_PCSM, BPOptions(tol=0.0), Stop(max_iters=2, converge_tol=0.0),
                init_state=replace(state, active_rays=active))
    assert active.tolist() == [True, False, False]  # the caller's array is left as it was
    ray = _ray_of_edges(graph)
    assert one.labels[3] == 1 and not one.state.messages[ray == 1].any()  # flipped by the first sweep
    assert two.state.messages[ray == 1].any() and not two.state.messages[ray == 2].any()


def test_undamped_rays_take_their_first_update_whole_and_are_damped_after(small_cave):
    graph, last_two = small_cave
    model = SensorModel("pcsm")
    before = solve(graph, model, BPOptions(semiring="max"), Stop(max_iters=4, converge_tol=0.0))
    msg = before.state.messages.copy()
    ray = _ray_of_edges(graph)
    fresh = last_two[ray]
    msg[fresh] = 0.0  # the last two scans' rays just traced: their messages know nothing
    state = BPState(messages=msg, signature=edge_signature(graph))
    # flooding: a residual solve's second sweep would leave the settled factors out, a fresh solve's would not
    run = lambda damping, iters, **extra: solve(graph, model, BPOptions(semiring="max", damping=damping,
                                                                        schedule="flood"),
                                                Stop(max_iters=iters, converge_tol=0.0),
                                                init_state=replace(state, messages=msg.copy(), **extra))
    damped, whole = run(0.5, 1), run(0.0, 1)
    undamped_given = last_two.sum()
    mixed = run(0.5, 1, undamped_rays=last_two)
    assert not np.array_equal(damped.state.messages[fresh], whole.state.messages[fresh])
    np.testing.assert_array_equal(mixed.state.messages[fresh], whole.state.messages[fresh])
    np.testing.assert_array_equal(mixed.state.messages[~fresh], damped.state.messages[~fresh])
    # from the second sweep on they are damped like the others: the second sweep starts from the first's state
    two = run(0.5, 2, undamped_rays=last_two)
    again = solve(graph, model, BPOptions(semiring="max", damping=0.5, schedule="flood"),
                  Stop(max_iters=1, converge_tol=0.0),
                  init_state=replace(mixed.state, messages=mixed.state.messages.copy()))
    np.testing.assert_array_equal(two.state.messages, again.state.messages)
    assert last_two.sum() == undamped_given  # the caller's flags are left as they were


def test_active_rays_of_the_wrong_length_are_one_line():
    graph = loopy_graph()
    with pytest.raises(UserError, match="marks 2 rays; the graph has"):
        solve(graph, SOFT_PCSM, init_state=BPState(messages=np.zeros(graph.n_edges, dtype=np.float32),
                                                   signature=edge_signature(graph),
                                                   active_rays=np.ones(2, dtype=bool)))


@pytest.fixture(scope="module")
def small_cave():
    """A small simulated cave's ray graph (0.2 m cells) and the rays of its last two scans, as after adding them."""
    from slam_ogm.core.grid import GridSpec
    from slam_ogm.graph.tracing import trace_rays
    from slam_ogm.sim.simulator import simulate

    scans = simulate("cave", seconds=6, seed=1, progress=False)
    graph = trace_rays(scans, GridSpec.from_scans(scans, 0.2))
    active = np.zeros(graph.n_rays, dtype=bool)
    active[graph.scan_ptr[-3]:] = True
    return graph, active


def test_the_traced_energy_of_an_incremental_solve_is_the_labels_energy_at_every_sweep(small_cave):
    # only the first sweep sums every ray's energy; later ones re-sum the active rays alone: the trace must
    # still be each sweep's labels' energy (checked against the exact energy a run ending there traces last)
    graph, active = small_cave
    model = tiny_beam_model()
    cold = solve(graph, model, BPOptions(), Stop(max_iters=3, converge_tol=0.0))
    state = replace(cold.state, active_rays=active)
    for sweeps in range(1, 6):
        ends = solve(graph, model, BPOptions(tol=0.0), Stop(max_iters=sweeps, converge_tol=0.0), init_state=state)
        longer = solve(graph, model, BPOptions(tol=0.0), Stop(max_iters=sweeps + 1, converge_tol=0.0),
                       init_state=state)
        last_labels = (ends.state.beliefs < 0).astype(np.uint8)  # the labels of its last sweep
        assert ends.trace[-1, 2] == sweeps
        assert ends.trace[-1, 3] == pytest.approx(energy(graph, model, last_labels), rel=1e-12)
        assert longer.trace[longer.trace[:, 2] == sweeps, 3][0] == pytest.approx(ends.trace[-1, 3], rel=1e-12)


@pytest.mark.parametrize("semiring", ["max", "sum"])
def test_an_in_place_solve_keeps_its_given_beliefs_the_cell_sums_of_its_messages(small_cave, semiring):
    # handed over (in_place), the messages are updated where they are and the beliefs by the active rays' edges
    # alone: the same solve as one that copies the messages and sums every cell anew
    from slam_ogm.graph.parallel import cell_sums

    graph, active = small_cave
    model = tiny_beam_model()
    options = BPOptions(semiring=semiring, tol=0.0)
    cold = solve(graph, model, options, Stop(max_iters=3, converge_tol=0.0))
    five = Stop(max_iters=5, converge_tol=0.0)
    copied = solve(graph, model, options, five, init_state=replace(cold.state, active_rays=active))
    given = replace(cold.state, messages=cold.state.messages.copy(), beliefs=cold.state.beliefs.copy(),
                    active_rays=active, in_place=True)
    in_place = solve(graph, model, options, five, init_state=given)
    assert np.shares_memory(in_place.state.messages, given.messages)  # updated where they are
    np.testing.assert_allclose(in_place.state.messages, copied.state.messages, rtol=1e-5, atol=1e-5)
    sums = np.zeros(graph.n_cells)
    cell_sums(graph.ray_cells, in_place.state.messages, sums)
    np.testing.assert_allclose(in_place.state.beliefs, sums, rtol=1e-9, atol=1e-9)
    assert in_place.energy == pytest.approx(copied.energy, rel=1e-9)


def test_an_incremental_solve_marks_the_rays_still_settling_and_keeps_the_others_flags(small_cave):
    graph, active = small_cave
    model = tiny_beam_model()
    cold = solve(graph, model, BPOptions(), Stop(max_iters=60, converge_tol=0.0))
    state = replace(cold.state, active_rays=active, unsettled_rays=np.ones(graph.n_rays, dtype=bool))
    res = solve(graph, model, BPOptions(tol=0.0), Stop(max_iters=20, converge_tol=0.0), init_state=state)
    flags = res.state.unsettled_rays
    assert flags[active].mean() < 0.2  # updated 20 times from settled messages: settled
    assert flags[~active].mean() > 0.8  # most were never updated: their flags are the ones given


def test_a_residual_solve_traces_each_sweeps_labels_energy(small_cave):
    # after its first sweep a residual solve updates, and re-sums the energies of, only the factors still settling
    # and those through a flipped cell: each trace row must still be the exact energy of that sweep's labels
    graph, _ = small_cave
    model = tiny_beam_model()
    options = BPOptions(semiring="max", schedule="residual", tol=0.0)
    for sweeps in range(2, 9, 3):
        ends = solve(graph, model, options, Stop(max_iters=sweeps, converge_tol=0.0))
        last_labels = (ends.state.beliefs < 0).astype(np.uint8)
        assert ends.trace[-1, 3] == pytest.approx(energy(graph, model, last_labels), rel=1e-12)
        assert ends.energy == pytest.approx(energy(graph, model, ends.labels), rel=1e-12)


def test_a_residual_solve_leaves_the_settled_factors_out_and_reaches_floodings_energy(small_cave):
    graph, _ = small_cave
    model = SensorModel("pcsm")
    stop = Stop(max_iters=25, converge_tol=0.0)
    flood = solve(graph, model, BPOptions(semiring="max", schedule="flood", tol=0.0), stop)
    residual = solve(graph, model, BPOptions(semiring="max", schedule="residual", tol=0.0), stop)
    swept = residual.info["swept_edges"]
    assert swept[0] == graph.n_edges and (flood.info["swept_edges"] == graph.n_edges).all()
    assert swept.sum() < 0.6 * flood.info["swept_edges"].sum()  # the settled factors are left out
    assert residual.energy <= flood.energy * (1 + 1e-3)
    assert np.mean(residual.labels != flood.labels) < 0.01


@pytest.mark.parametrize("make", TREES.values(), ids=TREES.keys())
def test_a_residual_solve_says_its_messages_settled_only_after_a_sweep_of_every_factor(make):
    # a sweep of some factors cannot vouch for the others': convergence is claimed by a sweep of all, at the
    # flooding fixed point (these trees' exact minimum)
    graph, model = make(), tiny_beam_model()
    stop = Stop(max_iters=200, converge_tol=0.0)
    res = solve(graph, model, BPOptions(semiring="max", schedule="residual", tol=1e-6), stop)
    flood = solve(graph, model, BPOptions(semiring="max", schedule="flood", tol=1e-6), stop)
    assert res.info["stopped_by"] == flood.info["stopped_by"] == "messages settled"
    assert res.info["swept_edges"][-1] == graph.n_edges
    np.testing.assert_array_equal(res.labels, flood.labels)
    assert res.energy == pytest.approx(all_energies(graph, model)[1].min(), abs=1e-9)


def test_a_sample_start_spreads_the_sample_maps_beliefs_over_the_rays_and_takes_them_whole(small_cave, monkeypatch):
    graph, _ = small_cave
    model = SensorModel("pcsm")
    monkeypatch.setattr(bp, "START_RAYS", graph.n_rays // 3)  # the small cave's sample: every 4th scan
    k = -(-graph.n_rays // bp.START_RAYS)
    sample = graph.of_scans(np.arange(0, graph.n_scans, k))
    alone = solve(sample, model, BPOptions(semiring="max", start="cold"), Stop(max_iters=bp.START_SWEEPS))
    # the guess written out apart: each cell's sample belief over the sample's edges through it
    through = np.bincount(sample.ray_cells, minlength=graph.n_cells)
    guess = np.where(through > 0, alone.state.beliefs / np.maximum(through, 1), 0.0).astype(np.float32)
    one_sweep = Stop(max_iters=1, converge_tol=0.0)
    started = solve(graph, model, BPOptions(semiring="max", schedule="flood"), one_sweep)
    assert started.info["start"] == {"from": "sample", "every_kth_scan": k, "rays": sample.n_rays,
                                     "sweeps": alone.info["iterations"], "energy": alone.energy}
    whole = solve(graph, model, BPOptions(semiring="max", schedule="flood", damping=0.0, start="cold"), one_sweep,
                  init_state=BPState(messages=guess[graph.ray_cells], signature=edge_signature(graph)))
    np.testing.assert_array_equal(started.state.messages, whole.state.messages)  # its first update taken whole
    cold = solve(graph, model, BPOptions(semiring="max", schedule="flood", start="cold"), one_sweep)
    assert cold.info["start"] == "cold" and started.energy < cold.energy  # a map from the first sweep on


def test_a_sample_start_from_a_map_made_elsewhere_is_the_solve_that_maps_the_sample_itself(small_cave, monkeypatch):
    """start_from_map (the model choice's map of its fitting scans, mapping.selection) given the sample's own map:
    the same solve, sweep for sweep, as the one that maps its sample; refused where no sample start would run."""
    graph, _ = small_cave
    model = SensorModel("pcsm")
    monkeypatch.setattr(bp, "START_RAYS", graph.n_rays // 3)
    k = -(-graph.n_rays // bp.START_RAYS)
    sample = graph.of_scans(np.arange(0, graph.n_scans, k))
    options = BPOptions(semiring="max")
    alone = solve(sample, model, replace(options, start="cold"), Stop(max_iters=bp.START_SWEEPS))
    per_cell = bp.sample_beliefs(sample, alone.state.beliefs)
    stop = Stop(max_iters=6, converge_tol=0.0)
    own = solve(graph, model, options, stop)
    given = solve(graph, model, options, stop,
                  init_state=bp.start_from_map(graph, options, per_cell, {"made_by": "a test", "rays": sample.n_rays}))
    np.testing.assert_array_equal(given.state.messages, own.state.messages)
    np.testing.assert_array_equal(given.trace[:, 3], own.trace[:, 3])
    np.testing.assert_array_equal(given.labels, own.labels)
    assert given.info["start"] == {"from": "sample", "made_by": "a test", "rays": sample.n_rays}
    assert bp.start_from_map(graph, replace(options, start="cold"), per_cell, {}) is None
    assert bp.start_from_map(graph, options, per_cell[:-1], {}) is None  # another grid's map
    assert bp.start_from_map(sample.of_scans(np.arange(2)), options, per_cell, {}) is None  # no larger than a sample


def test_a_sample_start_is_max_products_alone():
    with pytest.raises(UserError, match="fixes option start"):
        get_method("bp-sum").options({"start": "sample"})
    assert solve(loopy_graph(), SOFT_PCSM, BPOptions(semiring="max")).info["start"] == "cold"  # too few rays
