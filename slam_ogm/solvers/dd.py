"""Subgradient dual decomposition with one slave per ray factor (paper Alg. 2, Sec. V-B, VI-D).

Slave f minimises theta_f(x^f) + sum_{i in f} lambda_fi x^f_i exactly in O(n)
(`factors.ray_slave_min`). The multipliers, one float32 per edge (the cost of x = 1; x = 0
costs 0), sum to zero over the factors of every cell, so the sum of the slave minima is a
lower bound on the minimum energy. The projected subgradient step

    lambda_fi += alpha_t * (x^f_i - mean_{f' in n(i)} x^{f'}_i)

keeps those sums at zero. float32 rounding still lets them drift, so every step also
removes each cell's residual sum r_i = sum_f lambda_fi (spread over its edges), and the
reported bound, dual - sum_i max(r_i, 0), stays a valid bound whatever is left of r.

Step rules:  constant     alpha_t = alpha (the paper uses 50 with PCSM)
             diminishing  alpha_t = alpha / sqrt(t)
             polyak       alpha_t = scale * (best energy - bound_t) / ||subgradient_t||^2, the scale
                          starting at polyak_scale and halved whenever the best bound has not
                          risen for POLYAK_PATIENCE iterations (the best energy overestimates
                          the optimum, and a too-long step makes the dual oscillate)

Primal labels: a cell on which all its slaves agree takes the agreed value. A disagreeing
cell is decided by `primal`:
  minmarginal   (default) the sign of the sum of the slaves' min-marginal differences of
                their reparametrised factors, a vote weighted by how strongly each slave
                cares; costs a backward scan of every ray on top of the slave's (~10%).
  majority      the slaves' vote, ties going to occupied.
(Eq. 24's sign of the summed multipliers carries no information here: the projection keeps
that sum at 0.) On a simulated cave (PCSM, 18 M edges) minmarginal reached lower energies
in the same CPU time with either step rule.
The best primal energy and the best bound are kept; the solver stops when no cell is
disagreeing (the agreed labelling is then optimal) or the relative gap is below the stop rule's gap_tol.

One iteration is a single pass over the edges: the kernel applies the previous step to a
ray's multipliers, solves the slave and casts its votes for the next step. The same pass
measures the energy of the previous primal labelling (its cells are read anyway), so that
trace row is stamped one pass late (conservative); the last primal is evaluated separately.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numba
from numba import njit, prange

from ..factors import (edge_signature, graph_args, labels_energy, max_ray_length, ray_energies, ray_slave_min,
                       ray_slave_min_marginals, sum_edges_per_cell, warm_edge_values)
from .base import Callback, Options, Result, Stop, Tracer, option

STEPS = ("constant", "diminishing", "polyak")
WARM_STARTS = ("none", "bp-max")
POLYAK_PATIENCE = 10
PRIMALS = ("majority", "minmarginal")


_RAY_BLOCKS = 64  # independent blocks of rays per pass: any thread count gives the same numbers


@njit(cache=True, parallel=True)
def _dd_slaves(ga, max_len, alpha, cell_in, lam, x, mm, want_mm, ray_dual, ray_energy, n_blocks, tally):
    """Step every multiplier, lambda_e += alpha * x_e - shift[cell], and solve every slave.

    cell_in (N, 2) holds per cell the shift and the previous primal label (0 or 1). x (E,)
    holds the slaves' labels of the previous iteration on entry and of this one on exit;
    mm (E,) receives (want_mm) the slaves' min-marginal differences. ray_dual[f] and
    ray_energy[f] receive slave f's minimum and its energy under the previous primal labels.
    Rays run in n_blocks blocks on all cores; each writes only its own edges and rays. With one
    block (one thread) the slaves add straight into tally (N, 3), zeroed by the caller, and mm
    is not written: the fused pass of one core, whose sums come out in the same edge order as
    `_dd_tally`'s (so the numbers are the same on any thread count).
    """
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    n_rays = ray_ptr.shape[0] - 1
    fused = n_blocks == 1
    for b in prange(n_blocks):
        g = np.empty(max_len)
        d = np.empty(max_len)
        xs = np.empty(max_len, dtype=np.uint8)
        out = np.empty(max_len)
        work = np.empty(2 * max_len + 2)
        for f in range(n_rays * b // n_blocks, n_rays * (b + 1) // n_blocks):
            start = ray_ptr[f]
            n = ray_ptr[f + 1] - start
            a = ray_energies(ga, f, g)
            first = n
            for k in range(n):
                e = start + k
                c = ray_cells[e]
                v = np.float32(lam[e] + (alpha * x[e] - cell_in[c, 0]))
                lam[e] = v
                d[k] = v
                if cell_in[c, 1] != 0.0 and first == n:
                    first = k
            ray_energy[f] = g[first] if first < n else a
            if want_mm:
                ray_dual[f] = ray_slave_min_marginals(g, a, d, n, xs, out, work)
            else:
                ray_dual[f] = ray_slave_min(g, a, d, n, xs)
            for k in range(n):
                e = start + k
                x[e] = xs[k]
                if fused:
                    c = ray_cells[e]
                    tally[c, 0] += xs[k]
                    tally[c, 1] += d[k]
                    if want_mm:
                        tally[c, 2] += out[k]
                elif want_mm:
                    mm[e] = out[k]


@njit(cache=True, parallel=True)
def _dd_tally(cell_ptr, cell_edges, x, lam, mm, want_mm, tally):
    """Per cell, over its edges in edge order: slaves saying occupied, sum of the multipliers and
    (want_mm) of the min-marginal differences. Cells run on all cores; each writes its own row."""
    for c in prange(cell_ptr.shape[0] - 1):
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        for s in range(cell_ptr[c], cell_ptr[c + 1]):
            e = cell_edges[s]
            s0 += x[e]
            s1 += lam[e]
            if want_mm:
                s2 += mm[e]
        tally[c, 0] = s0
        tally[c, 1] = s1
        tally[c, 2] = s2


@njit(cache=True)
def _ordered_sums(ray_dual, ray_energy):
    """Sums in ray order, the same whatever the threads did."""
    dual = 0.0
    energy = 0.0
    for f in range(ray_dual.shape[0]):
        dual += ray_dual[f]
        energy += ray_energy[f]
    return dual, energy


def _dd_iteration(ga, cells, max_len, alpha, cell_in, lam, x, mm, want_mm, ray_dual, ray_energy, tally):
    """One pass: multipliers stepped, slaves solved, tallies per cell; returns (dual, energy of the
    previous primal labels). Per-cell rows of tally (N, 3) share a cache line. On one thread the
    tallies are added as the slaves go (one pass over the edges); on more, the slaves run in
    independent ray blocks and each cell gathers its edges afterwards."""
    n_blocks = 1 if numba.get_num_threads() == 1 else max(1, min(_RAY_BLOCKS, ray_dual.shape[0]))
    if want_mm and mm.shape[0] != x.shape[0]:
        n_blocks = 1  # the solve began on one thread: no per-edge buffer for the gather
    if n_blocks == 1:
        tally[:] = 0.0
    _dd_slaves(ga, max_len, alpha, cell_in, lam, x, mm, want_mm, ray_dual, ray_energy, n_blocks, tally)
    if n_blocks > 1:
        _dd_tally(cells[0], cells[1], x, lam, mm, want_mm, tally)
    return _ordered_sums(ray_dual, ray_energy)


@njit(cache=True)
def _dd_primal(tally, degree, use_mm, labels, cell_in):
    """Labels from the slaves, into labels and cell_in[:, 1].

    Returns (disagreeing cells, ||projected subgradient||^2, sum_i max(r_i, 0)).
    """
    disagreeing = 0
    sq_norm = 0.0
    excess = 0.0
    for i in range(tally.shape[0]):
        v = tally[i, 0]
        resid = tally[i, 1]
        if resid > 0.0:
            excess += resid
        n = degree[i]
        if n == 0 or v == 0:
            x = 0
        elif v == n:
            x = 1
        else:
            disagreeing += 1
            sq_norm += v - v * v / n
            if use_mm:
                x = 1 if tally[i, 2] < 0.0 else 0
            else:
                x = 1 if 2 * v >= n else 0
        labels[i] = x
        cell_in[i, 1] = x
    return disagreeing, sq_norm, excess


@njit(cache=True)
def _next_shift(tally, inv_deg, alpha, cell_in):
    """shift_i = alpha * mean vote + residual / degree: the step's projection and the drift correction."""
    for i in range(cell_in.shape[0]):
        cell_in[i, 0] = (alpha * tally[i, 0] + tally[i, 1]) * inv_deg[i]


