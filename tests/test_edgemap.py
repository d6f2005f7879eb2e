"""EdgeMap against maps applied edge by edge, written apart."""

from __future__ import annotations

import numpy as np

from slam_ogm.graph.edgemap import DEAD, EdgeMap


def apply(runs, n):
    """(n,) where each edge of [0, n) goes under runs [(src, dst, length)], -1: nowhere."""
    out = np.full(n, -1)
    for s, d, k in runs:
        out[s:s + k] = np.arange(d, d + k)
    return out


def through(m: EdgeMap, x: np.ndarray) -> np.ndarray:
    shift = m.shifts[np.searchsorted(m.starts, x, side="right") - 1]
    return np.where(shift == DEAD, -1, x + np.where(shift == DEAD, 0, shift))


def random_runs(rng, n):
    """Runs in order over [0, n) with gaps (edges taken out), to targets in order with gaps (edges put in)."""
    runs, s, d = [], 0, 0
    while s < n:
        s += int(rng.integers(0, 4))
        d += int(rng.integers(0, 4))
        k = int(min(rng.integers(1, 8), n - s))
        if k > 0:
            runs.append((s, d, k))
        s, d = s + max(k, 0), d + max(k, 0)
    return runs


def test_maps_of_runs_and_their_compositions_send_each_edge_where_the_runs_do():
    rng = np.random.default_rng(0)
    for _ in range(100):
        n = int(rng.integers(1, 60))
        first = random_runs(rng, n)
        m = EdgeMap.of_runs(*zip(*first)) if first else EdgeMap.of_runs([], [], [])
        x = np.arange(n)
        assert np.array_equal(through(m, x), apply(first, n))
        n2 = int(max([d + k for _, d, k in first], default=0))
        second = random_runs(rng, n2)
        both = m.then(EdgeMap.of_runs(*zip(*second)) if second else EdgeMap.of_runs([], [], []))
        once = apply(first, n)
        twice = np.where(once >= 0, apply(second, max(n2, 1))[np.maximum(once, 0)], -1)
        assert np.array_equal(through(both, x), twice)
        lo, hi = both.live_ranges(n)
        covered = np.zeros(int(max(hi.max(initial=0), 1)), bool)
        for a, b in zip(lo, hi):
            covered[a:b] = True
        assert sorted(np.flatnonzero(covered)) == sorted(twice[twice >= 0])
