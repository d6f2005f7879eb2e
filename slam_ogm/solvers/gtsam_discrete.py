"""The ray factor graph as a `gtsam.DiscreteFactorGraph`, for gtsam's exact discrete inference.

One `gtsam.DecisionTreeFactor` per ray over its cells (binary keys = cell indices), with the
table exp(-(theta_f - min theta_f)) over all 2^n labellings of the ray (normalised per factor,
which changes no marginal and no MAP labelling). gtsam then gives exact marginals
(`gtsam.DiscreteMarginals`, by variable elimination) and the exact MAP labelling (`optimize`)
of graphs small enough to eliminate: a check of any solver here, or a starting point for
gtsam's other discrete tools.

    from slam_ogm.solvers.gtsam_discrete import ray_graph_to_gtsam, discrete_map, discrete_marginals
    fg = ray_graph_to_gtsam(graph, model)          # graph: a RayGraph of short rays
    labels = discrete_map(graph, fg)               # (N,) uint8, exact MAP
    p = discrete_marginals(graph, fg)              # (N,) P(occupied); 1/2 where no ray looks

A ray of n cells costs a 2^n table, so rays are limited to `max_ray_cells` (default 16).
`ray_table(graph, model, f, bits) -> (2^n,) energies` replaces the package's own energies
(the factor kernels' first-hit tables) with any other, e.g. an independent oracle's.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..core.errors import UserError
from ..model.factors import first_hit_energy
from ..model.tables import graph_args

RayTable = Callable[[object, object, int, np.ndarray], np.ndarray]


def ray_bits(n: int) -> np.ndarray:
    """(2^n, n) 0/1 labellings of a ray's n cells (sensor first) in gtsam's table order:
    the first key varies slowest, so row j sets cell k to bit n-1-k of j."""
    return ((np.arange(2**n)[:, None] >> np.arange(n - 1, -1, -1)) & 1).astype(np.uint8)


def first_hit_table(graph, model, f: int, bits: np.ndarray, *, ga=None) -> np.ndarray:
    """theta_f of every labelling in `bits`, from the package's factor kernels (first-hit form).

    `ga`: the graph's kernel arguments, when the caller builds them once for many rays."""
    ga = graph_args(graph, model) if ga is None else ga
    n = bits.shape[1]
    by_first = np.array([first_hit_energy(ga, f, m) for m in range(n + 1)])
    first = np.where(bits.any(axis=1), bits.argmax(axis=1), n)
    return by_first[first]


def ray_graph_to_gtsam(graph, model, *, ray_table: RayTable | None = None, max_ray_cells: int = 16):
    """A `gtsam.DiscreteFactorGraph` with one table factor per ray of `graph` under `model`."""
    import gtsam

    if ray_table is None:
        ga = graph_args(graph, model)

        def table_of(graph, model, f, bits):
            return first_hit_table(graph, model, f, bits, ga=ga)
    else:
        table_of = ray_table
    fg = gtsam.DiscreteFactorGraph()
    for f in range(graph.n_rays):
        cells = graph.ray_cells[graph.ray_ptr[f]:graph.ray_ptr[f + 1]]
        n = int(cells.shape[0])
        if n > max_ray_cells:
            raise UserError(f"ray {f} crosses {n} cells: a gtsam table of 2^{n} entries is too big "
                            f"(max_ray_cells={max_ray_cells})")
        theta = np.asarray(table_of(graph, model, f, ray_bits(n)), dtype=np.float64)
        p = np.exp(-(theta - theta.min()))
        keys = gtsam.DiscreteKeys()
        for c in cells:
            keys.push_back((int(c), 2))
        fg.push_back(gtsam.DecisionTreeFactor(keys, (p / p.sum()).tolist()))
    return fg


def discrete_marginals(graph, fg) -> np.ndarray:
    """(N,) exact P(occupied) of every cell by gtsam's elimination; 1/2 for cells no ray crosses."""
    import gtsam

    marginals = gtsam.DiscreteMarginals(fg)
    out = np.full(graph.n_cells, 0.5)
    for c in np.unique(graph.ray_cells):
        out[c] = marginals.marginalProbabilities((int(c), 2)).ravel()[1]
    return out


def discrete_map(graph, fg) -> np.ndarray:
    """(N,) uint8 exact MAP labelling (gtsam's max-product elimination); 0 for cells no ray crosses."""
    values = fg.optimize()
    out = np.zeros(graph.n_cells, dtype=np.uint8)
    for c in np.unique(graph.ray_cells):
        out[c] = values[int(c)]
    return out
