"""The solver registry and the shared stop rule: typed options, fixed variants, one signature, convergence."""

from __future__ import annotations

import dataclasses
import inspect
import math
from dataclasses import fields

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.solve import run_solver
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import METHODS, Stop, bounded_methods, get_method, solve
from slam_ogm.solvers.base import Options, Tracer, option
from slam_ogm.solvers.shadows import fill_shadows

SOFT_PCSM = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=3.0, e_other=5.0, e_miss_free=1.0)


def small_graph():
    return graph_from_rays([[0, 1, 2, 3], [4, 1, 5], [6, 2, 7, 3], [0, 5, 7]], 9, hit=[True, True, True, False])


def test_every_method_has_the_shared_signature_and_documented_options():
    for method in METHODS.values():
        params = list(inspect.signature(method.solver).parameters)
        assert params[:4] == ["graph", "model", "options", "stop"], method.name
        assert {"callback", "init_state"} <= set(params)
        defaults = method.options()
        for f in fields(method.options_class):
            assert f.metadata["help"], (method.name, f.name)
            assert getattr(defaults, f.name) == method.fixed.get(f.name, f.default)
        for k, v in method.fixed.items():
            assert getattr(defaults, k) == v


def test_every_method_runs_through_the_registry_and_names_itself():
    graph = small_graph()
    for name in METHODS:
        res = solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=3))
        assert res.method == name
        assert res.info["stopped_by"]
        assert math.isnan(res.bound) != (name in bounded_methods())


def test_options_a_method_lacks_or_contradicting_its_variant_are_errors():
    with pytest.raises(UserError, match="does not apply to method bp-sum"):
        get_method("bp-sum").options({"alpha": 3.0})
    with pytest.raises(UserError, match="fixes option semiring"):
        get_method("bp-sum").options({"semiring": "max"})
    with pytest.raises(UserError, match="fixes option heat_map"):
        get_method("mh").solve(small_graph(), SOFT_PCSM, get_method("mh-heat").options())
    with pytest.raises(UserError, match="takes DDOptions"):
        get_method("dd").options(get_method("srmp").options())
    with pytest.raises(UserError, match="unknown method"):
        get_method("trws")


def test_seed_reaches_only_the_solvers_that_take_one():
    assert get_method("mh").options(seed=7).seed == 7
    assert get_method("bp-sum").options(seed=7).seed == 7
    assert not hasattr(get_method("dd").options(seed=7), "seed")


@pytest.mark.parametrize("method", [m for m in METHODS if m not in ("dd", "srmp")])
def test_a_gap_tolerance_is_refused_by_methods_without_a_bound(method):
    with pytest.raises(UserError, match="gap"):
        run_solver(small_graph(), MappingConfig(method=method, model=SOFT_PCSM, gap_tol=0.01))


def test_option_ranges_and_types_are_checked():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Toy(Options):
        solver = "toy"
        n: int = option(2, "a count", low=1)
        x: float = option(0.5, "a share", low=0.0, high=1.0, high_open=True)
        s: str = option("a", "a choice", choices=("a", "b"))

    assert Toy(n=3.0).n == 3 and isinstance(Toy(n=3.0).n, int) and isinstance(Toy(x=0).x, float)
    for bad in ({"n": 0}, {"n": 1.5}, {"n": True}, {"x": 1.0}, {"x": math.nan}, {"x": "0.3"}, {"s": "c"}):
        with pytest.raises(UserError, match="toy option"):
            Toy(**bad)


class _Flat(Options):
    solver = "flat"


def test_convergence_stops_when_the_best_energy_stalls_over_the_window():
    stop = Stop(max_iters=1000, converge_tol=1e-3, converge_window=5)
    tracer = Tracer(stop, _Flat())
    energies = [100.0, 90.0, 80.0, 79.99, 79.98, 79.97, 79.96, 79.95, 79.94, 79.93]
    go = [tracer.record(i + 1, e) for i, e in enumerate(energies)]
    # at iteration 8 the best energy 79.95 is within 0.1 % of iteration 3's 80.0
    assert go == [True] * 7 + [False] * 3 and tracer.stopped_by == "converged"
    off = Tracer(Stop(max_iters=1000, converge_tol=0.0), _Flat())
    assert all(off.record(i + 1, 100.0) for i in range(50))  # 0 disables it


