"""The beam model's energies against its equations written out apart (not through model/factors.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.factors import first_hit_energy
from slam_ogm.model.sensor import SensorModel
from slam_ogm.model.tables import graph_args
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


# --- each term of the mixture on its own, with W's numbers written out -------------------------------
# sigma(r) = 1 + 0.1 r (W: hit_scale 1, no cell term); beyond 8 sigma a term is left out (below 1e-14).


def stored(d: float, dists: list[float]) -> float:
    """d as the graph holds it: uint16 fixed point, the longest distance at 65534 (tinygraph)."""
    scale = max(dists) / 65534
    return round(d / scale) * scale


def test_the_short_term_explains_a_reading_before_the_first_occupied_cell():
    # z = 1, first occupied cell at 9.9 m: 8.9 m = 8.1 sigma(1) away, so only short and random remain:
    # p = w_short lambda e^(-lambda z) + w_rand / z_max = 0.05 e^-1 + 0.005
    got = energies(SensorModel("beam", **W), True, 1.0, [9.9])
    assert got[0] == pytest.approx(-math.log(0.05 * math.exp(-1.0) + 0.005), abs=1e-6)  # 3.75528
    # lambda 2: 0.05 * 2 e^-2 + 0.005
    fast = energies(SensorModel("beam", **{**W, "lambda_short": 2.0}), True, 1.0, [9.9])
    assert fast[0] == pytest.approx(-math.log(0.1 * math.exp(-2.0) + 0.005), abs=1e-6)
    # a cell 8.9 m BEFORE a reading at 9.9 m (4.5 sigma(9.9)): the reading is not short of it, so the short
    # term is out and the hit term's tail is in
    dists = [1.0]
    before = energies(SensorModel("beam", **W), True, 9.9, dists)
    s, e = 1.0 + 0.1 * 9.9, float(np.float32(9.9)) - stored(1.0, dists)  # ranges are float32 in the graph
    assert before[0] == pytest.approx(
        -math.log(0.8 * math.exp(-0.5 * (e / s) ** 2) / (math.sqrt(2 * math.pi) * s) + 0.005), abs=1e-6)


def test_the_max_term_explains_an_all_free_return_near_z_max():
    # a return at 9.8 m, every cell free: p = w_short e^-9.8 + w_rand / z_max + w_max phi(9.8; 10, sigma(10) = 2)
    got = energies(SensorModel("beam", **W), True, 9.8, [1.0, 9.0])
    p = 0.05 * math.exp(-9.8) + 0.005 + 0.1 * math.exp(-0.5 * (0.2 / 2.0) ** 2) / (math.sqrt(2 * math.pi) * 2.0)
    assert got[-1] == pytest.approx(-math.log(p), abs=1e-6)  # 3.03617
    # far below z_max (2 m, 4 sigma(10) away) the max term still counts, by its normal's tail
    low = energies(SensorModel("beam", **W), True, 2.0, [1.0, 1.5])
    p = 0.05 * math.exp(-2.0) + 0.005 + 0.1 * math.exp(-0.5 * 16.0) / (math.sqrt(2 * math.pi) * 2.0)
    assert low[-1] == pytest.approx(-math.log(p), abs=1e-6)


def test_the_random_term_is_a_uniform_over_z_max():
    # a cell 39 m before a 40 m reading (z_max 50): p = w_rand / z_max = 0.05 / 50 (in the hand cases); the
    # uniform's density is also the floor under a reading at its cell: with z_max 20 instead of 10 it halves
    near = energies(SensorModel("beam", **{**W, "z_max": 20.0}), True, 5.0, [5.0])
    assert near[0] == pytest.approx(-math.log(0.8 / (math.sqrt(2 * math.pi) * 1.5) + 0.05 / 20.0), abs=1e-6)
    assert energies(SensorModel("beam", **{**W, "z_max": 100.0}), True, 90.0, [1.0, 90.0])[0] == pytest.approx(
        -math.log(0.05 / 100.0), abs=1e-9)


def test_a_no_return_ray_with_an_occupied_cell():
    # first occupied cell at d: P = w_max + w_hit Q((z_max - d) / sigma(d)), Q the normal's upper tail
    model = SensorModel("beam", **W)
    dists = [1.0, 8.0, 10.5]
    got = energies(model, False, 10.0, dists)
    e8, e10 = 10.0 - stored(8.0, dists), 10.0 - stored(10.5, dists)
    # 1 m: 9 m = 8.2 sigma(1) before z_max, the hit's tail is out: P = w_max
    assert got[0] == pytest.approx(-math.log(0.1), abs=1e-9)
    # 8 m: sigma(8) = 1.8, Q(2 / 1.8) = erfc(1.1111 / sqrt 2) / 2 = 0.13326
    s8 = 1.0 + 0.1 * stored(8.0, dists)
    assert got[1] == pytest.approx(-math.log(0.1 + 0.8 * 0.5 * math.erfc((e8 / s8) / math.sqrt(2))), abs=1e-6)
    assert 0.5 * math.erfc((2.0 / 1.8) / math.sqrt(2)) == pytest.approx(0.13326, abs=1e-5)
    # 10.5 m, past z_max: a hit there is read as a no-return more often than not (Q > 1/2)
    s10 = 1.0 + 0.1 * stored(10.5, dists)
    assert got[2] == pytest.approx(-math.log(0.1 + 0.8 * 0.5 * math.erfc((e10 / s10) / math.sqrt(2))), abs=1e-6)
    assert got[2] < -math.log(0.1 + 0.8 * 0.5)
    # all free: P = w_hit + w_max
    assert got[3] == pytest.approx(-math.log(0.9), abs=1e-9)


def test_the_weights_are_normalised():
    ten = SensorModel("beam", **{**W, "w_hit": 8.0, "w_short": 0.5, "w_max": 1.0, "w_rand": 0.5})
    one = SensorModel("beam", **W)
    for hit, z, dists in ((True, 5.0, [0.5, 1.5, 5.0, 5.5]), (False, 10.0, [1.0, 8.0])):
        assert energies(ten, hit, z, dists) == pytest.approx(energies(one, hit, z, dists), abs=1e-9)


def test_the_cell_term_widens_the_hit_in_quadrature():
    # cell_sigma 1 on the 1 m grid: s(5) = sqrt(1.5^2 + 1^2) = 1.80278
    dists = [3.0, 5.0]
    got = energies(SensorModel("beam", **{**W, "cell_sigma": 1.0}), True, 5.0, dists)
    s = math.sqrt(1.5 ** 2 + 1.0)
    assert got[1] == pytest.approx(-math.log(0.8 / (math.sqrt(2 * math.pi) * s) + 0.005), abs=1e-6)
    e = 5.0 - stored(3.0, dists)
    assert got[0] == pytest.approx(
        -math.log(0.8 * math.exp(-0.5 * (e / s) ** 2) / (math.sqrt(2 * math.pi) * s) + 0.005), abs=1e-6)


def test_energies_carry_the_log_of_the_bound_on_p():
    # a narrow sensor: sigma(r) = 0.1 + 0.01 r, no cell term. The bound on p is w_hit / (sqrt(2 pi) sigma(0))
    # + w_short lambda + w_rand / z_max + w_max / (sqrt(2 pi) sigma(z_max)); energies are log(bound) - log p
    model = SensorModel("beam", **{**W, "sigma0": 0.1, "sigma1": 0.01})
    r2pi = math.sqrt(2 * math.pi)
    offset = math.log(0.8 / (r2pi * 0.1) + 0.05 + 0.005 + 0.1 / (r2pi * 0.2))  # 1.18685
    got = energies(model, True, 5.0, [5.0])
    assert got[0] == pytest.approx(offset - math.log(0.8 / (r2pi * 0.15) + 0.005), abs=1e-6)
    assert energies(model, False, 10.0, [1.0])[-1] == pytest.approx(offset - math.log(0.9), abs=1e-9)


def test_the_chord_shape_is_the_chords_uniform_blurred_by_the_noise():
    # hit_shape "chord": h = (Phi((z - a) / s) - Phi((z - b) / s)) / (b - a) over the first occupied cell's
    # chord [a, b] (tinygraph's chords: 180 units of a diagonal's 255, one cell side); s = sqrt(sigma(z)^2 +
    # (0.05 res)^2). The bound's hit term is w_hit / (a quarter cell).
    model = SensorModel("beam", **{**W, "hit_shape": "chord"})
    chord = 180 * math.sqrt(2.0) / 255.0
    z, dists = 5.0, [5.3, 7.5]
    d = stored(5.3, dists)
    a, b = d - chord / 2, d + chord / 2
    s = math.sqrt(1.5 ** 2 + 0.05 ** 2)

    def cdf(x):
        return 0.5 * (1 + math.erf(x / math.sqrt(2)))

    offset = math.log(0.8 / 0.25 + 0.05 + 0.005 + 0.1 / (math.sqrt(2 * math.pi) * 2.0))  # 1.20282
    got = energies(model, True, z, dists)
    h = (cdf((z - a) / s) - cdf((z - b) / s)) / chord
    assert got[0] == pytest.approx(offset - math.log(0.8 * h + 0.005), abs=1e-6)
    # a cell whose chord begins past the reading: the reading is short of it
    a2, b2 = 7.5 - chord / 2, 7.5 + chord / 2
    h2 = (cdf((z - a2) / s) - cdf((z - b2) / s)) / chord
    assert got[1] == pytest.approx(offset - math.log(0.8 * h2 + 0.05 * math.exp(-5.0) + 0.005), abs=1e-6)
