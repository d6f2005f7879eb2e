"""Loopy belief propagation on the ray factor graph, sum-product or max-product (paper Sec. V-A, VI-C).

Messages live on edges, one float32 each: the energy difference m(1) - m(0) of the
factor-to-cell message (a log-ratio; binary cells need nothing more). A cell's belief
is the sum of its incoming factor messages, and the cell-to-factor message is that
belief minus the factor's own message (eq. 18), so only factor-to-cell messages are
stored. Each factor update is the O(n) first-hit scan of `factors.ray_sum_messages`
(eq. 17, 32-33) or `factors.ray_min_marginals` (eq. 20).

Schedules, one sweep per iteration:
  flood   every factor reads the beliefs of the previous sweep (Jacobi); the new beliefs are
          summed while the messages are written, so a sweep is one pass over the edges.
  residual  flooding whose max-product sweeps update only the factors that still move: after each
          sweep, those whose messages moved by more than SETTLING_TOL of their size and those through
          a cell whose label flipped. The settled factors' messages are kept, so the sweeps are the
          flooding ones with the settled factors' last small moves left out: on the bench's 1.7 M-ray
          log the same energies sweep for sweep to the 17th, at 8.3 sweeps' worth of edges instead of 17
          (intel, 9.2 M edges, whose swing keeps 8 % active: flooding's 12-sweep energy at 9.8 sweeps' worth).
          Sum-product sweeps flood (its messages must settle to tol everywhere).
  random  the paper's random order, done per factor: factors in a fresh random permutation,
          each updating all its outgoing messages from the current beliefs, which are kept up
          to date incrementally (Gauss-Seidel).
Both damp a message as new = (1 - damping) * update + damping * old.

Beliefs b_i = sum of messages give P(x_i = 1) = 1 / (1 + e^{b_i}) (eq. 19) and labels
x_i = [b_i < 0] (eq. 21, and marginal > 0.5 for sum-product); cells no ray sees stay free.

Energy trace: a flooding sweep reads every belief anyway, so it also returns the energy of
the labels it read, those of the previous sweep, at almost no cost; that trace row is
stamped when the sweep ends, one sweep late (conservative). The last sweep's labels, and
the random schedule's, are evaluated by `factors.labels_energy`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..core.errors import UserError
from ..graph.parallel import add_ray_sums, cell_sums, edge_values, ordered_sum, ray_blocks
from ..model.factors import (
    edge_signature,
    first_occupied,
    labelled_energy,
    labels_energy,
    max_ray_length,
    ray_energies,
    warm_edge_values,
)
from ..model.messages import ray_min_marginals, ray_sum_messages
from ..model.tables import graph_args, has_tables
from .base import Callback, Options, Result, SolverState, Stop, Tracer, carried, expect_state, option

# A factor whose messages still move by more than this share of their size is still settling: an incremental
# solve's state marks it ("unsettled_rays"), for the next one to update again. After a cold BP-max solve that
# converged (simulated cave 60 s, 0.05 m, beam model), the share of rays moving by more than tol * max(1, |m|)
# in their last sweep: tol 1e-4 (BP's own message tol) 100 %, 1e-3 46 %, 1e-2 4 %, 1e-1 0.8 %.
SETTLING_TOL = 1e-2


@njit(cache=True, inline="always")
def _bp_ray(ga, f, soft, damping, tol, msg, beliefs_in, prev, g, d, out, work):
    """New outgoing messages of factor f from beliefs_in; the old ones are left in prev[0:n] and
    the ray's first-hit table in g[0:n].

    Returns (largest change, number of unsettled messages, A_f, number of messages still settling). A
    message is unsettled when it moved by more than tol * max(1, |message|): float32 messages of
    factors with energies in the thousands cannot settle to ~1e-4 absolute; still settling, by more
    than SETTLING_TOL * max(1, |message|).
    """
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    start = ray_ptr[f]
    n = ray_ptr[f + 1] - start
    a = ray_energies(ga, f, g)
    for k in range(n):
        e = start + k
        d[k] = beliefs_in[ray_cells[e]] - msg[e]
    if soft:
        ray_sum_messages(g, a, d, n, False, out, work)
    else:
        ray_min_marginals(g, a, d, n, False, out, work)
    take = 1.0 - damping
    worst = 0.0
    unsettled = 0
    settling = 0
    for k in range(n):
        e = start + k
        old = np.float64(msg[e])
        new32 = np.float32(take * out[k] + damping * old)
        new = np.float64(new32)
        prev[k] = old
        msg[e] = new32
        change = abs(new - old)
        worst = max(worst, change)
        scale = max(1.0, abs(new))
        unsettled += change > tol * scale
        settling += change > SETTLING_TOL * scale
    return worst, unsettled, a, settling


@njit(cache=True, inline="always")
def _scratch(max_len):
    """One thread's buffers for `_bp_ray`: g, d, out, prev (max_len each) and work (2 max_len + 2)."""
    return np.empty(max_len), np.empty(max_len), np.empty(max_len), np.empty(max_len), np.empty(2 * max_len + 2)


