"""Cross-check BP and DD against GTSAM's exact discrete inference (variable elimination) on the same graphs."""

from __future__ import annotations

import gtsam  # noqa: E402,F401 - a dependency: a missing gtsam fails here, it does not skip
import numpy as np
import pytest

from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.tables import energy
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import Stop, bp, dd, srmp
from slam_ogm.solvers.bp import BPOptions
from slam_ogm.solvers.dd import DDOptions
from slam_ogm.solvers.gtsam_discrete import discrete_map as gtsam_map
from slam_ogm.solvers.gtsam_discrete import discrete_marginals as gtsam_marginals
from slam_ogm.solvers.gtsam_discrete import first_hit_table, ray_bits, ray_graph_to_gtsam
from slam_ogm.solvers.srmp import SRMPOptions
from tests.energy_oracle import ray_table
from tests.oracle import all_energies, exact_marginals, exact_minimum, tiny_beam_model, tiny_chord_model

# Small energies (PCSM 1/3/5): exp(-theta) stays far from underflow, so GTSAM's products are exact enough.
PCSM_135 = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=3.0, e_other=5.0, e_miss_free=1.0)
GSM_SOFT = SensorModel("gsm", sigma=1.0, gsm_free_energy=3.0)
MODELS = {"pcsm-1-3-5": PCSM_135, "gsm": GSM_SOFT, "beam": tiny_beam_model(), "beam-chord": tiny_chord_model()}

TREES = {
    "one-ray": lambda: graph_from_rays([[0, 1, 2, 3, 4]], 5),
    "two-rays-one-cell": lambda: graph_from_rays([[0, 1, 2, 3], [4, 5, 2, 6, 7]], 8, hit=[True, False]),
    "crossings": lambda: graph_from_rays([[0, 1, 2], [3, 2, 4, 5], [6, 5, 7], [8, 7]], 9),
}


def loopy_graph():
    return graph_from_rays([[0, 1, 2, 3], [4, 1, 5, 6], [7, 2, 5, 8], [0, 4, 7], [3, 6, 8], [8, 5, 1]], 9,
                           hit=[True, True, True, False, True, True])


def to_gtsam(graph, model):
    """The package's conversion, with the factor tables from the independent oracle (tests/energy_oracle)."""
    return ray_graph_to_gtsam(graph, model, ray_table=ray_table)


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make", TREES.values(), ids=TREES.keys())
def test_sum_product_marginals_match_gtsam_on_trees(make, model):
    graph = make()
    want = gtsam_marginals(graph, to_gtsam(graph, model))
    np.testing.assert_allclose(want, exact_marginals(graph, model), atol=1e-9)  # the oracles agree
    res = bp.solve(graph, model, BPOptions(semiring="sum", tol=1e-7), Stop(max_iters=200, converge_tol=0.0))
    np.testing.assert_allclose(res.marginals, want, atol=2e-6)


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make", list(TREES.values()) + [loopy_graph], ids=list(TREES) + ["loopy"])
def test_map_matches_gtsam(make, model):
    graph = make()
    x = gtsam_map(graph, to_gtsam(graph, model))
    best, _ = exact_minimum(graph, model)
    assert energy(graph, model, x) == pytest.approx(best, abs=1e-9)
    res_dd = dd.solve(graph, model, DDOptions(step="polyak"), Stop(max_iters=400, converge_tol=0.0))
    assert res_dd.bound <= best + 1e-9
    res_srmp = srmp.solve(graph, model, SRMPOptions(), Stop(max_iters=100, converge_tol=0.0))
    assert res_srmp.bound <= best + 1e-6 * max(1.0, abs(best)) and res_srmp.energy >= best - 1e-9
    assert res_srmp.energy == pytest.approx(energy(graph, model, res_srmp.labels))
    if make is not loopy_graph:  # exactness is promised on trees only
        assert res_dd.energy == pytest.approx(best, abs=1e-9)
        assert res_srmp.energy == pytest.approx(best, abs=1e-9)
        _, es = all_energies(graph, model)
        if np.count_nonzero(np.isclose(es, best, atol=1e-9)) == 1:
            # with tied optima, per-cell decoding of max-marginals may mix two of them
            res_bp = bp.solve(graph, model, BPOptions(semiring="max", tol=1e-6), Stop(max_iters=100, converge_tol=0.0))
            assert res_bp.energy == pytest.approx(best, abs=1e-9)
            np.testing.assert_array_equal(res_bp.labels, x)
            np.testing.assert_array_equal(res_dd.labels, x)


@pytest.mark.parametrize("model", MODELS.values(), ids=MODELS.keys())
@pytest.mark.parametrize("make", list(TREES.values()) + [loopy_graph], ids=list(TREES) + ["loopy"])
def test_the_packages_own_tables_are_the_oracles(make, model):
    graph = make()
    for f in range(graph.n_rays):
        bits = ray_bits(int(graph.ray_ptr[f + 1] - graph.ray_ptr[f]))
        np.testing.assert_allclose(first_hit_table(graph, model, f, bits), ray_table(graph, model, f, bits),
                                   rtol=1e-12, atol=1e-12)
    default = ray_graph_to_gtsam(graph, model)  # the conversion users get, with the package's tables
    np.testing.assert_allclose(gtsam_marginals(graph, default), exact_marginals(graph, model), atol=1e-9)


def test_long_rays_are_refused():
    from slam_ogm.core.errors import UserError

    with pytest.raises(UserError, match="2\\^20"):
        ray_graph_to_gtsam(graph_from_rays([list(range(20))], 20), PCSM_135)
