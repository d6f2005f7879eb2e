"""Calibration of the beam model: known noise recovered from a simulation, parameter files checked."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.mapping.calibrate import (
    every_kth_scan,
    first_hit_distances,
    fit_mixture,
    log_likelihood,
    read_model_params,
)
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import calibrate_model, grid_for
from slam_ogm.model.sensor import BEAM_FIELDS, SensorModel, hit_shape_fields
from slam_ogm.sim.simulator import LaserConfig, simulate

SIGMA0, SIGMA1 = 0.05, 0.02


# --- the mixture's likelihood and its EM, against numbers written out apart from calibrate.py -----------


def test_the_likelihood_is_the_mixtures_by_hand():
    # weights given ten times over (8 / 0.5 / 1 / 0.5): the likelihood normalises them to 0.8 / 0.05 / 0.1 / 0.05;
    # sigma(r) = 0.1, lambda 1, z_max 10, no cell term
    model = SensorModel("beam", w_hit=8.0, w_short=0.5, w_max=1.0, w_rand=0.5, sigma0=0.1, sigma1=0.0,
                        lambda_short=1.0, z_max=10.0, cell_sigma=0.0, hit_scale=1.0)
    z = np.array([2.0, 3.0, 10.0, 10.0])
    d = np.array([2.1, np.nan, 4.0, np.nan])
    hit = np.array([True, True, False, False])
    r2pi = math.sqrt(2 * math.pi)
    want = [
        # a return 0.1 m (one sigma) short of its first occupied cell: hit + short + random
        0.8 * math.exp(-0.5) / (r2pi * 0.1) + 0.05 * math.exp(-2.0) + 0.005,
        # a return with every cell free: short + random (+ the max term, 70 sigma away: 0)
        0.05 * math.exp(-3.0) + 0.005,
        # a no-return with a cell occupied 6 m (60 sigma) before z_max: only a failed return explains it
        0.1,
        # a no-return, all free: w_hit + w_max
        0.9,
    ]
    got = log_likelihood(model, z, d, hit, 10.0, 0.05)
    assert got == pytest.approx(sum(math.log(p) for p in want), rel=1e-9)
    # the cell term in quadrature: cell_sigma 2 of 0.05 m cells makes the first ray's sigma sqrt(0.1^2 + 0.1^2)
    wide = SensorModel("beam", **{**good_params_model(), "sigma0": 0.1, "sigma1": 0.0, "cell_sigma": 2.0})
    s = math.sqrt(0.02)
    got = log_likelihood(wide, z[:1], d[:1], hit[:1], 10.0, 0.05)
    w = good_params_model()
    total = w["w_hit"] + w["w_short"] + w["w_max"] + w["w_rand"]
    p = (w["w_hit"] * math.exp(-0.5 * (0.1 / s) ** 2) / (r2pi * s) + w["w_short"] * math.exp(-2.0)
         + w["w_rand"] / 10.0) / total
    assert got == pytest.approx(math.log(p), rel=1e-9)


def good_params_model() -> dict:
    return {k: v for k, v in good_params().items() if k != "model"}


def mixture_sample(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Readings drawn from the beam mixture with known parts: first occupied cells 6-8 m away (so that
    short readings, lambda 2, almost never reach them), 60 % hits (sigma 0.05), 20 % short, 15 % random on
    [0, 10], 5 % no-returns (a failed return: the ray's cell 6-8 m away, z = z_max = 10)."""
    rng = np.random.default_rng(seed)
    d = rng.uniform(6.0, 8.0, n)
    kind = rng.choice(4, n, p=[0.60, 0.20, 0.15, 0.05])
    z = np.empty(n)
    z[kind == 0] = d[kind == 0] + rng.normal(0.0, 0.05, int((kind == 0).sum()))
    z[kind == 1] = rng.exponential(1 / 2.0, int((kind == 1).sum()))
    z[kind == 2] = rng.uniform(0.0, 10.0, int((kind == 2).sum()))
    z[kind == 3] = 10.0
    return z, d, kind != 3


def test_em_recovers_the_mixture_it_was_drawn_from():
    z, d, hit = mixture_sample(40_000)
    start = SensorModel("beam", w_hit=0.25, w_short=0.25, w_max=0.25, w_rand=0.25, sigma0=0.2, sigma1=0.0,
                        lambda_short=0.5, z_max=10.0, cell_sigma=0.0)
    m = fit_mixture(start, z, d, hit, 10.0, 0.05)
    # the random readings that fall within a few sigma of the wall count as hits (0.15 * 0.04), those
    # before it in the first metre mostly as short ones: the shares move by about that much
    assert m.w_hit == pytest.approx(0.60, abs=0.02) and m.w_short == pytest.approx(0.20, abs=0.02)
    assert m.w_rand == pytest.approx(0.15, abs=0.02) and m.w_max == pytest.approx(0.05, abs=0.005)
    # the short readings' rate is 1 / their mean (2 per metre), not their mean (0.5 m)
    assert m.lambda_short == pytest.approx(2.0, rel=0.1)
    assert m.spread0 + 6.0 * m.spread1 == pytest.approx(0.05, rel=0.15)
    assert m.z_max == 10.0 and m.kind == "beam"


def test_the_fitted_weights_sum_to_one_when_a_component_is_floored():
    # no no-return at all: the max component's share is kept at its floor (a weight of 0 would make some
    # reading impossible), and the others make room for it
    z, d, hit = mixture_sample(20_000, seed=1)
    z, d, hit = z[hit], d[hit], hit[hit]
    m = fit_mixture(SensorModel("beam", z_max=10.0, cell_sigma=0.0), z, d, hit, 10.0, 0.05)
    assert m.w_max == pytest.approx(1e-4, rel=0.01)
    assert m.w_hit + m.w_short + m.w_max + m.w_rand == pytest.approx(1.0, abs=1e-12)


