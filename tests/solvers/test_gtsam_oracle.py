"""Cross-check BP and DD against GTSAM's exact discrete inference (variable elimination) on the same graphs."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.factors import graph_args, max_ray_length, ray_energies
from slam_ogm.models import SensorModel
from slam_ogm.solvers import Stop, bp, dd
from slam_ogm.solvers.bp import BPOptions
from slam_ogm.solvers.dd import DDOptions
from slam_ogm.tinygraph import graph_from_rays
from tests.oracle import all_energies, exact_marginals, exact_minimum

gtsam = pytest.importorskip("gtsam")

# Small energies (PCSM 1/3/5): exp(-theta) stays far from underflow, so GTSAM's products are exact enough.
PCSM_135 = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=3.0, e_other=5.0, e_miss_free=1.0)
GSM_SOFT = SensorModel("gsm", sigma=1.0, gsm_free_energy=3.0)
MODELS = {"pcsm-1-3-5": PCSM_135, "gsm": GSM_SOFT}

TREES = {
    "one-ray": lambda: graph_from_rays([[0, 1, 2, 3, 4]], 5),
    "two-rays-one-cell": lambda: graph_from_rays([[0, 1, 2, 3], [4, 5, 2, 6, 7]], 8, hit=[True, False]),
    "crossings": lambda: graph_from_rays([[0, 1, 2], [3, 2, 4, 5], [6, 5, 7], [8, 7]], 9),
}


def loopy_graph():
    return graph_from_rays([[0, 1, 2, 3], [4, 1, 5, 6], [7, 2, 5, 8], [0, 4, 7], [3, 6, 8], [8, 5, 1]], 9,
                           hit=[True, True, True, False, True, True])


def to_gtsam(graph, model) -> "gtsam.DiscreteFactorGraph":
    """One DecisionTreeFactor per ray: table exp(-theta) over its cells, normalised per factor."""
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, scale = graph_args(graph, model)
    g = np.empty(max_ray_length(ray_ptr))
    fg = gtsam.DiscreteFactorGraph()
    for f in range(graph.n_rays):
        a = ray_energies(graph_args(graph, model), f, g)
        cells = ray_cells[ray_ptr[f]:ray_ptr[f + 1]]
        n = cells.shape[0]
        # GTSAM's table runs over the first key slowest: row j sets cell k to bit n-1-k of j
        bits = (np.arange(2**n)[:, None] >> np.arange(n - 1, -1, -1)) & 1
        first = np.where(bits.any(axis=1), bits.argmax(axis=1), n)
        theta = np.where(first < n, g[np.minimum(first, n - 1)], a)
        p = np.exp(-(theta - theta.min()))
        keys = gtsam.DiscreteKeys()
        for c in cells:
            keys.push_back((int(c), 2))
        fg.push_back(gtsam.DecisionTreeFactor(keys, (p / p.sum()).tolist()))
    return fg


def gtsam_marginals(graph, fg) -> np.ndarray:
    marginals = gtsam.DiscreteMarginals(fg)
    out = np.full(graph.n_cells, 0.5)
    for c in np.unique(graph.ray_cells):
        out[c] = marginals.marginalProbabilities((int(c), 2)).ravel()[1]
    return out


def gtsam_map(graph, fg) -> np.ndarray:
    values = fg.optimize()
    out = np.zeros(graph.n_cells, dtype=np.uint8)
    for c in np.unique(graph.ray_cells):
        out[c] = values[int(c)]
    return out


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
    from slam_ogm.factors import energy
    assert energy(graph, model, x) == pytest.approx(best, abs=1e-9)
    res_dd = dd.solve(graph, model, DDOptions(step="polyak"), Stop(max_iters=400, converge_tol=0.0))
    assert res_dd.bound <= best + 1e-9
    if make is not loopy_graph:  # exactness is promised on trees only
        assert res_dd.energy == pytest.approx(best, abs=1e-9)
        _, es = all_energies(graph, model)
        if np.count_nonzero(np.isclose(es, best, atol=1e-9)) == 1:
            # with tied optima, per-cell decoding of max-marginals may mix two of them
            res_bp = bp.solve(graph, model, BPOptions(semiring="max", tol=1e-6), Stop(max_iters=100, converge_tol=0.0))
            assert res_bp.energy == pytest.approx(best, abs=1e-9)
            np.testing.assert_array_equal(res_bp.labels, x)
            np.testing.assert_array_equal(res_dd.labels, x)
