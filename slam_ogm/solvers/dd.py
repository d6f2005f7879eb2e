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

One iteration is one pass over the rays and one over the edges (slam_ogm.graph.parallel): the first
applies the previous step to a ray's multipliers, solves its slave and keeps its labels (and
min-marginals, float32); the second adds them up per cell, in edge order, for the next step.
The rays' pass also measures the energy of the previous primal labelling (its cells are read
anyway), so that trace row is stamped one pass late (conservative); the last primal is
evaluated separately. The numbers are the same on any thread count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..graph.parallel import cell_tally, ordered_sum, ray_blocks
from ..model.factors import (
    edge_signature,
    first_occupied,
    labels_energy,
    max_ray_length,
    ray_energies,
    warm_edge_values,
)
from ..model.messages import ray_slave_min, ray_slave_min_marginals
from ..model.tables import graph_args
from .base import Callback, Options, Result, SolverState, Stop, Tracer, carried, expect_state, option
from .bp import BPOptions
from .bp import solve as bp_solve

STEPS = ("constant", "diminishing", "polyak")
WARM_STARTS = ("none", "bp-max")
POLYAK_PATIENCE = 10
PRIMALS = ("majority", "minmarginal")


@njit(cache=True, parallel=True)
def _dd_slaves(ga, max_len, blocks, alpha, shift, labels_in, lam, x, mm, want_mm, ray_dual, ray_energy):
    """Step every multiplier, lambda_e += alpha * x_e - shift[cell], and solve every slave.

    x (E,) holds the slaves' labels of the previous iteration on entry and of this one on exit;
    mm (E,) receives (want_mm) the slaves' min-marginal differences. ray_dual[f] and ray_energy[f]
    receive slave f's minimum and its energy under labels_in (the previous primal labels). Rays
    run in ray blocks on all cores; each writes only its own edges and rays.
    """
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    for b in prange(blocks.shape[0] - 1):
        g = np.empty(max_len)
        d = np.empty(max_len)
        xs = np.empty(max_len, dtype=np.uint8)
        out = np.empty(max_len)
        work = np.empty(2 * max_len + 2)
        for f in range(blocks[b], blocks[b + 1]):
            start = ray_ptr[f]
            n = ray_ptr[f + 1] - start
            a = ray_energies(ga, f, g)
            for k in range(n):
                e = start + k
                v = np.float32(lam[e] + (alpha * x[e] - shift[ray_cells[e]]))
                lam[e] = v
                d[k] = v
            first = first_occupied(ray_cells, start, n, labels_in)
            ray_energy[f] = g[first] if first < n else a
            if want_mm:
                ray_dual[f] = ray_slave_min_marginals(g, a, d, n, xs, out, work)
                for k in range(n):
                    mm[start + k] = out[k]
            else:
                ray_dual[f] = ray_slave_min(g, a, d, n, xs)
            for k in range(n):
                x[start + k] = xs[k]


def dd_iteration(ga, ray_cells, blocks, max_len, alpha, shift, labels, lam, x, mm, want_mm, ray_dual, ray_energy,
                  tally):
    """One iteration: multipliers stepped and slaves solved (ray blocks), then the per-cell tallies
    (cell parts); returns (dual, energy of the previous primal labels). The same numbers on any
    thread count."""
    _dd_slaves(ga, max_len, blocks, alpha, shift, labels, lam, x, mm, want_mm, ray_dual, ray_energy)
    cell_tally(ray_cells, x, lam, mm, want_mm, tally)
    return ordered_sum(ray_dual), ordered_sum(ray_energy)


@njit(cache=True)
def dd_primal(tally, degree, use_mm, labels):
    """Labels from the slaves, into labels.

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
    return disagreeing, sq_norm, excess


@njit(cache=True)
def next_shift(tally, inv_deg, alpha, shift):
    """shift_i = alpha * mean vote + residual / degree: the step's projection and the drift correction."""
    for i in range(shift.shape[0]):
        shift[i] = (alpha * tally[i, 0] + tally[i, 1]) * inv_deg[i]


