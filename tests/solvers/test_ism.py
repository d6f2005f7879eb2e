"""The log-odds ISM baseline on a simulated world, and its update rule on a hand-made graph."""

import numpy as np
import pytest

from slam_ogm.eval.map_metrics import map_metrics
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import map_scans
from slam_ogm.model.tables import energy
from slam_ogm.model.sensor import SensorModel
from slam_ogm.sim.simulator import simulate
from slam_ogm.sim.worlds import load_world
from slam_ogm.solvers.ism import ISMOptions, ism_logodds, solve


def test_update_rule_and_clamping():
    # cell 1 is crossed by three rays, cell 3 ends two hit rays, cell 5 ends a no-return ray
    g = graph_from_rays([[0, 1, 3], [2, 1, 3], [4, 1, 5]], 6, hit=[True, True, False])
    cfg = ISMOptions(p_occ=0.7, p_free=0.4, p_min=0.12, p_max=0.97)
    lo = ism_logodds(g, cfg)
    l_occ, l_free, l_min, l_max, _ = cfg.logodds()
    assert lo[1] == pytest.approx(max(3 * l_free, l_min), rel=1e-6)
    assert lo[3] == pytest.approx(2 * l_occ, rel=1e-6)
    assert lo[5] == pytest.approx(l_free, rel=1e-6)  # no return: free all the way
    many = graph_from_rays([[0, 1]] * 40, 2)
    lo = ism_logodds(many, cfg)
    assert lo[1] == pytest.approx(l_max, rel=1e-6) and lo[0] == pytest.approx(l_min, rel=1e-6)


def test_ism_result_reports_forward_model_energy():
    g = graph_from_rays([[0, 1, 2], [3, 1, 2]], 4)
    r = solve(g, SensorModel())
    assert list(r.labels) == [0, 0, 1, 0]
    assert r.energy == energy(g, SensorModel(), r.labels) == 2.0
    assert r.trace.shape == (1, 5)


@pytest.fixture(scope="module")
def cave_run():
    return simulate(load_world("cave"), seconds=30, seed=0, progress=False)


def test_ism_on_simulated_cave_reaches_stated_f1(cave_run):
    # Stated figure: occupied-class F1 0.903 and accuracy 0.984 over observed cells at 0.1 m
    # (30 s of noise-free wandering, seed 0); asserted with a margin.
    out = map_scans(cave_run, MappingConfig(resolution=0.1, method="ism"))
    truth = load_world("cave").rasterise(out.graph.grid)
    m = map_metrics(out.result.labels, truth, out.graph.observed)
    assert m["f1"] > 0.88
    assert m["accuracy"] > 0.97
    assert np.isfinite(out.result.energy)


def test_a_graph_traced_past_the_readings_gives_the_same_ism():
    """The ISM updates up to each hit ray's reading, whatever lies behind it in the graph: the same log-odds
    as on the graph whose rays end there. PCSM, which takes a ray's last cell for its reading's, refuses
    such a graph."""
    from slam_ogm.mapping.pipeline import build_graph

    scans = simulate(load_world("cave"), seconds=6.0, seed=2, progress=False)
    chord = SensorModel("beam", sigma0=0.05, sigma1=0.02, z_max=8.0, hit_shape="chord", hit_scale=1.0)
    past = build_graph(scans, MappingConfig(resolution=0.05, model=chord))
    plain = build_graph(scans, MappingConfig(resolution=0.05), past.grid)
    assert past.past_readings and past.n_edges > plain.n_edges
    np.testing.assert_array_equal(ism_logodds(past), ism_logodds(plain))
    np.testing.assert_array_equal(past.observed, plain.observed)
    with pytest.raises(ValueError, match="past its readings"):
        energy(past, SensorModel("pcsm"), np.zeros(past.n_cells, np.uint8))
