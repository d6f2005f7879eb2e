"""Brute-force oracles over every labelling of a tiny factor graph (up to ~20 cells)."""

from __future__ import annotations

import numpy as np

from slam_ogm.factors import energy


def all_labellings(n_cells: int) -> np.ndarray:
    """(2^n, n) uint8, row j = binary digits of j."""
    j = np.arange(2**n_cells, dtype=np.int64)[:, None]
    return ((j >> np.arange(n_cells)) & 1).astype(np.uint8)


def all_energies(graph, model) -> tuple[np.ndarray, np.ndarray]:
    xs = all_labellings(graph.n_cells)
    return xs, np.array([energy(graph, model, x) for x in xs])


def exact_minimum(graph, model) -> tuple[float, np.ndarray]:
    xs, es = all_energies(graph, model)
    j = int(np.argmin(es))
    return float(es[j]), xs[j]


def exact_marginals(graph, model) -> np.ndarray:
    """P(x_i = 1) under P(x) proportional to exp(-E(x))."""
    xs, es = all_energies(graph, model)
    w = np.exp(-(es - es.min()))
    return (w[:, None] * xs).sum(axis=0) / w.sum()


def tiny_beam_model():
    """The beam model scaled to hand-made graphs (1 m cells, rays of a few cells, 12 m range)."""
    from slam_ogm.models import SensorModel

    return SensorModel("beam", sigma0=0.6, sigma1=0.05, z_max=12.0, cell_sigma=0.0)