@dataclass(frozen=True)
class DDOptions(Options):
    solver = "dd"
    bounded = True
    default_iters = 200

    step: str = option("constant", "step rule: constant alpha, diminishing alpha / sqrt(t), or polyak",
                       choices=STEPS, flag="step-rule")
    alpha: float = option(50.0, "step size (the paper's 50 with PCSM)", low=0.0, low_open=True, high=1e9,
                          flag="step")
    polyak_scale: float = option(1.0, "initial scale of the Polyak step", low=0.0, low_open=True,
                                 high=1e6)
    primal: str = option("minmarginal", "how a cell the slaves disagree on is labelled", choices=PRIMALS)
    warm_start: str = option("none", "first primal candidate: none, or the labels of warm_iters BP-max sweeps "
                             "(their CPU time counted), which also gives the Polyak step its first target",
                             choices=WARM_STARTS)
    warm_iters: int = option(5, "BP-max sweeps of warm_start bp-max", low=1, high=10**6)


def _step_size(rule: str, t: int, alpha: float, polyak_scale: float, best_energy: float, bound: float,
               sq_norm: float) -> float:
    if rule == "constant":
        return alpha
    if rule == "diminishing":
        return alpha / math.sqrt(t)
    if sq_norm <= 0.0 or not math.isfinite(best_energy):
        return alpha
    # rounded to float32, the multipliers' precision: the step then does not move with the last bits of the sums
    # it is made of, which depend on how they are grouped (across workers), while a step one bit apart flips the
    # slaves' ties (cells behind a return are indifferent) and the run goes another way
    return float(np.float32(polyak_scale * max(best_energy - bound, 0.0) / sq_norm))


# A handful of sweeps, each of every factor: the residual schedule would leave out settled ones only later, and
# across workers each tile chooses its own (the distributed DD's warm start is this one, tile by tile); from zero
# messages, as the tiles start
WARM_START_OPTIONS = BPOptions(semiring="max", schedule="flood", start="cold")


def warm_start_stop(tracer: Tracer, sweeps: int) -> Stop:
    """The BP-max warm start's stop: `sweeps` sweeps within what is left of DD's budget, no convergence rule."""
    left = tracer.max_seconds - tracer.elapsed()
    return Stop(max_iters=sweeps, max_seconds=left if left > 0 else 1e-9, converge_tol=0.0)


def _bp_warm_start(graph, model, sweeps: int, tracer: Tracer, labels: np.ndarray) -> float:
    """BP-max's labels after `sweeps` sweeps (or the budget) into `labels`; returns their energy, traced
    as iteration 0 on DD's clock.

    Why: with the beam model's small energy gaps the subgradient steps need tens of passes before
    DD's own primal comes near BP-max's (Stage cave, 0.05 m: E 96,333 / F1 0.951 after 10 passes,
    91,001 / 0.958 after 30, against BP-max's 89,425 / 0.971 after 5 sweeps), and a Polyak step
    aimed at a far-off first primal overshoots. (BP-max's messages as DD multipliers, lambda_fi =
    mean_g m_gi - m_fi, were tried: first-hit slaves exploit them, the bound fell to -5e6.)
    """
    warm = bp_solve(graph, model, WARM_START_OPTIONS, warm_start_stop(tracer, sweeps))
    labels[:] = warm.labels
    tracer.record(0, warm.energy)
    return float(warm.energy)


@dataclass(kw_only=True, slots=True)
class DDState(SolverState):
    """DD's warm start (`Result.state`, `init_state`).

    multipliers  (E,) float32 the cost of x = 1 on each edge of the graph `signature` names, or of a prefix
                 of this one (the same first rays, new rays appended): new edges start at 0, which keeps
                 every cell's sum at 0
    labels       (N,) uint8 the best primal labelling: a warm start's first candidate, when it fits the grid
    """

    multipliers: np.ndarray = field(metadata=carried("edge"))
    labels: np.ndarray | None = field(default=None, metadata=carried("cell"))


def solve(graph, model, options: DDOptions | None = None, stop: Stop | None = None, *,
          callback: Callback = None, init_state: DDState | None = None) -> Result:
    """Subgradient DD; `Result.bound` is the best lower bound, `Result.labels` the best primal labelling.

    init_state: `Result.state` of an earlier DD run on this graph or on a prefix of it (the
    same first rays, new rays appended, e.g. after more scans; see `DDState`): its multipliers are
    reused for the first edges and new edges start at 0; its labels, if they fit this grid, are the
    first primal candidate. DD is deterministic.
    """
    options = DDOptions() if options is None else options
    expect_state(init_state, DDState, "DD")
    run = _Run(graph, model, options, Tracer(stop, options, callback=callback), init_state)
    run.iterate()
    return run.result()


