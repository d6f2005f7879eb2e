"""The independent energy oracle on hand-computed cases, and the package's factors against it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.graph.tracing import trace_rays
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.model.factors import labels_energy
from slam_ogm.model.tables import energy, graph_args
from slam_ogm.model.sensor import SensorModel
from tests.energy_oracle import gsm_ray_energy, oracle_energy, pcsm_ray_energy
from tests.oracle import all_labellings

PCSM = SensorModel("pcsm")  # the paper's 1 / 900 / 1000


@pytest.mark.parametrize("x, hit, want", [
    ([0, 0, 1], True, 1.0),       # R1: all free but the last
    ([0, 0, 0], True, 900.0),     # R2: all free
    ([1, 0, 0], True, 1000.0),    # otherwise: an early wall
    ([0, 1, 1], True, 1000.0),    # otherwise: the last is occupied, but so is one before it
    ([1], True, 1.0),             # a one-cell ray: its only cell is the last
    ([0, 0, 0], False, 1.0),      # no return, all free
    ([0, 0, 1], False, 1000.0),   # no return, yet occupied
])
def test_pcsm_cases_of_eq_26(x, hit, want):
    assert pcsm_ray_energy(PCSM, np.array(x), hit, 3.0, np.array([0.5, 1.5, 2.5][: len(x)])) == want


def test_gsm_cases_of_eq_25_by_hand():
    model = SensorModel("gsm", sigma=0.5, gsm_free_energy=7.0)
    dist = np.array([0.5, 1.5, 2.5])
    log_norm = math.log(math.sqrt(2 * math.pi) * 0.5)  # -0.2258
    # z = 2.5: a wall at the third cell matches; at the second it is 1 m short: 1^2 / (2 * 0.25) = 2
    assert gsm_ray_energy(model, np.array([0, 0, 1]), True, 2.5, dist) == pytest.approx(log_norm)
    assert gsm_ray_energy(model, np.array([0, 1, 1]), True, 2.5, dist) == pytest.approx(2.0 + log_norm)
    assert gsm_ray_energy(model, np.array([1, 0, 1]), True, 2.5, dist) == pytest.approx(8.0 + log_norm)
    assert gsm_ray_energy(model, np.array([0, 0, 0]), True, 2.5, dist) == 7.0
    assert gsm_ray_energy(model, np.array([0, 0, 0]), False, 2.5, dist) == pytest.approx(log_norm)
    wide = SensorModel("gsm", sigma=2.0)  # the 1/(2 sigma^2) of eq. 25: 1 m off costs 1/8, not 1/2
    assert gsm_ray_energy(wide, np.array([0, 1, 0]), True, 2.5, dist) == pytest.approx(
        0.125 + math.log(math.sqrt(2 * math.pi) * 2.0))


def traced_graph(seed: int):
    """Real traced rays (distances, ranges, hits and no-returns) on a small grid."""
    rng = np.random.default_rng(seed)
    n = 12
    poses = np.column_stack([rng.uniform(0.4, 1.6, n), rng.uniform(0.4, 1.6, n), rng.uniform(-np.pi, np.pi, n)])
    ranges = rng.uniform(0.2, 1.6, (n, 5)).astype(np.float32)
    ranges[rng.random((n, 5)) < 0.25] = 4.0  # no return
    scans = LaserScans(poses=poses, ranges=ranges, angles=np.linspace(-1.0, 1.0, 5), max_range=4.0)
    return trace_rays(scans, GridSpec((0.0, 0.0), 0.25, (8, 8)))


MODELS = {"pcsm": PCSM, "soft-pcsm": SensorModel("pcsm", e_hit_last=1.0, e_hit_free=3.0, e_other=5.0),
          "gsm-1": SensorModel("gsm", sigma=1.0, gsm_free_energy=3.0),
          "gsm-0.1": SensorModel("gsm", sigma=0.1), "gsm-2": SensorModel("gsm", sigma=2.0)}


@pytest.mark.parametrize("kind", MODELS)
def test_the_packages_energy_is_the_oracles_on_traced_rays(kind):
    model = MODELS[kind]
    rng = np.random.default_rng(5)
    for seed in range(3):
        graph = traced_graph(seed)
        assert graph.n_rays > 20 and (~graph.hit).any() and graph.hit.any()
        for p in (0.0, 0.05, 0.2, 0.6):
            labels = (rng.random(graph.n_cells) < p).astype(np.uint8)
            want = oracle_energy(graph, model, labels)
            assert energy(graph, model, labels) == pytest.approx(want, rel=1e-9, abs=1e-9)
            assert labels_energy(graph_args(graph, model), labels) == pytest.approx(want, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("kind", MODELS)
def test_every_labelling_of_a_short_ray_matches(kind):
    model = MODELS[kind]
    for hit in (True, False):
        graph = graph_from_rays([[0, 1, 2, 3]], 4, hit=[hit])
        for x in all_labellings(4):
            assert energy(graph, model, x) == pytest.approx(oracle_energy(graph, model, x), rel=1e-12, abs=1e-12)
