"""The independent energy oracle on hand-computed cases, and the package's factors against it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.graph.tracing import trace_rays
from slam_ogm.model.factors import labels_energy
from slam_ogm.model.sensor import SensorModel
from slam_ogm.model.tables import energy, graph_args
from tests.energy_oracle import gsm_ray_energy, oracle_energy, pcsm_ray_energy, pcsm_scans_energy, pcsm_scans_rays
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


# ----------------------------------------------------------------------------------------------
# Eq. 26 over a log, traced apart from the package (tests.energy_oracle.pcsm_scans_energy), against
# the energy `slam-ogm evaluate` reports (trace_rays at min_chord 0, then tables.energy). The case holds
# the geometry of the issue "evaluate's PCSM energy is 0.07 % below eq. 26 computed apart" (about 40 of
# 122 k rays, each 899 = e_hit_free - e_miss_free apart): hits whose reading lies beyond the map's grid
# edge. The package reads such a ray as no return within the map (in-grid cells all free: 1, the least
# eq. 26 allows once the cells beyond the edge are free to be the wall); reading its in-grid cells as a
# whole hit ray makes the last cell on the grid's edge its reflecting cell and charges R2 (900) for the
# labelling the beam saw. Beside them: rays whose end cell has a chord of 1e-6 cells (a dense sampler
# misses it: R1 read as R2), no-return rays, hits beyond the usable range, rays clipped at the edge.
# ----------------------------------------------------------------------------------------------

def _edge_distance(px, py, a, x0, x1, y0, y1):
    """Metres from (px, py) inside the box to its edge along heading a."""
    c, s = math.cos(a), math.sin(a)
    return min(((x1 - px) / c if c > 0 else (x0 - px) / c) if c != 0 else math.inf,
               ((y1 - py) / s if s > 0 else (y0 - py) / s) if s != 0 else math.inf)


def _first_line_crossings(px, py, a, res, x0, y0, reach):
    """Distances (m) along heading a at which the beam from (px, py) meets grid lines, below `reach`."""
    c, s = math.cos(a), math.sin(a)
    out = []
    for p, d, o in ((px, c, x0), (py, s, y0)):
        if abs(d) > 1e-3:
            k = math.floor((p - o) / res) + (1 if d > 0 else 0)
            while (t := ((o + k * res) - p) / d) < reach:
                out.append(t)
                k += 1 if d > 0 else -1
    return sorted(out)


def clipped_reading_case(seed: int):
    """(scans, grid, usable, labels) with every ray kind above; beams at generic angles (no ray runs along a
    grid line or through a corner, where which of two touching cells a ray takes is a tie)."""
    rng = np.random.default_rng(seed)
    grid = GridSpec((-1.3, 0.7), 0.1, (20, 30))
    x0, x1, y0, y1 = grid.extent
    max_range, usable = 10.0, 8.0
    n_scans, n_beams = 12, 19
    poses = np.column_stack([rng.uniform(x0 + 0.3, x1 - 0.3, n_scans), rng.uniform(y0 + 0.3, y1 - 0.3, n_scans),
                             rng.uniform(-np.pi, np.pi, n_scans)])
    angles = np.linspace(-np.pi, np.pi, n_beams, endpoint=False) + 0.0123
    ranges = np.empty((n_scans, n_beams), np.float32)
    kinds = rng.integers(0, 5, (n_scans, n_beams))
    tiny = []
    for t in range(n_scans):
        for k in range(n_beams):
            a = poses[t, 2] + angles[k]
            edge = _edge_distance(poses[t, 0], poses[t, 1], a, x0, x1, y0, y1)
            lines = _first_line_crossings(poses[t, 0], poses[t, 1], a, grid.resolution, x0, y0, edge - 0.05)
            if kinds[t, k] == 0:    # a reading 2-40 cm beyond the grid's edge
                ranges[t, k] = edge + rng.uniform(0.02, 0.4)
            elif kinds[t, k] == 1 and lines:  # ends 1e-6 cells into the cell past a grid line
                ranges[t, k] = lines[rng.integers(len(lines))] + 1e-6 * grid.resolution
                tiny.append((t, k))
            elif kinds[t, k] == 2:  # no return
                ranges[t, k] = max_range
            elif kinds[t, k] == 3:  # a hit past the usable range: no return, traced to the edge
                ranges[t, k] = rng.uniform(usable + 0.1, max_range - 0.1)
            else:                   # a hit inside the grid
                ranges[t, k] = rng.uniform(0.05, edge - 0.05)
    scans = LaserScans(poses=poses, ranges=ranges, angles=angles, max_range=max_range)
    rays = pcsm_scans_rays(scans.poses, scans.angles, scans.ranges, scans.valid, max_range, usable, grid.origin,
                           grid.resolution, grid.shape)
    labels = (rng.random(grid.n_cells) < 0.01).astype(np.uint8)
    for t, k, cells, hit, inside in rays:  # most in-grid hits' walls where they ended, every tiny end cell's
        if hit and inside and ((t, k) in tiny or rng.random() < 0.7):
            labels[cells[-1]] = 1
    return scans, grid, usable, labels, rays, tiny


@pytest.mark.parametrize("seed", range(3))
def test_evaluates_pcsm_energy_is_eq_26_traced_apart(seed):
    scans, grid, usable, labels, rays, tiny = clipped_reading_case(seed)
    want, per_ray = pcsm_scans_energy(PCSM, scans.poses, scans.angles, scans.ranges, scans.valid, scans.max_range,
                                      usable, grid.origin, grid.resolution, grid.shape, labels)
    # the case holds what it is about: clipped hits with their in-grid cells free (and not), tiny end
    # chords, and each of eq. 26's patterns
    clipped_free = [i for i, (_, _, c, hit, inside) in enumerate(rays) if hit and not inside and not labels[c].any()]
    assert len(clipped_free) >= 5 and any(hit and not inside and labels[c].any() for _, _, c, hit, inside in rays)
    assert {1.0, 900.0, 1000.0} <= set(per_ray)
    assert sum(per_ray[f] == 1.0 for f, (t, k, _, _, _) in enumerate(rays) if (t, k) in tiny) >= 3
    assert any(not hit for _, _, _, hit, _ in rays)
    graph = trace_rays(scans, grid, usable_range=usable, min_chord=0.0)  # as `slam-ogm evaluate --min-chord 0`
    assert graph.n_rays == len(rays)
    got = energy(graph, PCSM, labels)
    if got != want:  # name the rays that differ: their cells and hit flag as the package traced them
        diff = []
        for f, (t, k, cells, hit, inside) in enumerate(rays):
            pc = graph.ray_cells[graph.ray_ptr[f]:graph.ray_ptr[f + 1]].tolist()
            theirs = pcsm_ray_energy(PCSM, labels[pc], bool(graph.hit[f]), 0.0, np.zeros(len(pc)))
            if theirs != per_ray[f] or pc != cells or bool(graph.hit[f]) != (hit and inside):
                diff.append(f"scan {t} beam {k}: eq. 26 {per_ray[f]:g} (hit {hit}, reading in grid {inside}, "
                            f"{len(cells)} cells, end {cells[-1]}), package {theirs:g} (hit {bool(graph.hit[f])}, "
                            f"{len(pc)} cells, end {pc[-1]})")
        pytest.fail(f"package {got:g} != eq. 26 {want:g} on {len(diff)} rays:\n" + "\n".join(diff[:10]))
    assert labels_energy(graph_args(graph, PCSM), labels) == want
    # what the outside computation did: a clipped reading's in-grid cells read as a whole hit ray,
    # R2 (900) where the beam saw free cells to the edge: 899 more a ray
    outside = sum(PCSM.e_hit_free - PCSM.e_hit_last for _ in clipped_free)
    assert outside == 899.0 * len(clipped_free)
