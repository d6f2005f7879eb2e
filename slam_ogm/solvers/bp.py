"""Loopy belief propagation on the ray factor graph, sum-product or max-product (paper Sec. V-A, VI-C).

Messages live on edges, one float32 each: the energy difference m(1) - m(0) of the
factor-to-cell message (a log-ratio; binary cells need nothing more). A cell's belief
is the sum of its incoming factor messages, and the cell-to-factor message is that
belief minus the factor's own message (eq. 18), so only factor-to-cell messages are
stored. Each factor update is the O(n) first-hit scan of `factors.ray_sum_messages`
(eq. 17, 32-33) or `factors.ray_min_marginals` (eq. 20).

Schedules, one sweep over all factors per iteration:
  flood   every factor reads the beliefs of the previous sweep (Jacobi); the new beliefs are
          summed while the messages are written, so a sweep is one pass over the edges.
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

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from ..core.errors import UserError
from ..graph.parallel import add_ray_sums, cell_sums, ordered_sum, ray_blocks
from ..model.factors import edge_signature, first_occupied, labelled_energy, labels_energy, max_ray_length, ray_energies, warm_edge_values
from ..model.tables import graph_args, has_tables
from ..model.messages import ray_min_marginals, ray_sum_messages
from .base import Callback, Options, Result, Stop, Tracer, option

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


class _Flood:
    """Flooding sweeps: all factors from the same beliefs, then each cell sums its messages.
    No buffer is edge-sized; the per-block ones are sized per sweep (blocks follow the active rays).

    incremental: few factors are active, so a sweep's beliefs are its input's with the active factors'
    old messages taken out and their new ones added (at the cost of their edges), not every cell's
    messages summed anew."""

    def __init__(self, graph, args, max_len: int, soft: bool, damping: float, tol: float, active: np.ndarray,
                 incremental: bool = False, undamped: np.ndarray | None = None):
        self.args, self.max_len, self.soft, self.damping, self.tol = args, max_len, soft, damping, tol
        self.active = active
        self.incremental = incremental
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
        if self.incremental:
            beliefs_out[:] = beliefs_in
            add_ray_sums(self.ray_ptr, self.ray_cells, msg, self.active, -1.0, beliefs_out)
        blocks = self.blocks if every_energy else self._active_blocks()
        block_worst = np.zeros(blocks.shape[0] - 1)
        block_unsettled = np.zeros(blocks.shape[0] - 1, dtype=np.int64)
        _bp_flood_factors(self.args, self.max_len, blocks, self.active, every_energy, self.soft, self.damping,
                          self.tol, msg, beliefs_in, labels_in, self.ray_energy, self.ray_unsettled,
                          block_worst, block_unsettled, self.undamped)
        if self.incremental:
            add_ray_sums(self.ray_ptr, self.ray_cells, msg, self.active, 1.0, beliefs_out)
        else:
            cell_sums(self.ray_cells, msg, beliefs_out)
        return (float(block_worst.max()), int(block_unsettled.sum()),
                float(ordered_sum(self.ray_energy)))

    def energy(self, labels: np.ndarray) -> float:
        """theta(labels) from the last sweep's ray energies, the active factors' computed anew: valid when
        only cells on active factors changed label since that sweep read its labels (the spreading)."""
        _refresh_energies(self.args, self._active_blocks(), self.active, labels, self.ray_energy)
        return float(ordered_sum(self.ray_energy))

    def _active_blocks(self) -> np.ndarray:
        """Blocks of equal active edges, for the passes that skip the other rays."""
        return ray_blocks(self.ray_ptr, rays=self.active)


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
    schedule: str = option("flood", "flood: every factor reads the previous sweep's beliefs; random: factors in a "
                           "fresh random order, beliefs updated as they go", choices=("flood", "random"))
    damping: float = option(0.5, "new message = (1 - damping) update + damping old", low=0.0, high=1.0,
                            high_open=True)
    tol: float = option(1e-4, "converged when no message moves by more than tol * max(1, |message|) in a sweep",
                        low=0.0, high=1e6, flag="message-tol")
    energy_every: int = option(1, "trace the energy of every k-th sweep's labels (and of the last one)", low=1,
                               high=10**9)
    seed: int = option(0, "seed of the random schedule's orders", low=0, high=2**32 - 1)
    warm_sweeps: int = option(0, "sum-product only: max-product sweeps first (0: none), whose messages it then "
                              "refines; not with init_state", low=0, high=10**6)


SPARSE_ACTIVE = 0.5  # below this share of active factors, energies are computed rather than stored


def _ray_flags(graph, init_state: dict | None, key: str) -> np.ndarray | None:
    """(F,) uint8 copy of init_state[key] (a per-ray bool; the sweeps change the copy), None without one."""
    if not init_state or init_state.get(key) is None:
        return None
    flags = np.array(init_state[key], dtype=np.bool_).reshape(-1)
    if flags.shape[0] != graph.n_rays:
        raise UserError(f"init_state '{key}' marks {flags.shape[0]} rays; the graph has {graph.n_rays}")
    return flags.view(np.uint8)


def _active_rays(graph, init_state: dict | None) -> np.ndarray | None:
    """(F,) uint8: the factors a flooding sweep updates, init_state's "active_rays" (None: all)."""
    return _ray_flags(graph, init_state, "active_rays")