@njit(cache=True)
def _bp_sequential(ga, max_len, order, soft, damping, tol, msg, beliefs):
    """Update the factors one after another in `order`, each reading the beliefs its predecessors
    left (beliefs follow every change). Returns (largest change, unsettled messages)."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    g, d, out, prev, work = _scratch(max_len)
    worst = 0.0
    unsettled = 0
    for t in range(order.shape[0]):
        f = order[t]
        w, u, _, _ = _bp_ray(ga, f, soft, damping, tol, msg, beliefs, prev, g, d, out, work)
        worst = max(worst, w)
        unsettled += u
        start = ray_ptr[f]
        for k in range(ray_ptr[f + 1] - start):
            beliefs[ray_cells[start + k]] += np.float64(msg[start + k]) - prev[k]
    return worst, unsettled


@njit(cache=True, parallel=True)
def _bp_flood_factors(ga, max_len, blocks, active, every_energy, soft, damping, tol, msg, beliefs_in, labels_in,
                      ray_energy, ray_unsettled, block_worst, block_unsettled, undamped):
    """Every active factor's new messages from the same beliefs_in, in ray blocks on all cores (the others'
    are kept); ray_energy[f] receives theta_f under labels_in (the labels [beliefs_in < 0]): for every f
    with every_energy, else for the active ones (an inactive ray's cells kept their labels since its last);
    ray_unsettled[f]: whether an active factor's messages are still settling (SETTLING_TOL). The factors
    with undamped[f] (an empty undamped: none) take their update whole, and the flag is cleared."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    for b in prange(blocks.shape[0] - 1):
        g, d, out, prev, work = _scratch(max_len)
        worst = 0.0
        unsettled = 0
        for f in range(blocks[b], blocks[b + 1]):
            if not (active[f] or every_energy):
                continue
            start = ray_ptr[f]
            n = ray_ptr[f + 1] - start
            first = first_occupied(ray_cells, start, n, labels_in)
            if not active[f]:
                ray_energy[f] = labelled_energy(ga, f, first)
                continue
            whole = undamped.shape[0] > 0 and undamped[f] != 0
            if whole:
                undamped[f] = 0
            w, u, a, settling = _bp_ray(ga, f, soft, 0.0 if whole else damping, tol, msg, beliefs_in, prev, g, d,
                                        out, work)
            worst = max(worst, w)
            unsettled += u
            ray_unsettled[f] = settling > 0
            ray_energy[f] = g[first] if first < n else a
        block_worst[b] = worst
        block_unsettled[b] = unsettled


@njit(cache=True, parallel=True)
def _refresh_energies(ga, blocks, active, labels, ray_energy):
    """ray_energy[f] = theta_f(labels) for the active rays (the others' cells kept their labels)."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    for b in prange(blocks.shape[0] - 1):
        for f in range(blocks[b], blocks[b + 1]):
            if active[f]:
                start = ray_ptr[f]
                ray_energy[f] = labelled_energy(ga, f, first_occupied(ray_cells, start, ray_ptr[f + 1] - start,
                                                                      labels))


class Flood:
    """Flooding sweeps: all factors from the same beliefs, then each cell sums its messages.
    No buffer is edge-sized; the per-block ones are sized per sweep (blocks follow the active rays).

    incremental: few factors are active, so a sweep's beliefs are its input's with the active factors'
    old messages taken out and their new ones added (at the cost of their edges), not every cell's
    messages summed anew; None: so in each sweep whose active factors hold less than SPARSE_ACTIVE of
    the edges (a residual schedule's active set shrinks as it settles).

    residual: each max-product sweep after the first updates only the factors still settling (SETTLING_TOL)
    and those through a cell whose label changed since the last sweep read them (the module's "residual");
    the others keep their messages and energies. A sweep of some factors cannot tell that every message
    settled: it counts the messages it left out as unsettled, and after one that found its own settled,
    the next updates all."""

    def __init__(self, graph, args, max_len: int, soft: bool, damping: float, tol: float, active: np.ndarray,
                 incremental: bool | None = False, undamped: np.ndarray | None = None, residual: bool = False):
        self.args, self.max_len, self.soft, self.damping, self.tol = args, max_len, soft, damping, tol
        self.active = active
        self.incremental = incremental
        self.graph, self.residual = graph, residual
        self.swept_edges = 0  # the edges of the factors the last sweep updated
        self.last_labels = None  # residual: the labels the last sweep read
        self.check_all = False  # residual: the next sweep updates every factor
        self.ray_ptr = graph.ray_ptr
        self.ray_cells = graph.ray_cells
        self.ray_energy = np.zeros(graph.n_rays)
        self.ray_unsettled = np.zeros(graph.n_rays, dtype=np.uint8)  # as of each factor's last update
        self.blocks = ray_blocks(graph.ray_ptr)
        self.undamped = np.zeros(0, dtype=np.uint8) if undamped is None else undamped  # cleared as they update

    def sweep(self, msg: np.ndarray, beliefs_in: np.ndarray, labels_in: np.ndarray,
              beliefs_out: np.ndarray, every_energy: bool = True) -> tuple[float, int, float]:
        """(largest change, unsettled messages, energy of labels_in, the labels [beliefs_in < 0]).
        every_energy False: the inactive rays' energies are the last sweep's (valid when no cell of theirs
        changed label since, as the spreading of active rays through flipped cells ensures)."""
        if self.residual:
            every_energy = self._choose_active(labels_in) and every_energy
        self.swept_edges = _active_edges(self.ray_ptr, self.active)
        incremental = self.incremental
        if incremental is None:
            incremental = self.swept_edges < SPARSE_ACTIVE * self.ray_cells.shape[0]
        if incremental:
            beliefs_out[:] = beliefs_in
            add_ray_sums(self.ray_ptr, self.ray_cells, msg, self.active, -1.0, beliefs_out)
        blocks = self.blocks if every_energy else self._active_blocks()
        block_worst = np.zeros(blocks.shape[0] - 1)
        block_unsettled = np.zeros(blocks.shape[0] - 1, dtype=np.int64)
        _bp_flood_factors(self.args, self.max_len, blocks, self.active, every_energy, self.soft, self.damping,
                          self.tol, msg, beliefs_in, labels_in, self.ray_energy, self.ray_unsettled,
                          block_worst, block_unsettled, self.undamped)
        if incremental:
            add_ray_sums(self.ray_ptr, self.ray_cells, msg, self.active, 1.0, beliefs_out)
        else:
            cell_sums(self.ray_cells, msg, beliefs_out)
        unsettled = int(block_unsettled.sum())
        if self.residual:
            left_out = self.ray_cells.shape[0] - self.swept_edges
            self.check_all = unsettled == 0 and left_out > 0
            unsettled += left_out  # the messages left out are not known to settle
        return float(block_worst.max()), unsettled, float(ordered_sum(self.ray_energy))

    def _choose_active(self, labels_in: np.ndarray) -> bool:
        """A residual sweep's active factors; True when every factor's energy must be walked (the first)."""
        first = self.last_labels is None
        if first:
            self.last_labels = labels_in.copy()
        else:
            if self.soft or self.check_all:
                self.active[:] = 1
            else:
                self.active[:] = self.ray_unsettled
                self.graph.rays_through(np.flatnonzero(labels_in != self.last_labels), self.active,
                                        build_transpose=False)
                if not self.active.any():  # all settled, as far as a sweep of some can tell: check every one
                    self.active[:] = 1
            np.copyto(self.last_labels, labels_in)
        return first

    def energy(self, labels: np.ndarray) -> float:
        """theta(labels) from the last sweep's ray energies, the active factors' computed anew: valid when
        only cells on active factors changed label since that sweep read its labels (the spreading)."""
        _refresh_energies(self.args, self._active_blocks(), self.active, labels, self.ray_energy)
        return float(ordered_sum(self.ray_energy))

    def _active_blocks(self) -> np.ndarray:
        """Blocks of equal active edges, for the passes that skip the other rays."""
        return ray_blocks(self.ray_ptr, rays=self.active)


@njit(cache=True)
def _active_edges(ray_ptr, active):
    """The number of edges of the rays with active[f]."""
    total = 0
    for f in range(ray_ptr.shape[0] - 1):
        if active[f]:
            total += ray_ptr[f + 1] - ray_ptr[f]
    return total


# A cold BP-max solve spends its first half-dozen sweeps forming the map: every message starts at zero, and damping
# halves each one's distance to its update a sweep. A map of every k-th scan forms the same walls at a fraction of
# the edges, and its beliefs, spread over the rays through each cell, are a guess at every message that the first
# sweep takes whole (`undamped_rays`). On the bench's 1.7 M-ray log, every 10th scan held out (PCSM): 8 sweeps
# against 17 cold, to an energy 0.21 % lower, at 0.40 of the CPU, the sample's included; held-out beams within
# one cell 0.9330 against 0.9324 (scripts/studies/bp_convergence/sample_start.py).
START_RAYS = 250_000  # the sample's rays (as many as the calibration's, mapping.calibrate.CALIBRATION_RAYS)
START_SWEEPS = 10  # the sample's sweeps (as many as the calibration's maps)


@dataclass(frozen=True)
class BPOptions(Options):
    solver = "bp"
    default_iters = 50
    # Flooding BP's energy wanders by ~0.1 % from sweep to sweep once its map has settled, and its
    # best energy creeps down by ~0.02 % a sweep long after: the shared 1e-5 over 10 sweeps waits
    # for that creep. Measured (bp-max, 0.05 m): simulated hospital, 1.7 M rays, beam model, every
    # 10th scan held out: held-out beams within one cell 0.8912 at sweep 5, 0.8917 from sweep 12
    # to 45 (this rule stops at 14; 1e-5 over 10 at 36); simulated cave, PCSM: F1 flat from sweep
    # 9 (stops at 14; 1e-5 over 10 at 19).
    default_converge = (1e-3, 5)

    semiring: str = option("sum", "sum-product (marginals) or max-product (MAP)", choices=("sum", "max"))
    schedule: str = option("residual", "flood: every factor reads the previous sweep's beliefs; residual: flooding "
                           "whose max-product sweeps update only the factors still moving (messages moving by "
                           f"over {SETTLING_TOL:g} of their size, or through a cell whose label flipped); random: "
                           "factors in a fresh random order, beliefs updated as they go",
                           choices=("residual", "flood", "random"))
    damping: float = option(0.5, "new message = (1 - damping) update + damping old", low=0.0, high=1.0,
                            high_open=True)
    tol: float = option(1e-4, "converged when no message moves by more than tol * max(1, |message|) in a sweep",
                        low=0.0, high=1e6, flag="message-tol")
    energy_every: int = option(1, "trace the energy of every k-th sweep's labels (and of the last one)", low=1,
                               high=10**9)
    seed: int = option(0, "seed of the random schedule's orders", low=0, high=2**32 - 1)
    warm_sweeps: int = option(0, "sum-product only: max-product sweeps first (0: none), whose messages it then "
                              "refines; not with init_state", low=0, high=10**6)
    start: str = option("sample", f"sample: a map of every k-th scan (about {START_RAYS:,} rays, {START_SWEEPS} "
                        "sweeps) is every message's first guess, on graphs of more rays than that; cold: zero messages "
                        "(so too across --workers, and for a warm start)", choices=("sample", "cold"))


# below this share of active factors (an online update's), energies are computed rather than stored; below this
# share of the edges on active factors (a residual sweep's), the beliefs follow those factors' edges alone
SPARSE_ACTIVE = 0.5


@dataclass(kw_only=True, slots=True)
class BPState(SolverState):
    """BP's warm start (`Result.state`, `init_state`): its messages, and what spares a warm solve a pass over
    every edge. The first six are a solve's output (and the next one's input); active_rays and undamped_rays
    are inputs only (flooding only; an online update's, `OnlineMapper`).

    messages        (E,) float32 factor-to-cell messages m(1) - m(0) of the graph `signature` names, or
                    of a prefix of this one (the same first rays, more appended): new edges start at 0
    beliefs         (N,) float64 their cell sums: read with in_place only, where the caller vouches that
                    they are (`OnlineMapper` keeps them so through its splices), which saves that pass
    labels          (N,) uint8 the solve's labels
    ray_energy      (F,) every ray's energy under energy_labels (this model), and
    energy_labels   (N,) uint8 those labels: with active rays, they spare the first sweep a walk of every ray
    unsettled_rays  (F,) bool the factors whose messages still moved at their last update by more than
                    SETTLING_TOL of their size: what a next incremental solve should update again
    active_rays     (F,) bool the factors a solve updates: after each sweep also those through every cell
                    whose label it flipped; the others keep their messages as given
    undamped_rays   (F,) bool factors whose messages are a guess among settled ones (rays just re-traced):
                    their first update is taken whole, not damped
    sample          what `messages` are a sample start of, made from a map of some of the scans found elsewhere
                    (`start_from_map`): the solve is then the cold one that starts from them (no signature)
    """

    messages: np.ndarray = field(metadata=carried("edge"))
    beliefs: np.ndarray | None = field(default=None, metadata=carried("cell", sum_of="messages"))
    labels: np.ndarray | None = field(default=None, metadata=carried("cell"))
    # a re-traced ray's energy is unknown, and its messages unsettled
    ray_energy: np.ndarray | None = field(default=None, metadata=carried("ray", fresh=np.nan))
    energy_labels: np.ndarray | None = field(default=None, metadata=carried("cell"))
    unsettled_rays: np.ndarray | None = field(default=None, metadata=carried("ray", fresh=True))
    active_rays: np.ndarray | None = None
    undamped_rays: np.ndarray | None = None
    sample: dict | None = None


def _ray_flags(graph, flags, name: str) -> np.ndarray | None:
    """(F,) uint8 copy of a per-ray bool of init_state (the sweeps change the copy), None without one."""
    if flags is None:
        return None
    flags = np.array(flags, dtype=np.bool_).reshape(-1)
    if flags.shape[0] != graph.n_rays:
        raise UserError(f"init_state's {name} marks {flags.shape[0]} rays; the graph has {graph.n_rays}")
    return flags.view(np.uint8)


def solve(graph, model, options: BPOptions | None = None, stop: Stop | None = None, *,
          callback: Callback = None, init_state: BPState | None = None) -> Result:
    """Run BP until no message moves by more than tol * max(1, |message|) in a sweep, or `stop` holds.

    BP has no bound: a `stop` with a gap tolerance is an error.
    init_state: `Result.state` of an earlier BP run on this graph or on a prefix of it (see `BPState`);
    its messages are reused, new edges start at 0. With active_rays (flooding only), only those factors are
    updated, and after each sweep the factors through every cell whose label the sweep flipped: an
    incremental solve after some rays were added or moved (`OnlineMapper`'s warm updates), whose work
    follows what changed. Under the residual schedule, its max-product sweeps also leave out the factors that
    settled (SETTLING_TOL) until a cell of theirs flips, as its cold sweeps do (a loop closure of the simulated
    cave that re-traced 39 % of 3,720 scans: the third sweep 1.96 M edges against 17.4 M, the same energy, the
    update's solve 23 % less CPU). Every factor's energy still counts. With in_place the messages are updated where
    they are, and the given beliefs taken for their cell sums; few active factors then update the beliefs
    by their own edges alone. The state's unsettled_rays carries init_state's flags for the factors this
    solve left alone. Undamped rays: damping blends an update with what the old message knew, and a
    guessed message knows little; see `OnlineMapper` for what it buys after a loop closure. A cold solve
    keeps its first sweep damped: there no message knows anything, and undamped it ended 0.03 % higher
    (simulated cave, 300 s).
    Labels: sum-product returns the labels of its final marginals; max-product, an any-time
    MAP method, the lowest-energy labels of any traced sweep.

    warm_sweeps (sum-product): from uniform messages, every cell before a ray's return is
    unknown, so the sum over labellings makes a first hit somewhere among those k cells ~2^k
    times likelier than one at the return, and the return cell's message rounds to 0. Flooding
    then needs more sweeps than a long ray has cells to carry the free space out to the walls
    (built-in cave, 0.05 m, beam model: 3,034 wall edges still at exactly 0 after 40 sweeps,
    F1 0.832 against the ISM's 0.929). Max-product has no such entropy term; after a few of
    its sweeps, sum-product starts from messages that already see the walls (F1 0.95).
    """
    options = BPOptions() if options is None else options
    expect_state(init_state, BPState, "BP")
    run = _Run(graph, model, options, Tracer(stop, options, callback=callback), init_state)
    run.sweep_until_done()
    return run.result()


class _Run:
    """One BP solve: its messages, beliefs and labels, swept until the messages settle or the stop rule holds."""

    def __init__(self, graph, model, options: BPOptions, tracer: Tracer, init_state: BPState | None):
        self.graph, self.options, self.tracer = graph, options, tracer
        self.soft = options.semiring == "sum"
        given = None if init_state is None else _ray_flags(graph, init_state.active_rays, "active_rays")
        # a few active factors read their energies computed: the stored tables would cost a pass over every edge
        # (the 20-minute cave online, 49 M edges: most of an update's solve) for the few rays that sweep
        sparse = given is not None and given.size > 0 and given.mean(dtype=np.float64) < SPARSE_ACTIVE
        self.args = graph_args(graph, model, tables=False if sparse and not has_tables(graph, model) else None)
        self.max_len = int(max_ray_length(graph.ray_ptr))
        self.rng = np.random.default_rng(options.seed)
        self.order = np.arange(graph.n_rays, dtype=np.int32)
        self.start = None  # the sample start's messages and what it was of, when it ran
        if init_state is not None and init_state.sample is not None:  # one made elsewhere (start_from_map)
            self.start, init_state = _given_sample(graph, options, init_state), None
        self.warm_started = init_state is not None
        if init_state is None and self.start is None and options.start == "sample" and not self.soft:
            self.start = sample_start(graph, model, options, tracer.max_seconds)
        self.msg, self.beliefs = _start_messages(graph, init_state, None if self.start is None else self.start[0])
        self.spare = np.empty_like(self.beliefs)
        self.flood = None
        if options.schedule in ("flood", "residual"):
            active = given if given is not None else np.ones(graph.n_rays, dtype=np.uint8)
            undamped = None if init_state is None else _ray_flags(graph, init_state.undamped_rays, "undamped_rays")
            if self.start is not None:  # the sample's guesses are taken whole at their first update
                undamped = np.ones(graph.n_rays, dtype=np.uint8)
            # a solve given its active factors (an online update's) spreads from them, as flooding does
            residual = options.schedule == "residual" and given is None
            # given its active factors under the residual schedule, max-product sweeps also leave out those that
            # settled (SETTLING_TOL), as the residual schedule does, until a cell of theirs flips
            self.drops = options.schedule == "residual" and given is not None
            self.flood = Flood(graph, self.args, self.max_len, self.soft, options.damping, options.tol, active,
                                incremental=None if residual or self.drops else sparse, undamped=undamped,
                                residual=residual)
        self.spreads = self.flood is not None and given is not None
        # the given active factors: their edges may be those the graph's transposes leave out (RayGraph.rays_through)
        self.given = given.astype(np.bool_) if self.spreads and self.drops else None
        self.dropped = None
        # with the energies of an earlier solve, the first sweep need not walk every ray: the rays through a cell
        # whose label changed since those energies were summed take part, the others' energies stand
        self.known = self._start_spreading(init_state, given) if self.spreads else None
        self.warm = options.warm_sweeps if self.soft and init_state is None else 0  # sweeps of max-product first
        self.labels = np.zeros(graph.n_cells, dtype=np.uint8)
        self.labels_in = self.labels.copy()  # a flooding sweep's labels [beliefs < 0] as it reads them
        self.best_labels = self.labels.copy()
        self.best_energy = math.inf  # max-product keeps the lowest-energy labels it traced
        self.energy = math.nan  # of the last traced labels
        self.changes: list[float] = []
        self.unsettled_counts: list[int] = []
        self.swept_edges: list[int] = []
        self.go_on = True
        self.converged = False
        self.iteration = 0

    def _start_spreading(self, init_state: BPState, given: np.ndarray):
        """init_state's energies and unsettled flags into the flood, and the rays whose energies they do not
        give into its active ones; returns the energies and their labels (None when it has none)."""
        graph, flood = self.graph, self.flood
        known = _given_ray_energies(graph, init_state, given)
        if init_state.unsettled_rays is not None:  # a factor not updated here keeps its flag
            flags = np.asarray(init_state.unsettled_rays, dtype=np.bool_).reshape(-1)
            if flags.shape == (graph.n_rays,):
                flood.ray_unsettled[:] = flags
        if known is not None:
            flood.ray_energy[:] = known[0]
            graph.rays_through(np.flatnonzero((self.beliefs < 0.0) != known[1].view(np.bool_)), flood.active)
        return known

    def _trace(self, iteration: int, e: float, source: np.ndarray) -> None:
        """A trace row for the labels [source < 0], of energy e, kept when the lowest yet."""
        if e < self.best_energy:
            self.best_energy = e
            np.less(source, 0.0, out=self.best_labels.view(np.bool_))
        self.go_on = self.tracer.record(iteration, e) and self.go_on

    def sweep_until_done(self) -> None:
        options, tracer = self.options, self.tracer
        while True:
            self.iteration += 1
            iteration = self.iteration
            sweep_soft = self.soft and iteration > self.warm
            change, unsettled = self._sweep(iteration, sweep_soft)
            self.changes.append(change)
            self.unsettled_counts.append(unsettled)
            self.swept_edges.append(self.graph.n_edges if self.flood is None else self.flood.swept_edges)
            converged = unsettled == 0 and sweep_soft == self.soft
            if unsettled == 0 and not converged:
                self.warm = iteration  # max-product settled: on to sum-product
            if converged:
                tracer.stopped_by = tracer.stopped_by or "messages settled"
            last = converged or not self.go_on or tracer.out_of_budget(iteration)
            if last or (options.schedule == "random" and iteration % options.energy_every == 0):
                np.less(self.beliefs, 0.0, out=self.labels.view(np.bool_))
                self.energy = (self.flood.energy(self.labels) if self.spreads
                               else labels_energy(self.args, self.labels))
                self._trace(iteration, self.energy, self.beliefs)
            if last:
                self.converged = converged
                return

    def _sweep(self, iteration: int, sweep_soft: bool) -> tuple[float, int]:
        """One sweep over the (active) factors; returns (largest change, unsettled messages)."""
        o = self.options
        if o.schedule == "random":
            self.rng.shuffle(self.order)
            return _bp_sequential(self.args, self.max_len, self.order, sweep_soft, o.damping, o.tol, self.msg,
                                  self.beliefs)
        flood, labels_in = self.flood, self.labels_in
        np.less(self.beliefs, 0.0, out=labels_in.view(np.bool_))
        flood.soft = sweep_soft
        # with spreading, every ray through a cell whose label changed is active: only the first sweep
        # needs every ray's energy
        every_energy = not self.spreads or (iteration == 1 and self.known is None)
        change, unsettled, e_before = flood.sweep(self.msg, self.beliefs, labels_in, self.spare,
                                                  every_energy=every_energy)
        self.beliefs, self.spare = self.spare, self.beliefs
        if self.spreads:  # the factors through a cell this sweep flipped take part from the next sweep on
            flipped = np.flatnonzero((self.beliefs < 0.0) != labels_in.view(np.bool_))
            if self.given is not None and not sweep_soft:
                self._drop_settled(flipped)
                unsettled += int(_active_edges(self.graph.ray_ptr, self.dropped.view(np.uint8)))  # not known to settle
            else:
                self.graph.rays_through(flipped, flood.active)
        if iteration > 1 and (iteration - 1) % o.energy_every == 0:
            self._trace(iteration - 1, e_before, self.spare)  # spare now holds the beliefs the sweep read
        return change, unsettled

    def _drop_settled(self, flipped: np.ndarray) -> None:
        """The next sweep's active factors: this sweep's that still settle, and those through a flipped cell. The
        given factors left out stay marked while the transposes are searched (so that their sort of the edges
        they leave out, the given factors', holds: unmarked, the whole sort was made again at every sweep) and
        are found by a pass over their edges instead."""
        flood, graph = self.flood, self.graph
        active = flood.active.view(np.bool_)
        dropped = active & ~flood.ray_unsettled.view(np.bool_)
        active &= ~dropped
        hidden = self.given & ~active  # left out now or before
        active |= hidden
        graph.rays_through(flipped, flood.active)
        active &= ~hidden
        if flipped.size and hidden.any():
            seen = (~hidden).view(np.uint8)
            graph.rays_through(flipped, seen, build_transpose=False)
            active |= seen.view(np.bool_) & hidden
        self.dropped = dropped if self.dropped is None else (self.dropped | dropped)
        self.dropped &= ~active

    def _start_info(self):
        """What the first sweep's messages were: the sample's (what it was), init_state's ("warm") or zero ("cold")."""
        if self.start is not None:
            return {"from": "sample", **self.start[1]}
        return "warm" if self.warm_started else "cold"

    def result(self) -> Result:
        o, flood = self.options, self.flood
        if self.soft:
            marginals = belief_marginals(self.beliefs)
            final_labels = (marginals > 0.5).astype(np.uint8)  # b = -1e-9 rounds to 0.5: the marginal decides
            final_energy = (float(self.energy) if np.array_equal(final_labels, self.labels)
                            else labels_energy(self.args, final_labels))
        else:
            final_labels, final_energy = self.best_labels, float(self.best_energy)
            # max-marginal probabilities: the final beliefs (min-energy of occupied less free, per cell) read
            # as log-odds, the max-product counterpart of BP-sum's marginals (what --values probability and
            # evaluate --auc read; ranked like the beliefs)
            marginals = belief_marginals(self.beliefs)
        state = BPState(messages=self.msg, beliefs=self.beliefs, labels=final_labels.copy(),
                        signature=edge_signature(self.graph))
        if flood is not None:  # the ray energies and the labels they are of
            state.ray_energy = flood.ray_energy
            state.energy_labels = self.labels if self.spreads else self.labels_in
            state.unsettled_rays = flood.ray_unsettled.view(np.bool_)
        return Result(method=f"bp-{o.semiring}", labels=final_labels, energy=final_energy, marginals=marginals,
                      trace=self.tracer.array(),
                      info={"semiring": o.semiring, "schedule": o.schedule, "damping": o.damping,
                            "probabilities": "marginals" if self.soft else "max-marginals of the final beliefs",
                            "iterations": self.iteration, "converged": self.converged,
                            "stopped_by": self.tracer.stopped_by or "max_iters",
                            "max_change": np.array(self.changes), "unsettled": np.array(self.unsettled_counts),
                            "swept_edges": np.array(self.swept_edges),
                            "start": self._start_info()},
                      state=state)


def compile_residual_sweeps(graph) -> None:
    """Compile (or load) what the residual schedule's sweeps of some factors run besides a cold solve's first
    sweeps, on a tiny graph with no transpose: the rays through flipped cells found by a pass over the edges, the
    beliefs kept by the active rays' edges (`solvers.warmup`; a small solve need not flip a label)."""
    marks = np.zeros(graph.n_rays, dtype=np.uint8)
    graph.rays_through(np.zeros(1, dtype=np.int64), marks, build_transpose=False)
    add_ray_sums(graph.ray_ptr, graph.ray_cells, np.zeros(graph.n_edges, dtype=np.float32), marks, 1.0,
                 np.zeros(graph.n_cells))
    _active_edges(graph.ray_ptr, marks)


def compile_sample_start(graph) -> None:
    """Compile (or load) what a sample start runs besides a cold solve (`solvers.warmup`; a tiny graph has no
    sample): the spread of the sample's beliefs over the whole graph's edges."""
    edge_values(graph.ray_cells, np.zeros(graph.n_cells, dtype=np.float32))


def belief_marginals(beliefs: np.ndarray) -> np.ndarray:
    """(N,) float32 P(x_i = 1) = 1 / (1 + e^{b_i}) of beliefs b (eq. 19): BP-sum's marginals, BP-max's max-marginals."""
    return (1.0 / (1.0 + np.exp(np.clip(beliefs, -80.0, 80.0)))).astype(np.float32)


def _sample_step(graph) -> int:
    """k of a sample start's every k-th scan (`START_RAYS` rays); below 2 the sample would be the whole graph."""
    return -(-graph.n_rays // START_RAYS) if graph.n_scans >= 2 else 0


def sample_beliefs(sample, beliefs: np.ndarray) -> np.ndarray:
    """(N,) float32: each cell's belief in a max-product map of a sample of the scans, spread evenly over the
    sample's rays through it (0 where the sample saw nothing): every ray's first message through that cell."""
    return (beliefs / np.maximum(sample.degree(), 1)).astype(np.float32)


def sample_start(graph, model, options: BPOptions, max_seconds: float = math.inf) -> tuple[np.ndarray, dict] | None:
    """A max-product solve's first messages from the map of a sample of its scans (`START_RAYS`): every k-th
    scan's rays solved alone for START_SWEEPS sweeps, and each cell's belief there spread evenly over the
    sample's rays through it, as the message of every ray of the whole graph through that cell (0 where the
    sample saw nothing), within max_seconds. None when the sample would be the whole graph. Returns (messages,
    what the sample was)."""
    k = _sample_step(graph)
    if k < 2:
        return None
    sample = graph.of_scans(np.arange(0, graph.n_scans, k))
    result = solve(sample, model, dataclasses.replace(options, start="cold"),
                   Stop(max_iters=START_SWEEPS, max_seconds=max_seconds))
    per_ray = sample_beliefs(sample, result.state.beliefs)
    what = {"every_kth_scan": int(k), "rays": int(sample.n_rays), "sweeps": int(result.info["iterations"]),
            "energy": float(result.energy)}
    del sample, result  # before the whole graph's messages are made: no higher peak than a cold solve's
    return edge_values(graph.ray_cells, per_ray), what


def start_from_map(graph, options: BPOptions, per_ray: np.ndarray, what: dict) -> BPState | None:
    """init_state of a solve that starts as a sample start would, from a map of a sample of its scans made
    elsewhere (`sample_beliefs` of it: mapping.selection's, whose winning candidate mapped the calibration
    sample with this solver and START_SWEEPS sweeps), instead of solving a sample of its own. None where the
    solve would not start from a sample (sum-product, start cold, a graph no larger than the sample) or the
    map is of another grid; `what` (the map's rays, sweeps, energy, maker) goes to the solve's record."""
    if (options.semiring != "max" or options.start != "sample" or _sample_step(graph) < 2
            or per_ray.shape != (graph.n_cells,)):
        return None
    return BPState(messages=edge_values(graph.ray_cells, np.asarray(per_ray, dtype=np.float32)), sample=dict(what))


def _given_sample(graph, options: BPOptions, init_state: BPState) -> tuple[np.ndarray, dict]:
    """(messages, what) of a sample start made elsewhere (`start_from_map`)."""
    msg = init_state.messages
    if options.semiring != "max" or msg.shape != (graph.n_edges,) or msg.dtype != np.float32:
        raise UserError(f"init_state's sample start must be ({graph.n_edges},) float32 messages of a max-product "
                        f"solve, got {msg.shape} {msg.dtype}")
    return msg, init_state.sample


def _start_messages(graph, init_state: BPState | None,
                    start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The first sweep's messages (init_state's, zero on new edges; `start`'s, a sample start's; all zero cold)
    and their cell sums."""
    if start is not None:
        msg = start
    elif init_state is None:
        msg = np.zeros(graph.n_edges, dtype=np.float32)
    else:
        msg = warm_edge_values(graph, init_state.messages, init_state.signature, name="messages",
                               in_place=init_state.in_place)
    beliefs = _given_beliefs(graph, init_state)
    if beliefs is None:
        beliefs = np.zeros(graph.n_cells, dtype=np.float64)
        cell_sums(graph.ray_cells, msg, beliefs)
    return msg, beliefs


def _given_ray_energies(graph, init_state: BPState, active: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """init_state's ray_energy and the energy_labels they are the energies of (an earlier solve's, under this
    model), when both fit the graph and every inactive ray's is known (new rays are active)."""
    energy, labels = init_state.ray_energy, init_state.energy_labels
    if energy is None or labels is None:
        return None
    energy = np.asarray(energy, dtype=np.float64).reshape(-1)
    labels = np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1)
    if energy.shape != (graph.n_rays,) or labels.shape != (graph.n_cells,):
        return None
    if not np.isfinite(energy[active == 0]).all():
        return None
    return energy, labels


def _given_beliefs(graph, init_state: BPState | None) -> np.ndarray | None:
    """init_state's beliefs when it hands its arrays over (in_place): the caller vouches that they are the
    cell sums of its messages (`OnlineMapper` keeps them so through its splices), which saves a pass over
    every edge."""
    if init_state is None or not init_state.in_place or init_state.beliefs is None:
        return None
    beliefs = np.asarray(init_state.beliefs)
    if beliefs.shape != (graph.n_cells,) or beliefs.dtype != np.float64:
        raise UserError(f"init_state's beliefs must be ({graph.n_cells},) float64, got {beliefs.shape} "
                        f"{beliefs.dtype}")
    return beliefs
