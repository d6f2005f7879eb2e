"""BP's beliefs as occupancy probabilities, their scale fitted on held-out points (mapping/probability.py)."""

from __future__ import annotations

import numpy as np
import pytest

from slam_ogm.eval.auc import held_out_auc
from slam_ogm.eval.scan_prediction import split_hold_out
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.probability import belief_probabilities, conditional_beliefs, fit_scale
from slam_ogm.mapping.solve import run_solver
from slam_ogm.model.sensor import SensorModel
from slam_ogm.sim.simulator import LaserConfig, simulate
from tests.oracle import all_energies, tiny_beam_model, tiny_chord_model


def _calibrated_map(scans, config):
    """(calibration, the config with its fitted model, grid, graph, result): `slam-ogm map`'s steps."""
    grid = grid_for(scans, config)
    cal = calibrate_model(scans, config, grid)
    config = config.with_fitted_model(cal.model, cal.summary())
    graph = build_graph(scans, config, grid)
    return cal, config, grid, graph, run_solver(graph, config)


@pytest.mark.parametrize("t", [0.003, 0.05, 1.0])
def test_the_scale_of_a_logistic_model_is_recovered(t):
    """Labels drawn from P(occupied) = 1 / (1 + exp(t b)): the fit finds t (the data's own likelihood oracle)."""
    rng = np.random.default_rng(1)
    b = rng.normal(0.0, 3.0 / t, 200_000)
    occupied = rng.random(b.size) < 1.0 / (1.0 + np.exp(t * b))
    assert fit_scale(b, occupied, ~occupied) == pytest.approx(t, rel=0.03)
    # the same points counted per belief (as held_out_points counts them per cell) give the same fit
    cells = rng.integers(0, 5_000, b.size)
    n_occupied = np.bincount(cells, weights=occupied, minlength=5_000)
    n_free = np.bincount(cells, minlength=5_000) - n_occupied
    per_cell = b[:5_000]
    pooled = np.repeat(per_cell, np.bincount(cells, minlength=5_000).astype(int))
    pooled_occupied = np.concatenate([np.arange(k) < n for k, n in
                                      zip(np.bincount(cells, minlength=5_000).astype(int), n_occupied.astype(int))])
    assert fit_scale(per_cell, n_occupied, n_free) == pytest.approx(fit_scale(pooled, pooled_occupied,
                                                                              ~pooled_occupied), rel=1e-6)


def test_held_out_points_are_counted_per_observed_cell():
    """held_out_points' per-cell counts against a plain walk over beam_points' points (the observed ones)."""
    from slam_ogm.eval.auc import beam_points
    from slam_ogm.mapping.probability import held_out_points

    scans = simulate("cave", seconds=5.0, seed=1, progress=False)
    grid = grid_for(scans, MappingConfig(resolution=0.1))
    observed = np.random.default_rng(0).random(grid.n_cells) < 0.7
    cells, n_occupied, n_free = held_out_points(scans, grid, observed)
    counts: dict[int, list[int]] = {}
    for cell, occupied in zip(*beam_points(scans, grid)[:2]):
        if cell >= 0 and observed[cell]:
            counts.setdefault(int(cell), [0, 0])[0 if occupied else 1] += 1
    assert cells.tolist() == sorted(counts)
    assert [[int(a), int(b)] for a, b in zip(n_occupied, n_free)] == [counts[c] for c in cells.tolist()]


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
    cal, config, grid, graph, result = _calibrated_map(train, MappingConfig(resolution=0.1, max_iters=20))
    assert cal.belief_scale_per_ray > 0
    t = cal.belief_scale_per_ray / graph.n_rays
    np.testing.assert_array_equal(result.marginals, belief_probabilities(result.state.beliefs, t))
    raw = belief_probabilities(result.state.beliefs, 1.0)
    fitted_auc = held_out_auc(held, grid, result.marginals, graph.observed)["auc"]
    assert fitted_auc >= held_out_auc(held, grid, raw, graph.observed)["auc"] - 1e-9


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("model_name", ["pcsm", "beam", "chord"])
def test_conditional_beliefs_are_one_flips_energy_by_enumeration(seed, model_name):
    """b_i = E(x, x_i = 1) - E(x, x_i = 0), every other cell as the labels have it: read from the table of
    every labelling's energy (tests/oracle.py, the paper's equations written apart)."""
    model = {"pcsm": SensorModel(), "beam": tiny_beam_model(), "chord": tiny_chord_model()}[model_name]
    rng = np.random.default_rng(seed)
    n_cells = 11
    rays = [list(rng.permutation(n_cells - 1)[: rng.integers(2, 7)]) for _ in range(6)]  # the last cell unseen
    graph = graph_from_rays(rays, n_cells, hit=[bool(h) for h in rng.random(6) < 0.7])
    xs, es = all_energies(graph, model)
    code = (xs.astype(np.int64) << np.arange(n_cells)).sum(axis=1)
    energy_of = dict(zip(code.tolist(), es.tolist()))
    labels = (rng.random(n_cells) < 0.4).astype(np.uint8)
    labels[-1] = 0
    b = conditional_beliefs(graph, model, labels)
    for i in range(n_cells):
        on, off = labels.copy(), labels.copy()
        on[i], off[i] = 1, 0
        want = energy_of[int((on.astype(np.int64) << np.arange(n_cells)).sum())] - \
            energy_of[int((off.astype(np.int64) << np.arange(n_cells)).sum())]
        assert b[i] == pytest.approx(want, abs=1e-6 * max(1.0, abs(want))), i


def test_a_dd_map_carries_the_conditional_probabilities_at_its_scale():
    scans = simulate("cave", seconds=8.0, seed=2, laser=LaserConfig(noise_sigma=0.02), progress=False)
    cal, config, _, graph, result = _calibrated_map(scans, MappingConfig(resolution=0.1, method="dd", max_iters=5))
    assert cal.conditional_scale_per_ray > 0
    want = belief_probabilities(conditional_beliefs(graph, config.model, result.labels),
                                cal.conditional_scale_per_ray / graph.n_rays)
    np.testing.assert_array_equal(result.marginals, want)
    assert result.info["probabilities"].startswith("conditional beliefs")
