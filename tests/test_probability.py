"""BP's beliefs as occupancy probabilities, their scale fitted on held-out points (mapping/probability.py)."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.eval.auc import held_out_auc
from slam_ogm.eval.scan_prediction import split_hold_out
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.probability import belief_probabilities, fit_scale
from slam_ogm.mapping.solve import run_solver
from slam_ogm.sim.simulator import LaserConfig, simulate


@pytest.mark.parametrize("t", [0.003, 0.05, 1.0])
def test_the_scale_of_a_logistic_model_is_recovered(t):
    """Labels drawn from P(occupied) = 1 / (1 + exp(t b)): the fit finds t (the data's own likelihood oracle)."""
    rng = np.random.default_rng(1)
    b = rng.normal(0.0, 3.0 / t, 200_000)
    occupied = rng.random(b.size) < 1.0 / (1.0 + np.exp(t * b))
    assert fit_scale(b, occupied) == pytest.approx(t, rel=0.03)


def test_probabilities_follow_the_beliefs_and_do_not_saturate():
    b = np.array([-3000.0, -300.0, -30.0, 0.0, 30.0])
    p = belief_probabilities(b, 0.01)
    assert np.all(np.diff(p) < 0) and p[3] == 0.5 and p.dtype == np.float32
    assert p[0] > p[1]  # ranked apart, not both 1.0 as at scale 1 in float32
    assert belief_probabilities(b, 1.0)[1] == belief_probabilities(b, 1.0)[2] == 1.0


def test_a_chosen_models_map_carries_probabilities_at_the_fitted_scale():
    """The map of the whole log gets the scale fitted on the calibration's held-out scans, per ray; its
    probabilities rank the held-out points at least as well as the beliefs at scale 1 (which tie at 1)."""
    scans = simulate("cave", seconds=20.0, seed=2, laser=LaserConfig(noise_sigma=0.02), progress=False)
    train, held = split_hold_out(scans, blocks=10)
    config = MappingConfig(resolution=0.1, max_iters=20)
    grid = grid_for(train, config)
    cal = calibrate_model(train, config, grid)
    assert cal.belief_scale_per_ray > 0
    config = config.with_fitted_model(cal.model, cal.summary())
    graph = build_graph(train, config, grid)
    result = run_solver(graph, config)
    t = cal.belief_scale_per_ray / graph.n_rays
    np.testing.assert_array_equal(result.marginals, belief_probabilities(result.state.beliefs, t))
    raw = belief_probabilities(result.state.beliefs, 1.0)
    fitted_auc = held_out_auc(held, grid, result.marginals, graph.observed)["auc"]
    assert fitted_auc >= held_out_auc(held, grid, raw, graph.observed)["auc"] - 1e-9
