"""Block-coordinate ascent on the ray dual (solvers/srmp.py) against brute force on tiny graphs."""

from __future__ import annotations

import numpy as np
import pytest
from numba import njit

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model import factors
from slam_ogm.model.factors import ray_energies
from slam_ogm.model.messages import ray_min_marginals
from slam_ogm.model.tables import energy, graph_args
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import Stop, get_method, srmp
from slam_ogm.solvers.srmp import SRMPOptions
from tests.oracle import all_labellings, exact_minimum, tiny_beam_model, tiny_chord_model

MODELS = {"pcsm": SensorModel("pcsm"), "gsm": SensorModel("gsm", sigma=0.7, gsm_free_energy=6.0),
          "beam": tiny_beam_model(), "beam-chord": tiny_chord_model()}


# ----------------------------------------------------------------------------------------------
# brute force over one ray
# ----------------------------------------------------------------------------------------------

def one_ray(model, n: int, hit: bool, rng) -> tuple:
    dists = np.sort(rng.uniform(0.1, n, size=n))
    graph = graph_from_rays([list(range(n))], n, hit=[hit], dists=[dists.tolist()])
    ga = graph_args(graph, model)
    g = np.empty(n)
    a = ray_energies(ga, 0, g)
    return ga, g, a


def brute_min_marginals(g, a, d) -> tuple[np.ndarray, float]:
    """(min over x_k = 1) - (min over x_k = 0) of theta + d.x for every k, and the minimum."""
    xs = all_labellings(d.shape[0])
    n = xs.shape[1]
    first = np.where(xs.any(axis=1), xs.argmax(axis=1), n)
    cost = np.where(first < n, g[np.minimum(first, n - 1)], a) + xs @ d
    return np.array([cost[xs[:, k] == 1].min() - cost[xs[:, k] == 0].min() for k in range(n)]), float(cost.min())


def random_differences(n: int, rng) -> np.ndarray:
    """float32 unary differences: small, beyond the factor's range, exactly zero."""
    d = rng.normal(size=n) * rng.choice([0.5, 5.0, 1000.0], size=n)
    d[rng.random(n) < 0.2] = 0.0
    return d.astype(np.float32)


@njit
def _run_ray(ga, r, inward, omega, write, beliefs=True):
    """One update of ray 0 with nothing to absorb (u = 0), pushing omega of each min-marginal:
    (minimum before, minimum after, min-marginals, u, belief)."""
    n = ga[1][1] - ga[1][0]
    u = np.zeros(n)
    belief = np.zeros(n)
    push = np.full(n, omega)
    g = np.empty(n)
    q = np.empty(n)
    h = np.empty(n)
    d = np.empty(n)
    mm = np.empty(n)
    rem = np.zeros(1, dtype=np.int32)
    dual = srmp.Dual(r, u, belief)
    shares = srmp.Shares(q, rem, push)  # nothing absorbed: share_of is never read
    scratch = srmp.Scratch(g, q, h, d, mm)
    mode = srmp.RayMode(False, False, write, beliefs)
    if inward and write:
        v = srmp._ray_inward(ga, 0, dual, shares, mode, scratch)
    else:
        v = srmp._ray_outward(ga, 0, dual, shares, mode, scratch)
    return v[0], v[1], mm, u, belief