@dataclass(frozen=True)
class DDOptions(Options):
    solver = "dd"
    bounded = True
    default_iters = 200

    step: str = option("constant", "step rule: constant alpha, diminishing alpha / sqrt(t), or polyak",
                       choices=STEPS, flag="step-rule")
    alpha: float = option(50.0, "step size (the paper's 50 with PCSM)", low=0.0, low_open=True, flag="step")
    polyak_scale: float = option(1.0, "initial scale of the Polyak step", low=0.0, low_open=True)
    primal: str = option("minmarginal", "how a cell the slaves disagree on is labelled", choices=PRIMALS)
    warm_start: str = option("none", "first primal candidate: none, or the labels of warm_iters BP-max sweeps "
                             "(their CPU time counted), which also gives the Polyak step its first target",
                             choices=WARM_STARTS)
    warm_iters: int = option(5, "BP-max sweeps of warm_start bp-max", low=1)


def _step_size(rule: str, t: int, alpha: float, polyak_scale: float, best_energy: float, bound: float,
               sq_norm: float) -> float:
    if rule == "constant":
        return alpha
    if rule == "diminishing":
        return alpha / math.sqrt(t)
    if sq_norm <= 0.0 or not math.isfinite(best_energy):
        return alpha
    return polyak_scale * max(best_energy - bound, 0.0) / sq_norm