class DDLoop:
    """DD's loop and bookkeeping whatever holds the graph: the best primal and bound, the Polyak scale, the stop
    rule. A subclass runs the passes over the rays (`_pass`, `_primal`, `_primal_energy`, `_keep_labels`): one
    process's `_Run` below, or tiles of the graph across workers (slam_ogm/distributed/solve.py)."""

    def __init__(self, options: DDOptions, tracer: Tracer, best_energy: float):
        self.options, self.tracer = options, tracer
        self.best_energy = best_energy
        self.best_bound = -math.inf
        self.scale = options.polyak_scale
        self.bound_rose_at = 0
        self.history = {"dual": [], "disagreeing": [], "step": []}
        self.go_on = True
        self.agreed = False
        self.iteration = 0

    def _pass(self, alpha_t: float) -> tuple[float, float]:
        """Multipliers stepped by alpha_t, slaves solved, per-cell tallies; (dual, energy of the labels read)."""
        raise NotImplementedError

    def _primal(self) -> tuple[int, float, float]:
        """The primal labels from the tallies: (disagreeing cells, ||subgradient||^2, sum_i max(r_i, 0))."""
        raise NotImplementedError

    def _primal_energy(self) -> float:
        """The energy of the primal labels `_primal` made."""
        raise NotImplementedError

    def _keep_labels(self) -> None:
        """The primal labels last traced are the best yet: keep them."""
        raise NotImplementedError

    def _trace(self, iteration: int, e: float, bound: float) -> None:
        """Record a primal (still in `labels`) once its energy is known."""
        if e < self.best_energy:
            self.best_energy = e
            self._keep_labels()
        # The convergence window counts DD's own passes (rows 1, 2, ...): a warm start's row 0 has no bound,
        # which the rule reads as "the bound has not moved", and its energy is usually the best for a while
        # (BP-max's beats DD's first primals), so a window reaching back to it would stop DD as "converged"
        # after window passes while the bound still climbs. Only a full window of DD passes can converge.
        self.tracer.converging = iteration - self.tracer.converge_window >= 1
        self.go_on = self.tracer.record(iteration, e, bound) and self.go_on

    def _follow_bound(self, iteration: int, bound: float) -> None:
        """Keep the best bound; halve the Polyak scale when it has not risen for POLYAK_PATIENCE iterations."""
        if bound > self.best_bound:
            self.best_bound = bound
            self.bound_rose_at = iteration
        elif iteration - self.bound_rose_at >= POLYAK_PATIENCE:
            self.scale *= 0.5
            self.bound_rose_at = iteration

    def _last(self, iteration: int, disagreeing: int) -> bool:
        """Whether this iteration ends the solve: the slaves agree, the gap closed or the stop rule holds."""
        best_energy = self.best_energy
        self.agreed = agreed = disagreeing == 0
        proven = math.isfinite(best_energy) and best_energy - self.best_bound <= 1e-9 * max(1.0, abs(best_energy))
        if agreed or proven:
            self.tracer.stopped_by = self.tracer.stopped_by or ("slaves agree" if agreed else "gap closed")
        return agreed or proven or not self.go_on or self.tracer.out_of_budget(iteration)

    def iterate(self) -> None:
        o = self.options
        alpha_t = 0.0  # the first pass only solves the slaves at the initial multipliers
        pending = None  # (iteration, bound) of the primal whose energy the next pass returns
        while True:
            self.iteration += 1
            iteration = self.iteration
            dual, e_before = self._pass(alpha_t)
            if pending is not None:
                self._trace(pending[0], e_before, pending[1])
            disagreeing, sq_norm, excess = self._primal()
            bound = dual - excess
            self._follow_bound(iteration, bound)
            self.history["dual"].append(dual)
            self.history["disagreeing"].append(disagreeing)
            self.history["step"].append(alpha_t)
            if self._last(iteration, disagreeing):
                self._trace(iteration, self._primal_energy(), bound)
                return
            if iteration == 1:  # measured at once, so that the first step (Polyak's) knows an energy
                self._trace(iteration, self._primal_energy(), bound)
            else:
                pending = (iteration, bound)
            alpha_t = _step_size(o.step, iteration, o.alpha, self.scale, self.best_energy, bound, sq_norm)

    def result_of(self, best_labels: np.ndarray, state: DDState | None) -> Result:
        o, history = self.options, self.history
        return Result(method="dd", labels=best_labels, energy=float(self.best_energy), bound=self.tracer.bound,
                      trace=self.tracer.array(),
                      info={"step": o.step, "alpha": o.alpha, "primal": o.primal, "iterations": self.iteration,
                            "agreed": self.agreed, "stopped_by": self.tracer.stopped_by or "max_iters",
                            "dual": np.array(history["dual"]), "disagreeing": np.array(history["disagreeing"]),
                            "step_sizes": np.array(history["step"])},
                      state=state)


