"""Per-cell occupancy probabilities from a solver's final beliefs, their scale fitted on held-out scans.

BP-max and BP-sum end with a belief per cell. Methods that end with labels alone (DD, SRMP) get the
conditional one instead (`conditional_beliefs`): the energy of the cell occupied less free with every
other cell as the map has it, one flip's energy (what an MH proposal computes). SRMP's own beliefs (its
factors' min-marginals summed) ranked intel's held-out points worse than its labels did (AUC 0.758).

BP's belief b of a cell (the least energy with it occupied less the least with it free, max-product; the
log-odds of its marginal, sum-product) ranks cells well, but read as log-odds it is far too sure of
itself: every ray counts as independent evidence, while the rays of one scan share its pose's error and
neighbouring rays one wall. On intel most cells come out below 1e-8 or above 1 - 1e-8, so that float32
probabilities tie at 1 over most of the walls, and a held-out AUC drops from 0.950 to 0.915.

So the probability is P = 1 / (1 + exp(t b)) with one scale t (Platt scaling with one parameter), fitted
by maximum likelihood to the points of the Hilbert-maps protocol on the scans the model choice held out
(on its BP-max map: one scale for BP's beliefs, one for the conditional ones)
(`eval.auc.beam_points`: each returning beam's end point occupied, points along it free). Evidence adds up
over the rays through a cell, so the scale is kept per ray, t = rate / rays of the map's graph: a map of
the whole log (more rays than the calibration sample) gets a proportionally smaller t.
"""

from __future__ import annotations

import math

import numpy as np

from ..eval.auc import beam_points
from ..graph.parallel import cell_sums, ray_blocks
from ..model.factors import flip_energy_edges, max_ray_length
from ..model.tables import graph_args
from ..solvers.bp import belief_marginals

_LOG_T = (-12.0, 2.0)  # the scale's search interval, as log10 t
_SEARCH_STEPS = 50  # the interval shrinks to 14 * 0.618^50 ~ 5e-10 decades


def belief_probabilities(beliefs: np.ndarray, scale: float) -> np.ndarray:
    """P(occupied) = 1 / (1 + exp(scale b)) per cell, float32: BP's reading of beliefs, at `scale`."""
    return belief_marginals(scale * np.asarray(beliefs, np.float64))


def conditional_beliefs(graph, model, labels: np.ndarray) -> np.ndarray:
    """(N,) energy of each cell occupied less free, every other cell as `labels` has it (0 where no ray is):
    each edge's share (`model.factors.flip_energy_edges`) summed per cell, two passes over the edges and an
    edge-sized float32 buffer (MH's cell-by-cell flips cost a transpose and its slot tables, most of the
    model choice's probability fit)."""
    labels = np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1)
    edges = np.empty(graph.n_edges, dtype=np.float32)
    flip_energy_edges(graph_args(graph, model), int(max_ray_length(graph.ray_ptr)), ray_blocks(graph.ray_ptr),
                      labels, edges)
    out = np.zeros(graph.n_cells, dtype=np.float64)
    cell_sums(graph.ray_cells, edges, out)
    return out


def held_out_points(held, grid, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cells, occupied points, free points): the held-out scans' points (`eval.auc.beam_points`) that lie in
    observed cells, counted per cell: what `fit_scale` fits a map's beliefs to (b = beliefs[cells]). A cell's
    points share its belief, so the likelihood is a sum over cells (the bench log's sample: 2.15 M points in
    53 k cells)."""
    cell, occupied, _, _ = beam_points(held, grid)
    seen = cell >= 0
    seen[seen] = np.asarray(observed, bool).reshape(-1)[cell[seen]]
    cell, occupied = cell[seen], occupied[seen]
    points = np.bincount(cell, minlength=grid.n_cells)  # a pass over the grid, not a sort of the points
    cells = np.flatnonzero(points)
    n_occupied = np.bincount(cell, weights=occupied, minlength=grid.n_cells)[cells]
    return cells, n_occupied, points[cells] - n_occupied


def fit_scale(b: np.ndarray, n_occupied: np.ndarray, n_free: np.ndarray) -> float:
    """Maximum-likelihood t of P(occupied) = 1 / (1 + exp(t b)) for points with beliefs b, n_occupied of them
    occupied and n_free free at each b (golden-section search on log t: the log-likelihood is concave in
    t); 1 without points of both labels."""
    b = np.asarray(b, np.float64)
    n_occupied, n_free = np.asarray(n_occupied, np.float64), np.asarray(n_free, np.float64)
    if b.size == 0 or not n_occupied.any() or not n_free.any():
        return 1.0

    def neg_log_likelihood(log_t: float) -> float:  # -log P(y) = log(1 + exp(t b)) if occupied, else of -t b
        tb = (10.0 ** log_t) * b
        # products summed, not `@`: BLAS's threaded dot took 18 ms of a 20 ms evaluation on a busy 2-core machine
        return float((n_occupied * np.logaddexp(0.0, tb)).sum() + (n_free * np.logaddexp(0.0, -tb)).sum())

    lo, hi = _LOG_T
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    a, c = hi - golden * (hi - lo), lo + golden * (hi - lo)
    fa, fc = neg_log_likelihood(a), neg_log_likelihood(c)
    for _ in range(_SEARCH_STEPS):
        if fa < fc:
            hi, c, fc = c, a, fa
            a = hi - golden * (hi - lo)
            fa = neg_log_likelihood(a)
        else:
            lo, a, fa = a, c, fc
            c = lo + golden * (hi - lo)
            fc = neg_log_likelihood(c)
    return float(10.0 ** (0.5 * (lo + hi)))