def test_convergence_ends_a_default_run_before_its_iteration_limit():
    rng = np.random.default_rng(0)
    rays = [list(rng.permutation(40)[: rng.integers(3, 12)]) for _ in range(60)]
    graph = graph_from_rays(rays, 40, hit=list(rng.random(60) < 0.8))
    for name in ("dd", "srmp", "mh"):
        res = solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=500))
        assert res.info["stopped_by"] == "converged", name
        assert res.trace[-1, 2] < 500
        full = solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=500, converge_tol=0.0))
        assert full.info["stopped_by"] != "converged", name


def test_a_method_brings_its_own_convergence_rule_unless_the_stop_sets_one():
    from slam_ogm.solvers.bp import BPOptions
    from slam_ogm.solvers.dd import DDOptions

    assert Stop().converge_for(BPOptions()) == (1e-3, 5)
    assert Stop().converge_for(DDOptions()) == (1e-5, 10)
    assert Stop(converge_tol=0.0, converge_window=3).converge_for(BPOptions()) == (0.0, 3)
    creeping = [1000.0, 900.0] + [800.0 - 0.01 * k for k in range(30)]  # 1e-5 of it a sweep, after a drop
    bp_rule = Tracer(Stop(max_iters=100), BPOptions())
    assert sum(bp_rule.record(i + 1, e) for i, e in enumerate(creeping)) == 7  # stops 5 sweeps after the drop
    shared = Tracer(Stop(max_iters=100), DDOptions())
    assert all(shared.record(i + 1, e, 0.0) for i, e in enumerate(creeping[:12]))


def shadowed_graph():
    """Cell 2 is ray 0's return and lies on ray 1, so the ISM marks it occupied; cell 5 lies behind it on ray 1
    and no other ray sees it: a shadow, which the ISM labels free (ray 1 crossed it) and fill_shadows occupies."""
    return graph_from_rays([[0, 1, 2], [3, 2, 5, 4], [6, 7]], 8, hit=[True, True, False])


def test_every_methods_properties_are_what_it_does():
    graph = shadowed_graph()
    states = {name: solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=3)).state for name in METHODS}
    for name, method in METHODS.items():
        res = solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=3))
        assert math.isfinite(res.bound) == method.bounded == method.options_class.bounded, name
        if method.bounded:
            assert res.bound <= res.energy + 1e-9, name
        # a forward-model method's map has its shadows filled; the ISM's is its own
        config = MappingConfig(method=name, model=SOFT_PCSM, max_iters=3)
        raw = run_solver(graph, dataclasses.replace(config, fill_shadows=False)).labels
        filled = run_solver(graph, config).labels
        np.testing.assert_array_equal(filled, fill_shadows(graph, raw) if method.forward_model else raw)
        if not method.forward_model:
            assert not np.array_equal(fill_shadows(graph, raw), raw)  # the test can tell
        assert (res.state is not None) == method.warm_startable, name
        if not method.warm_startable:
            continue
        warm = solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=1), init_state=res.state)
        assert warm.labels.shape == (graph.n_cells,)
        # a local update names the rays it sweeps; no other method's state has room for them
        state_fields = {f.name for f in dataclasses.fields(res.state)}
        assert method.local_updates == ({"active_rays", "undamped_rays"} <= state_fields), name
        if method.local_updates:
            some = np.arange(graph.n_rays) == 2  # a ray through no cell of the others'
            local = dataclasses.replace(res.state, active_rays=some, undamped_rays=some)
            swept = solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=1), init_state=local)
            kept = np.repeat(~some, np.diff(graph.ray_ptr))
            np.testing.assert_array_equal(swept.state.messages[kept], res.state.messages[kept])
        for state in states.values():
            if state is not None and type(state) is not type(res.state):
                with pytest.raises(UserError, match="another solver"):
                    solve(name, graph, SOFT_PCSM, stop=Stop(max_iters=1), init_state=state)
