"""Brute-force oracles over every labelling of a tiny factor graph (up to ~20 cells).

Energies come from `tests.energy_oracle` (the paper's equations written out), not from the
package's factor kernels, so a wrong model in the package cannot hide behind its own oracle.
"""

from __future__ import annotations

import numpy as np

from tests.energy_oracle import ray_inputs, ray_table


def all_labellings(n_cells: int) -> np.ndarray:
    """(2^n, n) uint8, row j = binary digits of j."""
    j = np.arange(2**n_cells, dtype=np.int64)[:, None]
    return ((j >> np.arange(n_cells)) & 1).astype(np.uint8)


def all_energies(graph, model) -> tuple[np.ndarray, np.ndarray]:
    xs = all_labellings(graph.n_cells)
    es = np.zeros(xs.shape[0])
    for f in range(graph.n_rays):  # one table per ray over its own cells, looked up for every labelling
        cells = ray_inputs(graph, f)[0]
        n = cells.shape[0]
        table = ray_table(graph, model, f, all_labellings(n))
        es += table[(xs[:, cells].astype(np.int64) << np.arange(n)).sum(axis=1)]
    return xs, es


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
    from slam_ogm.model.sensor import SensorModel

    return SensorModel("beam", sigma0=0.6, sigma1=0.05, z_max=12.0, cell_sigma=0.0)


def tiny_chord_model():
    """tiny_beam_model with the chord hit shape (models.HIT_SHAPES): the sensor's own width."""
    from slam_ogm.model.sensor import SensorModel

    return SensorModel("beam", sigma0=0.3, sigma1=0.05, z_max=12.0, cell_sigma=0.0, hit_shape="chord", hit_scale=1.0)