def _bp_warm_start(graph, model, sweeps: int, tracer: Tracer, labels: np.ndarray) -> float:
    """BP-max's labels after `sweeps` sweeps (or the budget) into `labels`; returns their energy, traced
    as iteration 0 on DD's clock.

    Why: with the beam model's small energy gaps the subgradient steps need tens of passes before
    DD's own primal comes near BP-max's (Stage cave, 0.05 m: E 96,333 / F1 0.951 after 10 passes,
    91,001 / 0.958 after 30, against BP-max's 89,425 / 0.971 after 5 sweeps), and a Polyak step
    aimed at a far-off first primal overshoots. (BP-max's messages as DD multipliers, lambda_fi =
    mean_g m_gi - m_fi, were tried: first-hit slaves exploit them, the bound fell to -5e6.)
    """
    from .bp import BPOptions, solve as bp_solve

    left = tracer.max_seconds - tracer.elapsed()
    warm = bp_solve(graph, model, BPOptions(semiring="max"),
                    Stop(max_iters=sweeps, max_seconds=left if left > 0 else 1e-9, converge_tol=0.0))
    labels[:] = warm.labels
    tracer.record(0, warm.energy)
    return float(warm.energy)


def solve(graph, model, options: DDOptions | None = None, stop: Stop | None = None, *,
          callback: Callback = None, init_state: dict | None = None) -> Result:
    """Subgradient DD; `Result.bound` is the best lower bound, `Result.labels` the best primal labelling.

    init_state: `Result.state` of an earlier DD run on this graph or on a prefix of it (the
    same first rays, new rays appended, e.g. after more scans): its multipliers are reused
    for the first edges and new edges start at 0, which keeps every cell's sum at 0; its
    labels, if they fit this grid, are the first primal candidate. DD is deterministic.
    """
    options = DDOptions() if options is None else options
    step, alpha, polyak_scale, primal = options.step, options.alpha, options.polyak_scale, options.primal
    tracer = Tracer(stop, options, callback=callback)
    args = graph_args(graph, model)
    max_len = int(max_ray_length(graph.ray_ptr))
    n_cells = graph.n_cells
    cells = graph.transpose()  # the tally gathers each cell's edges, so cells run in parallel
    degree = np.diff(cells[0]).astype(np.int32)
    inv_deg = np.zeros(n_cells, dtype=np.float64)
    np.divide(1.0, degree, out=inv_deg, where=degree > 0)
    lam = (warm_edge_values(graph, init_state, "multipliers") if init_state
           else np.zeros(graph.n_edges, dtype=np.float32))
    x = np.zeros(graph.n_edges, dtype=np.uint8)
    use_mm = primal == "minmarginal"
    # float64, as the fused one-thread pass sums them: the same numbers on any thread count
    mm = np.zeros(graph.n_edges if use_mm and numba.get_num_threads() > 1 else 1)  # once, not per iteration
    ray_dual = np.zeros(graph.n_rays)
    ray_energy = np.zeros(graph.n_rays)
    tally = np.zeros((n_cells, 3))
    sum_edges_per_cell(graph.ray_cells, lam, tally[:, 1])
    cell_in = np.zeros((n_cells, 2))
    _next_shift(tally, inv_deg, 0.0, cell_in)  # a warm start's float32 residue is removed by the first pass
    labels = np.zeros(n_cells, dtype=np.uint8)
    best_labels = np.zeros(n_cells, dtype=np.uint8)
    best_energy = math.inf
    if init_state and np.shape(init_state.get("labels")) == (n_cells,):
        best_labels[:] = init_state["labels"]
        best_energy = labels_energy(args, best_labels)
    elif options.warm_start == "bp-max":
        best_energy = _bp_warm_start(graph, model, options.warm_iters, tracer, best_labels)
    best_bound = -math.inf
    scale = polyak_scale
    bound_rose_at = 0
    history = {"dual": [], "disagreeing": [], "step": []}
    go_on = True

    def trace(iteration: int, e: float, bound: float) -> None:
        """Record a primal (still in `labels`) once its energy is known."""
        nonlocal best_energy, go_on
        if e < best_energy:
            best_energy = e
            best_labels[:] = labels
        go_on = tracer.record(iteration, e, bound) and go_on

    alpha_t = 0.0  # the first pass only solves the slaves at the initial multipliers
    pending = None  # (iteration, bound) of the primal whose energy the next pass returns
    iteration = 0
    while True:
        iteration += 1
        dual, e_before = _dd_iteration(args, cells, max_len, alpha_t, cell_in, lam, x, mm, use_mm, ray_dual,
                                       ray_energy, tally)
        if pending is not None:
            trace(pending[0], e_before, pending[1])
        disagreeing, sq_norm, excess = _dd_primal(tally, degree, use_mm, labels, cell_in)
        bound = dual - excess
        if bound > best_bound:
            best_bound = bound
            bound_rose_at = iteration
        elif iteration - bound_rose_at >= POLYAK_PATIENCE:
            scale *= 0.5
            bound_rose_at = iteration
        history["dual"].append(dual)
        history["disagreeing"].append(disagreeing)
        history["step"].append(alpha_t)
        agreed = disagreeing == 0
        proven = math.isfinite(best_energy) and best_energy - best_bound <= 1e-9 * max(1.0, abs(best_energy))
        if agreed or proven:
            tracer.stopped_by = tracer.stopped_by or ("slaves agree" if agreed else "gap closed")
        if agreed or proven or not go_on or tracer.out_of_budget(iteration):
            trace(iteration, labels_energy(args, labels), bound)
            break
        if iteration == 1:  # measured at once, so that the first step (Polyak's) knows an energy
            trace(iteration, labels_energy(args, labels), bound)
        else:
            pending = (iteration, bound)
        alpha_t = _step_size(step, iteration, alpha, scale, best_energy, bound, sq_norm)
        _next_shift(tally, inv_deg, alpha_t, cell_in)
    return Result(method="dd", labels=best_labels, energy=float(best_energy), bound=tracer.bound,
                  trace=tracer.array(),
                  info={"step": step, "alpha": alpha, "primal": primal, "iterations": iteration, "agreed": agreed,
                        "stopped_by": tracer.stopped_by or "max_iters",
                        "dual": np.array(history["dual"]), "disagreeing": np.array(history["disagreeing"]),
                        "step_sizes": np.array(history["step"])},
                  state={"multipliers": lam, "labels": best_labels.copy(), **edge_signature(graph)})