def solve(graph, model, options: BPOptions | None = None, stop: Stop | None = None, *,
          callback: Callback = None, init_state: dict | None = None) -> Result:
    """Run BP until no message moves by more than tol * max(1, |message|) in a sweep, or `stop` holds.

    BP has no bound: a `stop` with a gap tolerance is an error.
    init_state: `Result.state` of an earlier BP run on this graph or on a prefix of it
    (the same first rays, more appended); its messages are reused, new edges start at 0. With
    init_state["active_rays"] ((F,) bool; flooding only), only those factors are updated, and after
    each sweep the factors through every cell whose label the sweep flipped; the others keep their
    messages as given: an incremental solve after some rays were added or moved (`OnlineMapper`'s
    warm updates), whose work follows what changed. Every factor's energy still counts.
    With init_state["in_place"] its arrays are handed over: the messages are updated where they
    are, and its "beliefs" ((N,) float64), when given, are taken for their cell sums (no pass over
    every edge); few active factors then update the beliefs by their own edges alone. With active
    rays, an earlier solve's "ray_energy" and "energy_labels" (in its state: every ray's energy under
    those labels, this model) spare the first sweep a walk of every ray. Its state's "unsettled_rays"
    marks the factors whose messages still moved at their last update (carried from
    init_state for those this solve left alone) by more than SETTLING_TOL of their size: what a next
    incremental solve should update again. init_state["undamped_rays"] ((F,) bool; flooding only) marks
    factors whose messages are a guess among settled ones (rays just re-traced: at 0, or carried from
    where they lay by distance along the ray): their first update is taken whole, not damped, since
    damping blends an update with what the old message knew. See `OnlineMapper` for what it buys after a
    loop closure. A cold solve keeps its first sweep damped: there no message knows anything, and
    undamped it ended 0.03 % higher (simulated cave, 300 s).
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
    semiring, schedule, damping, tol = options.semiring, options.schedule, options.damping, options.tol
    energy_every = options.energy_every
    tracer = Tracer(stop, options, callback=callback)
    soft = semiring == "sum"
    given = _active_rays(graph, init_state)
    active = given if given is not None else np.ones(graph.n_rays, dtype=np.uint8)
    # a few active factors read their energies computed: the stored tables would cost a pass over every edge
    # (the 20-minute cave online, 49 M edges: most of an update's solve) for the few rays that sweep
    sparse = given is not None and given.size > 0 and given.mean(dtype=np.float64) < SPARSE_ACTIVE
    args = graph_args(graph, model, tables=False if sparse and not has_tables(graph, model) else None)
    max_len = int(max_ray_length(graph.ray_ptr))
    rng = np.random.default_rng(options.seed)
    order = np.arange(graph.n_rays, dtype=np.int32)
    msg = (warm_edge_values(graph, init_state, "messages") if init_state
           else np.zeros(graph.n_edges, dtype=np.float32))
    beliefs = _given_beliefs(graph, init_state)
    if beliefs is None:
        beliefs = np.zeros(graph.n_cells, dtype=np.float64)
        cell_sums(graph.ray_cells, msg, beliefs)
    spare = np.empty_like(beliefs)
    flood = (_Flood(graph, args, max_len, soft, damping, tol, active, incremental=sparse,
                    undamped=_ray_flags(graph, init_state, "undamped_rays")) if schedule == "flood"
             else None)
    spreads = flood is not None and given is not None
    # with the energies of an earlier solve, the first sweep need not walk every ray: the rays through a cell
    # whose label changed since those energies were summed take part, the others' energies stand
    known = _given_ray_energies(graph, init_state, given) if spreads else None
    if spreads and init_state.get("unsettled_rays") is not None:  # a factor not updated here keeps its flag
        flags = np.asarray(init_state["unsettled_rays"], dtype=np.bool_).reshape(-1)
        if flags.shape == (graph.n_rays,):
            flood.ray_unsettled[:] = flags
    if known is not None:
        flood.ray_energy[:] = known[0]
        graph.rays_through(np.flatnonzero((beliefs < 0.0) != known[1].view(np.bool_)), flood.active)
    warm = options.warm_sweeps if soft and not init_state else 0  # sweeps of max-product first
    labels = np.zeros(graph.n_cells, dtype=np.uint8)
    labels_in = labels.copy()  # a flooding sweep's labels [beliefs < 0] as it reads them
    best_labels = labels.copy()
    best_energy = math.inf  # max-product keeps the lowest-energy labels it traced
    changes: list[float] = []
    unsettled_counts: list[int] = []
    go_on = True

    def trace(iteration: int, e: float, source: np.ndarray) -> None:
        nonlocal best_energy, go_on
        if e < best_energy:
            best_energy = e
            np.less(source, 0.0, out=best_labels.view(np.bool_))
        go_on = tracer.record(iteration, e) and go_on

    iteration = 0
    while True:
        iteration += 1
        sweep_soft = soft and iteration > warm
        if schedule == "random":
            rng.shuffle(order)
            change, unsettled = _bp_sequential(args, max_len, order, sweep_soft, damping, tol, msg, beliefs)
        else:
            np.less(beliefs, 0.0, out=labels_in.view(np.bool_))
            flood.soft = sweep_soft
            # with spreading, every ray through a cell whose label changed is active: only the first sweep
            # needs every ray's energy
            change, unsettled, e_before = flood.sweep(msg, beliefs, labels_in, spare,
                                                      every_energy=not spreads or (iteration == 1 and known is None))
            beliefs, spare = spare, beliefs
            if spreads:  # the factors through a cell this sweep flipped take part from the next sweep on
                flipped = np.flatnonzero((beliefs < 0.0) != labels_in.view(np.bool_))
                graph.rays_through(flipped, flood.active)
            if iteration > 1 and (iteration - 1) % energy_every == 0:
                trace(iteration - 1, e_before, spare)  # spare now holds the beliefs the sweep read
        changes.append(change)
        unsettled_counts.append(unsettled)
        converged = unsettled == 0 and sweep_soft == soft
        if unsettled == 0 and not converged:
            warm = iteration  # max-product settled: on to sum-product
        if converged:
            tracer.stopped_by = tracer.stopped_by or "messages settled"
        last = converged or not go_on or tracer.out_of_budget(iteration)
        if last or (schedule == "random" and iteration % energy_every == 0):
            np.less(beliefs, 0.0, out=labels.view(np.bool_))
            e = flood.energy(labels) if spreads else labels_energy(args, labels)
            trace(iteration, e, beliefs)
        if last:
            break
    if soft:
        marginals = (1.0 / (1.0 + np.exp(np.clip(beliefs, -80.0, 80.0)))).astype(np.float32)
        final_labels = (marginals > 0.5).astype(np.uint8)  # b = -1e-9 rounds to 0.5: the marginal decides
        final_energy = float(e) if np.array_equal(final_labels, labels) else labels_energy(args, final_labels)
    else:
        final_labels, final_energy = best_labels, float(best_energy)
        marginals = None
    return Result(method=f"bp-{semiring}", labels=final_labels, energy=final_energy, marginals=marginals,
                  trace=tracer.array(),
                  info={"semiring": semiring, "schedule": schedule, "damping": damping, "iterations": iteration,
                        "converged": converged, "stopped_by": tracer.stopped_by or "max_iters",
                        "max_change": np.array(changes),
                        "unsettled": np.array(unsettled_counts)},
                  state={"messages": msg, "beliefs": beliefs, "labels": final_labels.copy(), **edge_signature(graph),
                         **({} if flood is None else  # the ray energies and the labels they are of
                            {"ray_energy": flood.ray_energy, "energy_labels": labels if spreads else labels_in,
                             "unsettled_rays": flood.ray_unsettled.view(np.bool_)})})


def _given_ray_energies(graph, init_state: dict, active: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """init_state's (F,) "ray_energy" and the (N,) "energy_labels" they are the energies of (an earlier solve's,
    under this model), when both fit the graph and every inactive ray's is known (new rays are active)."""
    energy, labels = init_state.get("ray_energy"), init_state.get("energy_labels")
    if energy is None or labels is None:
        return None
    energy = np.asarray(energy, dtype=np.float64).reshape(-1)
    labels = np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1)
    if energy.shape != (graph.n_rays,) or labels.shape != (graph.n_cells,):
        return None
    if not np.isfinite(energy[active == 0]).all():
        return None
    return energy, labels


def _given_beliefs(graph, init_state: dict | None) -> np.ndarray | None:
    """init_state's "beliefs" when it hands its arrays over ("in_place"): the caller vouches that they are the
    cell sums of its messages (`OnlineMapper` keeps them so through its splices), which saves a pass over
    every edge."""
    if not init_state or not init_state.get("in_place") or init_state.get("beliefs") is None:
        return None
    beliefs = np.asarray(init_state["beliefs"])
    if beliefs.shape != (graph.n_cells,) or beliefs.dtype != np.float64:
        raise UserError(f"init_state 'beliefs' must be ({graph.n_cells},) float64, got {beliefs.shape} "
                        f"{beliefs.dtype}")
    return beliefs
