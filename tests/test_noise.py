"""The sensor's range noise from each scan's own geometry, with the simulator's noise as the oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_ogm.core.scans import LaserScans
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.noise import beam_triples, range_noise
from slam_ogm.mapping.pipeline import calibrate_model, grid_for
from slam_ogm.sim.simulator import LaserConfig, simulate

# (sigma0, sigma1): additive noise a third of a 0.05 m cell and less (where real SICK and Hokuyo lidars
# are), and Stage's multiplicative lasernoise
NOISE = [(0.01, 0.0), (0.02, 0.0), (0.0, 0.03), (0.0, 0.05)]


def _wall_scans(n_scans=60, n_beams=181, sigma=0.01, outliers=0.0, seed=0) -> LaserScans:
    """Scans of one straight wall x = 3 seen from the origin at random headings, readings along the beams."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(-math.pi / 3, math.pi / 3, n_beams)
    headings = rng.uniform(-0.3, 0.3, n_scans)
    true = 3.0 / np.cos(headings[:, None] + angles[None, :])
    ranges = true + rng.normal(0.0, sigma, true.shape)
    bad = rng.random(true.shape) < outliers
    ranges[bad] = rng.uniform(0.5, 6.0, int(bad.sum()))
    poses = np.column_stack([np.zeros(n_scans), np.zeros(n_scans), headings])
    return LaserScans(poses=poses, ranges=ranges, angles=angles, max_range=20.0)


def test_the_line_through_the_neighbours_meets_a_plane_exactly():
    """Noise-free readings of a wall at any incidence (up to 80 degrees here) leave no residual, and the
    gradients are those of the line's intersection, by finite differences of the formula written out apart."""
    scans = _wall_scans(n_scans=5, sigma=0.0)
    e, z1, z2, z3, g1, g3 = beam_triples(scans)
    assert np.max(np.abs(e)) < 1e-6

    a = scans.angles
    d = a[1] - a[0]

    def middle(z1, z3):  # where the line through the end points of beams at -d and +d crosses the beam at 0
        x1, y1 = z1 * math.cos(-d), z1 * math.sin(-d)
        x3, y3 = z3 * math.cos(d), z3 * math.sin(d)
        s = -y1 / (y3 - y1)
        return x1 + s * (x3 - x1)

    for k in (0, 50, 150):
        h = 1e-6
        assert g1[k] == pytest.approx((middle(z1[k] + h, z3[k]) - middle(z1[k] - h, z3[k])) / (2 * h), rel=1e-4)
        assert g3[k] == pytest.approx((middle(z1[k], z3[k] + h) - middle(z1[k], z3[k] - h)) / (2 * h), rel=1e-4)


def test_readings_that_are_not_one_surface_do_not_widen_the_noise():
    """15 % of the readings anywhere between 0.5 and 6 m (clutter, edges): the mixture's outlier part takes
    them; a plain Gaussian fit would give about 1 m."""
    fit = range_noise(_wall_scans(sigma=0.01, outliers=0.15))
    assert fit.sigma0 + 3.0 * fit.sigma1 == pytest.approx(0.01, rel=0.15)
    assert 0.25 < fit.outliers < 0.6  # a bad reading spoils the three triples it is in


@pytest.mark.parametrize("beams", [181, 361])
@pytest.mark.parametrize("sigma0,sigma1", NOISE)
def test_the_simulated_noise_is_recovered(beams, sigma0, sigma1):
    """The fitted sigma within 25 % of the simulator's (sigma0 for additive noise, sigma1 for multiplicative)
    on the built-in cave, a bitmap world whose pixel steps are part of what the beams see."""
    laser = LaserConfig(n_beams=beams, noise_sigma=sigma0, noise_frac=sigma1)
    fit = range_noise(simulate("cave", seconds=12.0, seed=3, laser=laser, progress=False))
    if sigma0 > 0:
        assert fit.sigma0 == pytest.approx(sigma0, rel=0.25)
    else:
        assert fit.sigma1 == pytest.approx(sigma1, rel=0.25)


@pytest.mark.parametrize("sigma0,sigma1,beams", [(0.02, 0.0, 361), (0.0, 0.05, 181)])
def test_the_calibrated_model_keeps_the_noise_over_six_rounds(sigma0, sigma1, beams):
    """At 0.05 m cells, the whole calibration (maps, mixture, sigma) round after round: sigma never drifts."""
    laser = LaserConfig(n_beams=beams, noise_sigma=sigma0, noise_frac=sigma1)
    scans = simulate("cave", seconds=12.0, seed=5, laser=laser, progress=False)
    config = MappingConfig(resolution=0.05, choose_model=False)
    cal = calibrate_model(scans, config, grid_for(scans, config), rounds=6)
    assert len(cal.rounds) == 6
    for r in cal.rounds:
        if sigma0 > 0:
            assert r["sigma0"] == pytest.approx(sigma0, rel=0.25)
        else:
            assert r["sigma1"] == pytest.approx(sigma1, rel=0.25)
    assert cal.model.sigma0 == cal.rounds[-1]["sigma0"] and cal.noise["n_triples"] > 1000