@pytest.mark.parametrize("kind", ["pcsm", "gsm"])
def test_min_marginals_and_minimum_match_brute_force(kind):
    rng = np.random.default_rng(1)
    for _ in range(150):
        n = int(rng.integers(1, 8))
        ga, g, a = one_ray(MODELS[kind], n, bool(rng.random() < 0.7), rng)
        d = random_differences(n, rng)
        want, minimum = brute_min_marginals(g, a, d.astype(np.float64))
        v, after, mm, _, _ = _run_ray(ga, d.copy(), False, 0.0, False)
        assert v == pytest.approx(minimum, rel=1e-12, abs=1e-9) and after == v
        np.testing.assert_allclose(mm, want, rtol=1e-12, atol=1e-9)
        out = np.empty(n)  # the shared kernel agrees
        work = np.empty(2 * n + 2)
        ray_min_marginals(g, a, d.astype(np.float64), n, True, out, work)
        np.testing.assert_allclose(mm, out, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("kind", ["pcsm", "gsm"])
@pytest.mark.parametrize("inward", [False, True])
def test_sequential_push_matches_brute_force_and_keeps_the_bound(kind, inward):
    """Cell by cell along the ray, omega times the residual's fresh min-marginal moves to the cell."""
    rng = np.random.default_rng(2 + inward)
    for _ in range(150):
        n = int(rng.integers(1, 8))
        ga, g, a = one_ray(MODELS[kind], n, bool(rng.random() < 0.7), rng)
        d = random_differences(n, rng)
        omega = float(rng.choice([1.0, 1.0, 0.0, 0.3, 0.5, 0.9]))
        full = omega == 1.0
        r = d.copy()
        before_push, after_push, mm, u, belief = _run_ray(ga, r, inward, omega, True)
        residual = d.astype(np.float64).copy()
        pushed = np.empty(n)
        for k in (range(n - 1, -1, -1) if inward else range(n)):
            pushed[k] = brute_min_marginals(g, a, residual)[0][k]
            residual[k] -= omega * pushed[k]
        np.testing.assert_allclose(mm, pushed, rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(r, residual, rtol=1e-6, atol=1e-3)  # r is stored as float32
        np.testing.assert_allclose(u + r, d, rtol=0, atol=1e-9 * max(1.0, float(np.abs(d).max())))
        before = brute_min_marginals(g, a, d.astype(np.float64))[1]
        after = brute_min_marginals(g, a, r.astype(np.float64))[1] + np.minimum(u, 0.0).sum()
        rounding = n * 2.0 ** -23 * max(1.0, abs(before), float(np.abs(d).max()), float(np.abs(r).max()))  # float32 r
        assert after >= before - rounding
        # the minima the update returns: before its push, and after it from the stored float32 r
        assert before_push == pytest.approx(before, rel=1e-12, abs=1e-9)
        assert after_push == pytest.approx(brute_min_marginals(g, a, r.astype(np.float64))[1], rel=1e-12, abs=1e-9)
        # the belief: the updated factor's min-marginals
        np.testing.assert_allclose(belief, brute_min_marginals(g, a, r.astype(np.float64))[0], rtol=1e-9, atol=1e-6)
        # without the belief pass: the same push, the same minima, belief untouched
        r_bare = d.copy()
        bare = _run_ray(ga, r_bare, inward, omega, True, False)
        assert (bare[0], bare[1]) == (before_push, after_push)
        np.testing.assert_array_equal(r_bare, r)
        np.testing.assert_array_equal(bare[3], u)
        assert not bare[4].any()
        if full:
            assert after == pytest.approx(before, abs=rounding)


# ----------------------------------------------------------------------------------------------
# whole solver on tiny graphs
# ----------------------------------------------------------------------------------------------

def random_graph(rng, n_cells: int, n_rays: int):
    """Rays over a handful of shared cells, in random orders: loops, conflicts, ties."""
    rays = [rng.permutation(n_cells)[: rng.integers(1, min(n_cells, 5) + 1)].tolist() for _ in range(n_rays)]
    return graph_from_rays(rays, n_cells, hit=(rng.random(n_rays) < 0.75).tolist())


def identity_residual(graph, r, u) -> float:
    """max over cells of |u_k + sum_f r_fk|: the reparametrisation identity."""
    sums = np.bincount(graph.ray_cells, weights=r.astype(np.float64), minlength=graph.n_cells)
    return float(np.abs(u + sums).max())


@pytest.mark.parametrize("kind", ["pcsm", "gsm"])
def test_bound_never_drops_and_brackets_the_exact_minimum(kind):
    rng = np.random.default_rng(4)
    model = MODELS[kind]
    for _ in range(25):
        graph = random_graph(rng, int(rng.integers(3, 9)), int(rng.integers(2, 7)))
        exact, _ = exact_minimum(graph, model)
        trail: list = []
        res = srmp.solve(graph, model, SRMPOptions(), Stop(max_iters=12, converge_tol=0.0), trail=trail)
        steps = np.concatenate(trail)
        # exact arithmetic never lowers D; storing r as float32 may, by an ulp of |r| per edge
        scale = graph.n_edges * 2.0 ** -23 * max(1.0, abs(exact), float(np.abs(res.state.reparam).max()))
        # every single factor update, and from sweep to sweep (each trail starts at the exact bound)
        for sweep in trail:
            assert np.all(np.diff(sweep) >= -scale), np.diff(sweep).min()
        assert np.all(np.diff(np.array([t[0] for t in trail] + [res.info["bounds"][-1]])) >= -scale)
        # the incremental trail agrees with the bound recomputed from r after each sweep
        np.testing.assert_allclose([t[-1] for t in trail], res.info["bounds"], rtol=1e-9, atol=1e-9)
        assert steps.max() <= exact + scale
        assert res.bound <= exact + scale <= res.energy + 2 * scale
        assert res.energy == pytest.approx(energy(graph, model, res.labels), rel=1e-12)


def tree_graphs(rng):
    """One ray; two rays sharing one cell; a chain of rays each sharing one cell with the next."""
    n = int(rng.integers(1, 7))
    yield graph_from_rays([list(range(n))], n, hit=[bool(rng.random() < 0.7)])
    a, b = int(rng.integers(1, 5)), int(rng.integers(1, 5))
    second = list(range(a, a + b - 1))
    second.insert(int(rng.integers(0, b)), int(rng.integers(0, a)))
    yield graph_from_rays([list(range(a)), second], a + b - 1, hit=(rng.random(2) < 0.7).tolist())
    rays, n_cells, own = [], 0, None
    for _ in range(int(rng.integers(2, 5))):
        k = int(rng.integers(1, 4))
        cells = list(range(n_cells, n_cells + k))
        if own is not None:
            cells.insert(int(rng.integers(0, k + 1)), int(rng.choice(own)))
        own = list(range(n_cells, n_cells + k))
        n_cells += k
        rays.append(cells)
    yield graph_from_rays(rays, n_cells, hit=(rng.random(len(rays)) < 0.7).tolist())


@pytest.mark.parametrize("kind", ["pcsm", "gsm"])
def test_bound_is_exact_on_trees(kind):
    rng = np.random.default_rng(5)
    model = MODELS[kind]
    for _ in range(20):
        for graph in tree_graphs(rng):
            exact, _ = exact_minimum(graph, model)
            res = srmp.solve(graph, model, SRMPOptions(), Stop(max_iters=40, converge_tol=0.0))
            assert res.bound == pytest.approx(exact, rel=1e-6, abs=1e-6)
            assert res.energy >= exact - 1e-9


def test_reparametrisation_identity_holds_through_the_sweeps():
    """The sweep's own bookkeeping (before the bound recomputes u) keeps u + sum_f r_fk = 0."""
    rng = np.random.default_rng(6)
    model = MODELS["gsm"]
    graph = random_graph(rng, 8, 6)
    ga = graph_args(graph, model)
    max_len = int(factors.max_ray_length(graph.ray_ptr))
    r = np.zeros(graph.n_edges, dtype=np.float32)
    u = np.zeros(graph.n_cells)
    belief = np.zeros(graph.n_cells)
    degree = np.bincount(graph.ray_cells, minlength=graph.n_cells).astype(np.int32)
    share_of = 1.0 / np.maximum(np.arange(degree.max() + 1, dtype=np.float64), 1.0)
    remaining = np.empty(graph.n_cells, dtype=np.int32)
    with srmp.Workers(2) as workers:
        blocks = srmp._Blocks(graph, workers)
        plan = blocks.plan
        for sweep in range(8):
            remaining[:] = degree
            push = srmp.push_fractions(degree, 0.7 if sweep > 4 else 1.0)
            shares = share_of if sweep >= 2 else np.ones_like(share_of)  # the first two absorb u whole
            srmp.sweep(blocks, ga, max_len, srmp.Dual(r, u, belief), srmp.Shares(shares, remaining, push),
                       sweep % 2 == 1, sweep % 2 == 1 or sweep < 2)
            assert identity_residual(graph, r, u) <= 1e-9 * max(1.0, float(np.abs(r).max()))
            assert np.all(remaining == 0)
    # ... and so the energy decomposes exactly over the reparametrised terms, for every labelling
    for x in all_labellings(graph.n_cells)[:: 7]:
        split = float(u @ x)
        for f in range(graph.n_rays):
            cells = graph.ray_cells[graph.ray_ptr[f]:graph.ray_ptr[f + 1]]
            sub = graph_from_rays([list(range(len(cells)))], len(cells), hit=[bool(graph.hit[f])],
                                  dists=[(graph.ray_dist[graph.ray_ptr[f]:graph.ray_ptr[f + 1]]
                                          * graph.dist_scale).tolist()], ranges=[float(graph.ray_range[f])])
            split += energy(sub, model, x[cells]) + float(r[graph.ray_ptr[f]:graph.ray_ptr[f + 1]] @ x[cells])
        assert split == pytest.approx(energy(graph, model, x), rel=1e-6, abs=1e-3)


def test_warm_start_from_a_prefix_graph_is_a_valid_bound():
    rng = np.random.default_rng(7)
    model = MODELS["pcsm"]
    n_cells = 9
    rays = [rng.permutation(n_cells)[: rng.integers(2, 6)].tolist() for _ in range(9)]
    hit = (rng.random(9) < 0.75).tolist()
    prefix = graph_from_rays(rays[:6], n_cells, hit=hit[:6])
    whole = graph_from_rays(rays, n_cells, hit=hit)
    before = srmp.solve(prefix, model, SRMPOptions(), Stop(max_iters=6, converge_tol=0.0))
    warm = srmp.solve(whole, model, SRMPOptions(), Stop(max_iters=6, converge_tol=0.0), init_state=before.state)
    exact, _ = exact_minimum(whole, model)
    assert warm.info["initial_bound"] <= exact + 1e-9
    assert warm.bound <= exact + 1e-9 <= warm.energy + 1e-9
    assert identity_residual(whole, warm.state.reparam, warm.state.unary) <= 1e-6
    # the prefix's multipliers are where they were, the new rays start at zero
    cold_start = srmp.warm_reparam(whole, before.state)
    np.testing.assert_array_equal(cold_start[: prefix.n_edges], before.state.reparam)
    assert not cold_start[prefix.n_edges:].any()
    with pytest.raises(UserError):  # a state from a graph that is not a prefix
        srmp.solve(prefix, model, SRMPOptions(), Stop(max_iters=1, converge_tol=0.0), init_state=warm.state)
    other = graph_from_rays([list(reversed(r)) for r in rays], n_cells, hit=hit)
    with pytest.raises(UserError):
        srmp.solve(other, model, SRMPOptions(), Stop(max_iters=1, converge_tol=0.0), init_state=before.state)


def test_deterministic_and_registered():
    rng = np.random.default_rng(8)
    graph = random_graph(rng, 8, 7)
    model = MODELS["pcsm"]
    a = get_method("srmp").solve(graph, model, stop=Stop(max_iters=7, converge_tol=0.0))
    b = srmp.solve(graph, model, SRMPOptions(), Stop(max_iters=7, converge_tol=0.0))
    with pytest.raises(UserError, match="seed"):  # deterministic: it takes no seed
        get_method("srmp").options({"seed": 1})
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.state.reparam, b.state.reparam)
    np.testing.assert_array_equal(a.trace[:, 2:], b.trace[:, 2:])


def test_stopping_rules_and_options():
    rng = np.random.default_rng(9)
    graph = random_graph(rng, 6, 4)
    model = MODELS["pcsm"]
    res = srmp.solve(graph, model, SRMPOptions(), Stop(max_iters=3, converge_tol=0.0))
    assert res.trace.shape == (3, 5) and res.info["sweeps"] == 3
    assert np.all(np.diff(res.trace[:, 3]) <= 0) and np.all(np.diff(res.trace[:, 4]) >= 0)  # best so far
    tree = graph_from_rays([[0, 1, 2]], 3)
    assert srmp.solve(tree, model, SRMPOptions(),
                      Stop(max_iters=50, gap_tol=1e-9, converge_tol=0.0)).info["sweeps"] == 1  # exact: gap 0 at once
    assert srmp.solve(graph, model, SRMPOptions(),
                      Stop(max_iters=50, converge_tol=0.0), callback=lambda i, e, b: i < 2).info["sweeps"] == 2
    for bad in ({"omega": 0.0}, {"omega": 1.5}, {"icm_passes": -1}):
        with pytest.raises(UserError):
            SRMPOptions(**bad)


def test_icm_screen_matches_brute_force_flips():
    """The ray-major screen gives every cell's exact single-flip energy change."""
    rng = np.random.default_rng(10)
    for kind in ("pcsm", "gsm"):
        model = MODELS[kind]
        graph = random_graph(rng, 8, 7)
        ga = graph_args(graph, model)
        workers = srmp.Workers(1)
        degree = np.bincount(graph.ray_cells, minlength=graph.n_cells).astype(np.int32)
        polisher = srmp._Polisher(graph, ga, srmp._Blocks(graph, workers), degree)
        for _ in range(5):
            x = (rng.random(graph.n_cells) < 0.4).astype(np.uint8)
            base = energy(graph, model, x)
            assert polisher.screen(x) == pytest.approx(base, rel=1e-12)
            for i in range(graph.n_cells):
                y = x.copy()
                y[i] ^= 1
                assert polisher.gain[i] == pytest.approx(energy(graph, model, y) - base, abs=1e-9)
            polished = x.copy()
            e = polisher.polish(polished, 3)
            assert e == pytest.approx(energy(graph, model, polished)) and e <= base + 1e-9


def test_threads_give_the_same_run_and_a_valid_bound():
    """The blocks of a phase touch disjoint cells: 1 and 2 workers give the same run, bit for bit,
    and the bound carried through the sweep is D(r) recomputed from r alone."""
    from slam_ogm.core.grid import GridSpec
    from slam_ogm.graph.tracing import trace_rays
    from slam_ogm.sim.simulator import simulate

    scans = simulate("cave", seconds=6, seed=2, progress=False)
    graph = trace_rays(scans, GridSpec.from_scans(scans, 0.1))
    model = SensorModel()
    runs = [srmp.solve(graph, model, SRMPOptions(), Stop(max_iters=6, converge_tol=0.0), threads=t) for t in (1, 2, 2)]
    assert max(np.diff(srmp.plan_blocks(graph).phase_ptr)) >= 2  # the 2-worker runs do run blocks at once
    one = runs[0]
    for other in runs[1:]:
        np.testing.assert_array_equal(one.state.reparam, other.state.reparam)
        np.testing.assert_array_equal(one.labels, other.labels)
        np.testing.assert_array_equal(one.trace[:, 2:], other.trace[:, 2:])
    assert np.all(np.diff(one.info["bounds"]) >= 0)
    assert one.bound <= one.energy
    ga = graph_args(graph, model)
    with srmp.Workers(2) as workers:
        exact = srmp._exact_bound(srmp._Blocks(graph, workers), ga, int(factors.max_ray_length(graph.ray_ptr)),
                                  srmp.Dual(one.state.reparam, np.zeros(graph.n_cells), np.zeros(graph.n_cells)))
    assert one.info["bounds"][-1] == pytest.approx(exact, rel=1e-9)


def test_sweeps_without_a_decoding_skip_the_beliefs_and_change_nothing(monkeypatch):
    """Only a sweep followed by a decoding computes the beliefs. The run is the same, bit for bit,
    as one that computes them on every sweep; a time budget that ends on a sweep not due a
    decoding still decodes it (from beliefs recomputed from r), as an iteration limit there does."""
    from slam_ogm.core.grid import GridSpec
    from slam_ogm.graph.tracing import trace_rays
    from slam_ogm.sim.simulator import simulate
    from slam_ogm.solvers.base import Tracer

    scans = simulate("cave", seconds=6, seed=2, progress=False)  # tiny graphs decode the same from u alone
    graph = trace_rays(scans, GridSpec.from_scans(scans, 0.1))
    model = SensorModel()
    real_sweep = srmp.sweep
    asked = []

    def every_sweep(*args):
        asked.append(args[-1])
        real_sweep(*args[:-1], True)

    def solve(**stop):
        return srmp.solve(graph, model, SRMPOptions(), Stop(converge_tol=0.0, **stop))

    lean = solve(max_iters=20)
    with monkeypatch.context() as m:
        m.setattr(srmp, "sweep", every_sweep)
        full = solve(max_iters=20)
    assert False in asked and asked[-1]  # some sweeps were not due a decoding; the last one was
    np.testing.assert_array_equal(lean.state.reparam, full.state.reparam)
    np.testing.assert_array_equal(lean.labels, full.labels)
    assert lean.info["bounds"] == full.info["bounds"] and lean.info["polishes"] == full.info["polishes"]

    real_polish = srmp._Polisher.polish
    decoded = []

    def seen_polish(self, labels, passes):
        decoded.append(labels.copy())
        return real_polish(self, labels, passes)

    swept = []

    def counted_sweep(*args):
        swept.append(args[-1])
        real_sweep(*args)

    monkeypatch.setattr(srmp._Polisher, "polish", seen_polish)
    monkeypatch.setattr(srmp, "sweep", counted_sweep)
    for ends_at in [i + 1 for i, due in enumerate(asked) if not due][:3]:  # sweep counts not due a decoding
        decoded.clear()
        by_count = solve(max_iters=ends_at)
        by_iters = list(decoded)
        decoded.clear()
        swept.clear()
        with monkeypatch.context() as m:  # a clock that runs out once `ends_at` sweeps are done
            m.setattr(Tracer, "elapsed", lambda self: 1e9 if len(swept) >= ends_at else 0.0)
            by_time = solve(max_iters=20, max_seconds=60.0)
        assert by_time.info["stopped_by"] == "max_seconds" and swept == asked[:ends_at]  # the last: no beliefs
        assert len(decoded) == len(by_iters) and all(np.array_equal(a, b) for a, b in zip(decoded[:-1], by_iters))
        # the last decoding reads b recomputed from r: the same but for cells whose b is 0 up to rounding
        u, b = np.zeros(graph.n_cells), np.zeros(graph.n_cells)
        with srmp.Workers(1) as workers:
            srmp._exact_bound(srmp._Blocks(graph, workers), graph_args(graph, model),
                              int(factors.max_ray_length(graph.ray_ptr)), srmp.Dual(by_time.state.reparam, u, b))
        np.testing.assert_array_equal(decoded[-1], (graph.degree() > 0) & (b < 0))
        moved = decoded[-1] != by_iters[-1]
        assert np.all(np.abs(b[moved]) <= 1e-9 * np.abs(b).max())
        np.testing.assert_array_equal(by_time.state.reparam, by_count.state.reparam)
        assert by_time.energy == pytest.approx(energy(graph, model, by_time.labels), rel=1e-12)
        assert by_time.energy == pytest.approx(by_count.energy, rel=1e-3)
    # a budget the last sweep is expected to end (elapsed + the last sweep's time): that sweep adds the beliefs
    ends_at = [i + 1 for i, due in enumerate(asked) if not due][0]
    decoded.clear()
    by_count = solve(max_iters=ends_at)
    by_iters = list(decoded)
    decoded.clear()
    swept.clear()
    with monkeypatch.context() as m:
        m.setattr(Tracer, "elapsed", lambda self: 1e9 if len(swept) >= ends_at else
                  (60.0 - 1e-9 if len(swept) == ends_at - 1 else 0.0))
        by_time = solve(max_iters=20, max_seconds=60.0)
    assert by_time.info["stopped_by"] == "max_seconds" and swept == [*asked[:ends_at - 1], True]
    assert len(decoded) == len(by_iters) and all(np.array_equal(a, b) for a, b in zip(decoded, by_iters))