@pytest.fixture(scope="module")
def calibration():
    laser = LaserConfig(noise_sigma=SIGMA0, noise_frac=SIGMA1)
    scans = simulate("cave", seconds=12.0, seed=3, laser=laser, progress=False)
    config = MappingConfig(resolution=0.02, choose_model=False)
    return calibrate_model(scans, config, grid_for(scans, config))


def test_calibration_recovers_the_simulated_range_noise(calibration):
    m = calibration.model
    assert m.sigma0 == pytest.approx(SIGMA0, rel=0.2)
    assert m.sigma1 == pytest.approx(SIGMA1, rel=0.2)
    # the cave is closed and noise never fakes a no-return here: hits dominate the mixture (measured
    # 0.61; the short component takes the held-out readings that noise made short of the map's wall,
    # whose rays, traced only up to the reading, see no wall)
    assert m.w_hit > 0.5 and m.w_hit > max(m.w_short, m.w_max, m.w_rand)
    assert m.z_max == 8.0


def test_the_fit_does_not_creep_with_the_rounds():
    """Hard EM on the map's own rays let sigma grow round after round (0.039 -> 0.105 over 6 rounds);
    the sensor's sigma from the scans' own geometry stays where it is."""
    laser = LaserConfig(noise_sigma=SIGMA0, noise_frac=SIGMA1)
    scans = simulate("cave", seconds=12.0, seed=3, laser=laser, progress=False)
    config = MappingConfig(resolution=0.02, choose_model=False)
    rounds = calibrate_model(scans, config, grid_for(scans, config), rounds=4).rounds
    for r in rounds[1:]:
        assert r["sigma0"] == pytest.approx(SIGMA0, rel=0.2) and r["sigma1"] == pytest.approx(SIGMA1, rel=0.2)


def test_a_large_log_is_calibrated_on_a_sample():
    scans = simulate("cave", seconds=12.0, seed=3, progress=False)
    picked = every_kth_scan(scans, scans.n_rays // 4)
    rays = int(scans.valid[picked].sum())
    assert scans.n_rays // 8 <= rays <= 1.1 * scans.n_rays // 4 and picked[0] == 0
    assert np.all(np.diff(picked) == picked[1] - picked[0])  # evenly spread
    config = MappingConfig(resolution=0.05, choose_model=False)
    calibrate_model(scans, config, grid_for(scans, config), max_rays=scans.n_rays // 4)  # runs on the sample


def test_the_chord_shape_is_calibrated_on_rays_traced_past_their_readings():
    """With the sensor's own sigma (no cell term of a whole cell to absorb it) the chord shape recovers it too,
    and its rounds' maps are solved on graphs traced as the model of the round wants (else graph_args refuses)."""
    laser = LaserConfig(noise_sigma=SIGMA0, noise_frac=SIGMA1)
    scans = simulate("cave", seconds=12.0, seed=3, laser=laser, progress=False)
    config = MappingConfig(resolution=0.02, model=SensorModel("beam", **hit_shape_fields("chord")), choose_model=False)
    m = calibrate_model(scans, config, grid_for(scans, config)).model
    assert m.hit_shape == "chord" and m.hit_scale == 1.0
    assert m.sigma0 == pytest.approx(SIGMA0, rel=0.25) and m.sigma1 == pytest.approx(SIGMA1, rel=0.25)
    a, b = m.overshoot()
    assert a == pytest.approx(3 * m.sigma0) and b == pytest.approx(3 * m.sigma1)


def test_each_round_raises_the_likelihood(calibration):
    ll = [r["log_likelihood"] for r in calibration.rounds]
    assert len(ll) == 2 and ll[-1] > ll[0]


def test_first_hit_distances():
    graph = graph_from_rays([[0, 1, 2], [2, 1], [3]], 4, dists=[[0.5, 1.5, 2.5], [0.5, 1.5], [0.5]])
    d = first_hit_distances(graph, np.array([0, 1, 0, 0], np.uint8))
    assert d[0] == pytest.approx(1.5, abs=1e-4) and d[1] == pytest.approx(1.5, abs=1e-4) and np.isnan(d[2])


def good_params() -> dict:
    return {"model": "beam", "w_hit": 0.9, "w_short": 0.02, "w_max": 0.03, "w_rand": 0.05, "sigma0": 0.01,
            "sigma1": 0.04, "lambda_short": 1.0, "z_max": 8.0}


def test_parameter_file_round_trips(tmp_path):
    path = tmp_path / "beam.json"
    path.write_text(json.dumps(good_params()))
    model = read_model_params(path)
    assert model.kind == "beam" and model.sigma1 == 0.04 and model.z_max == 8.0


@pytest.mark.parametrize("field", BEAM_FIELDS)
def test_a_missing_field_is_a_one_line_error(tmp_path, field):
    doc = good_params()
    del doc[field]
    path = tmp_path / "beam.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(UserError, match=f"lack {field}") as e:
        read_model_params(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)


@pytest.mark.parametrize("field,value", [("sigma0", -0.1), ("w_hit", -1), ("lambda_short", "fast"), ("z_max", None)])
def test_a_bad_value_is_a_one_line_error(tmp_path, field, value):
    doc = {**good_params(), field: value}
    path = tmp_path / "beam.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(UserError, match=f"{field} must be a number >= 0") as e:
        read_model_params(path)
    assert "\n" not in str(e.value)


def test_not_json_or_missing_file(tmp_path):
    path = tmp_path / "beam.json"
    path.write_text("{w_hit: 1")
    with pytest.raises(UserError, match="not JSON"):
        read_model_params(path)
    with pytest.raises(UserError, match="no such"):
        read_model_params(tmp_path / "nope.json")