class _Run(DDLoop):
    """One DD solve in one process: multipliers, slaves' labels and per-cell tallies of the whole graph."""

    def __init__(self, graph, model, options: DDOptions, tracer: Tracer, init_state: DDState | None):
        self.graph, self.options, self.tracer = graph, options, tracer
        self.use_mm = options.primal == "minmarginal"
        self.args = graph_args(graph, model)
        self.max_len = int(max_ray_length(graph.ray_ptr))
        n_cells = graph.n_cells
        self.blocks = ray_blocks(graph.ray_ptr)
        self.degree = graph.degree()
        self.inv_deg = np.zeros(n_cells, dtype=np.float64)
        np.divide(1.0, self.degree, out=self.inv_deg, where=self.degree > 0)
        if init_state is None:
            self.lam = np.zeros(graph.n_edges, dtype=np.float32)
        else:
            self.lam = warm_edge_values(graph, init_state.multipliers, init_state.signature, name="multipliers",
                                        in_place=init_state.in_place)
        self.x = np.zeros(graph.n_edges, dtype=np.uint8)
        self.mm = np.zeros(graph.n_edges if self.use_mm else 1, dtype=np.float32)  # once, not per iteration
        self.ray_dual = np.zeros(graph.n_rays)
        self.ray_energy = np.zeros(graph.n_rays)
        self.tally = np.zeros((n_cells, 3))
        cell_tally(graph.ray_cells, self.x, self.lam, self.mm, False, self.tally)  # a warm start's float32 residue
        self.shift = np.zeros(n_cells)  # goes in the first pass, whose step is 0
        self.labels = np.zeros(n_cells, dtype=np.uint8)
        self.best_labels = np.zeros(n_cells, dtype=np.uint8)
        super().__init__(options, tracer, self._first_primal(model, init_state))


    def _first_primal(self, model, init_state: DDState | None) -> float:
        """The first primal candidate into best_labels (a warm start's labels, or BP-max's with that warm_start);
        returns its energy (inf without one)."""
        if init_state is not None and np.shape(init_state.labels) == (self.graph.n_cells,):
            self.best_labels[:] = init_state.labels
            return labels_energy(self.args, self.best_labels)
        if self.options.warm_start != "none":  # BP-max's labels, the one warm start there is
            return _bp_warm_start(self.graph, model, self.options.warm_iters, self.tracer, self.best_labels)
        return math.inf

    def _pass(self, alpha_t: float) -> tuple[float, float]:
        next_shift(self.tally, self.inv_deg, alpha_t, self.shift)
        return dd_iteration(self.args, self.graph.ray_cells, self.blocks, self.max_len, alpha_t, self.shift,
                            self.labels, self.lam, self.x, self.mm, self.use_mm, self.ray_dual, self.ray_energy,
                            self.tally)

    def _primal(self) -> tuple[int, float, float]:
        return dd_primal(self.tally, self.degree, self.use_mm, self.labels)

    def _primal_energy(self) -> float:
        return labels_energy(self.args, self.labels)

    def _keep_labels(self) -> None:
        self.best_labels[:] = self.labels

    def result(self) -> Result:
        return self.result_of(self.best_labels, DDState(multipliers=self.lam, labels=self.best_labels.copy(),
                                                      signature=edge_signature(self.graph)))
