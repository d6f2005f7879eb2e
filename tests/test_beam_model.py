"""The beam model's energies against its equations written out apart (not through model/factors.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.factors import first_hit_energy
from slam_ogm.model.tables import graph_args
from slam_ogm.model.sensor import SensorModel
from tests.energy_oracle import beam_energy as oracle

# Weights that sum to 1, broad noise and a 1 m grid (tinygraph's): every density stays below 1,
# so the energy offset (log of an upper bound on p, floored at 0) is 0 and energies are -log p.
W = dict(w_hit=0.8, w_short=0.05, w_max=0.1, w_rand=0.05, sigma0=1.0, sigma1=0.1, lambda_short=1.0, z_max=10.0,
         cell_sigma=0.0, hit_scale=1.0)


def energies(model, hit: bool, z: float, dists: list[float]) -> list[float]:
    graph = graph_from_rays([list(range(len(dists)))], len(dists), hit=[hit], ranges=[z], dists=[dists])
    ga = graph_args(graph, model)
    return [first_hit_energy(ga, 0, m) for m in range(len(dists) + 1)]


def test_hand_computed_cases():
    model = SensorModel("beam", **W)
    got = energies(model, True, 5.0, [0.5, 1.5, 5.0, 5.5])
    # 4.5 m before the range, 3 sigma (sigma(5) = 1 + 0.1 * 5 = 1.5): p = 0.8 e^-4.5 / (sqrt(2 pi) 1.5) + 0.05 / 10
    assert got[0] == pytest.approx(4.91118, abs=1e-5)
    # at the range: p = 0.8 / (sqrt(2 pi) 1.5) + 0.005 (sigma(5) = 1 + 0.1 * 5)
    assert got[2] == pytest.approx(-math.log(0.8 / (math.sqrt(2 * math.pi) * 1.5) + 0.005), abs=1e-6)
    # a 40 m ray: 39 m before the range is far beyond 8 sigma, only a random reading explains it: p = 0.05 / 10
    assert energies(SensorModel("beam", **{**W, "z_max": 50.0}), True, 40.0, [1.0, 40.0])[0] == pytest.approx(
        -math.log(0.05 / 50), abs=1e-9)
    # no-return ray, all free: p = w_hit + w_max = 0.9
    assert energies(model, False, 10.0, [1.0, 2.0])[-1] == pytest.approx(-math.log(0.9), abs=1e-9)
    # the hit term at half the sensor's width: sigma = 0.5 * 1.5 at the range
    half = energies(SensorModel("beam", **{**W, "hit_scale": 0.5}), True, 5.0, [0.5, 1.5, 5.0, 5.5])
    assert half[2] == pytest.approx(-math.log(0.8 / (math.sqrt(2 * math.pi) * 0.75) + 0.005), abs=1e-6)


@pytest.mark.parametrize("case", range(40))
def test_energies_match_the_equations(case):
    rng = np.random.default_rng(case)
    params = dict(W, w_hit=rng.uniform(0.3, 1), w_short=rng.uniform(0, 0.2), w_max=rng.uniform(0, 0.2),
                  w_rand=rng.uniform(0.01, 0.2), sigma0=rng.uniform(0, 0.3), sigma1=rng.uniform(0, 0.05),
                  lambda_short=rng.uniform(0.2, 3), z_max=8.0, cell_sigma=rng.choice([0.0, 0.5, 1.0]),
                  hit_scale=rng.choice([1.0, 0.5]))
    model = SensorModel("beam", **params)
    hit = bool(case % 3)
    z = float(np.float32(rng.uniform(0.5, 7.9))) if hit else 8.0  # ranges are float32 in the graph
    dists = sorted(rng.uniform(0.05, z + 0.3, size=6))
    got = energies(model, hit, z, dists)
    scale = max(dists) / 65534  # the graph stores distances in uint16 fixed point
    for m, e in enumerate(got):
        d = None if m == len(dists) else round(dists[m] / scale) * scale
        assert e == pytest.approx(oracle(hit, z, d, **params), rel=1e-9, abs=1e-9), (m, d)


def test_energies_are_never_negative_on_a_real_grid():
    model = SensorModel("beam", sigma0=0.0, sigma1=0.01, z_max=8.0)
    graph = graph_from_rays([list(range(6))], 6, hit=[True], ranges=[2.0], dists=[[0.1, 0.5, 1.0, 1.9, 2.0, 2.02]])
    graph.grid = graph.grid.__class__(origin=(0.0, 0.0), resolution=0.05, shape=(1, 6))
    ga = graph_args(graph, model)
    assert min(first_hit_energy(ga, 0, m) for m in range(7)) >= 0.0


@pytest.mark.parametrize("bad", [dict(w_hit=-0.1), dict(sigma0=-1.0), dict(w_rand=0.0), dict(lambda_short=math.nan),
                                 dict(cell_sigma=-1.0)])
def test_bad_parameters_are_user_errors(bad):
    with pytest.raises(UserError, match="beam model"):
        SensorModel("beam", **bad)


def test_without_a_max_range_the_model_says_so():
    graph = graph_from_rays([[0, 1]], 2)
    with pytest.raises(UserError, match="maximum range"):
        graph_args(graph, SensorModel("beam"))
