"""Metropolis–Hastings on the forward-model factor graph (paper Sec. IV, Alg. 1).

The chain flips one observed cell at a time and accepts with min(1, exp(-dE)). Cells
with no factor have no evidence (their exact marginal is 1/2); they are never proposed
and stay free in every sample. With the heat map (Sec. IV-A) the last cell of every ray
is proposed `heat_ratio` times as often as any other observed cell. The choice of cell
does not depend on the state, so the proposal stays symmetric and the acceptance
ratio is still exp(-dE).

Cost of a proposal. Every factor depends on its ray only through m, the position of the
first occupied cell (model/sensor.py), so each ray keeps two sufficient statistics: how many
of its cells are occupied and where the first one is. Flipping cell i touches only the
rays through i and, on each, costs O(1):
  - turning i on at position p moves the first hit to min(first, p);
  - turning i off moves it only if p == first; then it becomes n (all free) when i was
    the ray's only occupied cell, and otherwise the next occupied cell, which must be
    found by scanning forward from p. That scan is the only non-O(1) step. It runs only
    on rays where i is the first hit and others are occupied behind it, and stops at the
    next occupied cell; `info` reports how often it ran and how far it went (on the
    simulated cave: ~1 in 100 factor updates, a few cells each, so a small share of the work).
A ray holds a cell at most once (trace_rays guarantees it); the statistics rely on that.

Edge -> ray: precomputed once per solve in O(E), not binary-searched in ray_ptr, and
stored in the transpose's order: slot_ray[k] (int32) is the ray of edge cell_edges[k]
and slot_dist[k] (uint16) its distance. A proposal then reads them sequentially beside
cell_edges; a binary search would cost ~log2(F) scattered reads per factor, and reading
ray_dist[e] in place made GSM ~5x slower late in a run on the cave. Cost: 6 bytes an edge, plus one
32-byte row per ray (RAY_STATE).

Sampling. Iterations are sweeps (one proposal per observed cell; the last one may be
cut short by max_seconds, and is then recorded as a fraction). After burn-in the
state at every single proposal counts towards the marginals, accumulated lazily: a
cell's occupied time is added when it flips, so averaging costs O(1) per accepted move.
Burn-in ends at the first trace row (every `trace_every` sweeps) past `burn_in` of
max_iters or of max_seconds, whichever comes first, because a time-limited run does not
know its length in advance. The lowest-energy sample is also checked at trace rows only
(copying the map at every improving move would cost O(N) per move).

Output. The paper's maps are the cells' expected states, so by default the labels are
marginal > 0.5 (`labels_from="marginals"`; "sample" = the final sample, "best" = the
lowest-energy sample seen at a sweep boundary). `Result.energy` is the energy of the
returned labels; the trace records the energy of the chain's current sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..core.errors import UserError
from ..model.factors import first_hit_energy, theta_first_hit
from ..model.sensor import P_KIND, PCSM
from ..model.tables import energy, graph_args
from .base import Callback, Options, Result, SolverState, Stop, Tracer, carried, expect_state, option

LABEL_SOURCES = ("marginals", "sample", "best")

# Proposals per kernel call: keeps the time limit and the callback responsive within a sweep
# of a large map, at a negligible cost per call.
_PIECE = 1 << 16

# counters[]: what the kernels count, for `info`
C_ACCEPTED, C_FACTOR_VISITS, C_RESCANS, C_RESCAN_CELLS = range(4)

# Everything a factor update reads or writes about its ray, in one 32-byte row: on a real map
# a proposal touches hundreds of rays at random, and each separate per-ray array would cost
# one more cache miss per ray. `theta` is the ray's current energy, so dE needs one
# evaluation of the model per changed ray, not two.
RAY_STATE = np.dtype([("count", np.int32), ("first", np.int32), ("start", np.int32), ("n", np.int32),
                      ("theta", np.float64), ("z", np.float32), ("hit", np.uint8)], align=True)


# ----------------------------------------------------------------------------------------------
# kernels
# ----------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def _theta_at(params, hit, z, ray_dist, ray_chord, dist_scale, start, n, m):
    """factors.theta_first_hit, looking the distance and chord up (GSM and BEAM only) from the ray's edges
    start:start+n."""
    if m < n and params[P_KIND] != PCSM:
        return theta_first_hit(params, hit, z, ray_dist[start + m], ray_chord[start + m], dist_scale, n, m)
    return theta_first_hit(params, hit, z, np.uint16(0), np.uint8(0), dist_scale, n, m)


@njit(cache=True)
def _slot_tables(ray_ptr, ray_dist, cell_edges):
    """(E,) int32 ray and (E,) uint16 distance of every edge, in the order of cell_edges."""
    n_edges = cell_edges.shape[0]
    edge_ray = np.empty(n_edges, dtype=np.int32)
    for f in range(ray_ptr.shape[0] - 1):
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            edge_ray[e] = f
    slot_ray = np.empty(n_edges, dtype=np.int32)
    slot_dist = np.empty(n_edges, dtype=np.uint16)
    for k in range(n_edges):
        e = cell_edges[k]
        slot_ray[k] = edge_ray[e]
        slot_dist[k] = ray_dist[e]
    return slot_ray, slot_dist


@njit(cache=True)
def _init_rays(ga, x, rays):
    """Fill every ray's row: occupied count, first occupied position (n if none), extent, energy."""
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_chord = ga[:8]
    for f in range(ray_ptr.shape[0] - 1):
        r = rays[f]
        start = ray_ptr[f]
        n = ray_ptr[f + 1] - start
        count = 0
        first = n
        for m in range(n):
            if x[ray_cells[start + m]] != 0:
                if count == 0:
                    first = m
                count += 1
        r.count = count
        r.first = first
        r.start = start
        r.n = n
        r.z = ray_range[f]
        r.hit = hit[f]
        r.theta = first_hit_energy(ga, f, first)


@njit(cache=True)
def _total_energy(rays):
    total = 0.0
    for f in range(rays.shape[0]):
        total += rays[f].theta
    return total


@njit(cache=True, inline="always")
def _flip_delta(ga, cg, x, rays, i, new_first, new_theta, counters):
    """dE of flipping cell i; leaves each of its rays' new first-hit position and energy in the buffers."""
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_chord = ga[:8]
    cell_ptr, cell_edges, slot_ray, slot_dist = cg
    turn_on = x[i] == 0
    k0 = cell_ptr[i]
    counters[C_FACTOR_VISITS] += cell_ptr[i + 1] - k0
    de = 0.0
    for k in range(k0, cell_ptr[i + 1]):
        r = rays[slot_ray[k]]
        start = r.start
        p = cell_edges[k] - start
        first = r.first
        nf = first
        if turn_on:
            if p < first:
                nf = p
        elif p == first:
            if r.count == 1:
                nf = r.n
            else:
                q = p + 1
                while x[ray_cells[start + q]] == 0:
                    q += 1
                nf = q
                counters[C_RESCANS] += 1
                counters[C_RESCAN_CELLS] += q - p
        new_first[k - k0] = nf
        if nf != first:
            if turn_on:  # the new first hit is this very edge: its distance is at hand, in cell order
                t = theta_first_hit(params, r.hit, r.z, slot_dist[k], ray_chord[cell_edges[k]], dist_scale, r.n, nf)
            else:
                t = _theta_at(params, r.hit, r.z, ray_dist, ray_chord, dist_scale, start, r.n, nf)
            new_theta[k - k0] = t
            de += t - r.theta
        else:
            new_theta[k - k0] = r.theta
    return de


@njit(cache=True, inline="always")
def _commit_flip(cg, x, rays, i, new_first, new_theta):
    cell_ptr, cell_edges, slot_ray, slot_dist = cg
    step = 1 if x[i] == 0 else -1
    k0 = cell_ptr[i]
    for k in range(k0, cell_ptr[i + 1]):
        r = rays[slot_ray[k]]
        r.count += step
        r.first = new_first[k - k0]
        r.theta = new_theta[k - k0]
    x[i] = 1 - x[i]


@njit(cache=True, inline="always")
def _pick_cell(heat, other, p_heat):
    """A cell with probability proportional to its weight (heat cells weigh heat_ratio, others 1)."""
    if heat.shape[0] > 0 and (other.shape[0] == 0 or np.random.random() < p_heat):
        pool = heat
    else:
        pool = other
    j = int(np.random.random() * pool.shape[0])
    return pool[min(j, pool.shape[0] - 1)]


@njit(cache=True)
def _run_chain(ga, cg, heat, other, p_heat, x, rays, new_first, new_theta, counters, n_proposals, seed, energy, clock,
               sampling, last, acc):
    """n_proposals MH steps; returns (energy, clock). While sampling, acc[i] collects the number of
    states (one per proposal) in which cell i was occupied, closed off when i flips."""
    np.random.seed(seed)
    for _ in range(n_proposals):
        i = _pick_cell(heat, other, p_heat)
        de = _flip_delta(ga, cg, x, rays, i, new_first, new_theta, counters)
        clock += 1
        if de <= 0.0 or np.random.random() < np.exp(-de):
            if sampling:
                acc[i] += x[i] * (clock - last[i])
                last[i] = clock
            _commit_flip(cg, x, rays, i, new_first, new_theta)
            energy += de
            counters[C_ACCEPTED] += 1
    return energy, clock


@njit(cache=True)
def _forced_flip(ga, cg, x, rays, i, new_first, new_theta, counters):
    """Flip cell i unconditionally and return dE (bookkeeping tests)."""
    de = _flip_delta(ga, cg, x, rays, i, new_first, new_theta, counters)
    _commit_flip(cg, x, rays, i, new_first, new_theta)
    return de


@njit(cache=True)
def _draw_cells(heat, other, p_heat, n, seed, counts):
    np.random.seed(seed)
    for _ in range(n):
        counts[_pick_cell(heat, other, p_heat)] += 1


# ----------------------------------------------------------------------------------------------
# the chain
# ----------------------------------------------------------------------------------------------

class Chain:
    """One MH chain: the sample, per-ray sufficient statistics, the proposal tables and the
    marginal accumulators. `energy` is tracked incrementally by every move."""

    def __init__(self, graph, model, x0: np.ndarray, *, heat_map: bool = False, heat_ratio: float = 4.0):
        self.ga = graph_args(graph, model, tables=False)  # MH computes theta per move: it reads no table
        cell_ptr, cell_edges = graph.transpose()
        self.cg = (cell_ptr, cell_edges) + _slot_tables(graph.ray_ptr, graph.ray_dist, cell_edges)
        degree = np.diff(cell_ptr)
        self.observed = degree > 0
        cells = np.flatnonzero(self.observed).astype(np.int32)
        if heat_map:
            in_heat = np.zeros(graph.n_cells, dtype=bool)
            # every ray's end: a hit's reading cell (not the cells traced past it), a no-return's last cell
            in_heat[graph.ray_cells[np.minimum(graph.free_ends(), graph.ray_ptr[1:] - 1)]] = True
            self.heat, self.other = cells[in_heat[cells]], cells[~in_heat[cells]]
        else:
            self.heat, self.other = cells[:0], cells
        weight_heat = heat_ratio * self.heat.shape[0]
        self.p_heat = weight_heat / max(weight_heat + self.other.shape[0], 1e-300)
        self.n_proposable = int(cells.shape[0])

        self.x = (np.asarray(x0).reshape(-1) != 0).astype(np.uint8)
        if self.x.shape[0] != graph.n_cells:
            raise UserError(f"initial map has {self.x.shape[0]} cells, the grid has {graph.n_cells}")
        self.x[~self.observed] = 0
        self.rays = np.empty(graph.n_rays, dtype=RAY_STATE)
        _init_rays(self.ga, self.x, self.rays)
        self.energy = float(_total_energy(self.rays))
        max_degree = max(1, int(degree.max(initial=0)))
        self.new_first = np.empty(max_degree, dtype=np.int32)
        self.new_theta = np.empty(max_degree, dtype=np.float64)
        self.counters = np.zeros(4, dtype=np.int64)
        self.clock = 0  # proposals made
        self.sampling = False
        self.t_burn = 0
        self.last = np.zeros(1, dtype=np.int64)
        self.acc = np.zeros(1, dtype=np.int64)

    def start_sampling(self) -> None:
        """From now on every state counts towards the marginals."""
        self.sampling = True
        self.t_burn = self.clock
        self.last = np.full(self.x.shape[0], self.clock, dtype=np.int64)
        self.acc = np.zeros(self.x.shape[0], dtype=np.int64)

    def run(self, n_proposals: int, seed: int) -> None:
        if self.n_proposable == 0 or n_proposals <= 0:
            return
        e, self.clock = _run_chain(self.ga, self.cg, self.heat, self.other, self.p_heat, self.x, self.rays,
                                   self.new_first, self.new_theta, self.counters, int(n_proposals), int(seed),
                                   self.energy, self.clock, self.sampling, self.last, self.acc)
        self.energy = float(e)

    def flip(self, i: int) -> float:
        """Flip cell i whatever its dE; return dE."""
        if not self.observed[i]:
            raise ValueError(f"cell {i} has no factor")
        de = float(_forced_flip(self.ga, self.cg, self.x, self.rays, int(i), self.new_first, self.new_theta,
                                 self.counters))
        self.energy += de
        return de

    def resync(self) -> float:
        """Reset `energy` to the sum of the rays' energies (O(F)); return the drift removed."""
        exact = float(_total_energy(self.rays))
        drift = abs(exact - self.energy)
        self.energy = exact
        return drift

    def marginals(self) -> np.ndarray | None:
        """(N,) float32 P(occupied) averaged over the states since start_sampling; 1/2 where no factor."""
        n_states = self.clock - self.t_burn
        if not self.sampling or n_states <= 0:
            return None
        occupied = self.acc + self.x.astype(np.int64) * (self.clock - self.last)
        marg = (occupied / n_states).astype(np.float32)
        marg[~self.observed] = 0.5
        return marg

    def draw_cells(self, n: int, seed: int) -> np.ndarray:
        """(N,) how often each cell is proposed in n draws (checks the heat-map bias)."""
        counts = np.zeros(self.x.shape[0], dtype=np.int64)
        if self.n_proposable:
            _draw_cells(self.heat, self.other, self.p_heat, int(n), int(seed), counts)
        return counts

    @property
    def n_accepted(self) -> int:
        return int(self.counters[C_ACCEPTED])


# ----------------------------------------------------------------------------------------------
# solver
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MHOptions(Options):
    solver = "mh"
    default_iters = 200

    heat_map: bool = option(False, "propose the last cell of every ray heat_ratio times as often (Sec. IV-A)")
    heat_ratio: float = option(4.0, "proposal weight of a heat-map cell against any other observed cell", low=0.0,
                               low_open=True, high=1e6)
    burn_in: float = option(0.5, "share of max_iters (or of max_seconds, whichever ends first) before the "
                            "marginals collect samples", low=0.0, high=1.0, high_open=True)
    trace_every: int = option(1, "sweeps between trace rows", low=1, high=10**9)
    init: str = option("random", "initial sample: each observed cell occupied with probability 1/2 (Alg. 1), or "
                       "all free; a warm start (init_state) overrides it", choices=("random", "free"))
    labels_from: str = option("marginals", "labels returned: marginal > 0.5, the final sample, or the lowest-energy "
                              "sample seen at a trace row", choices=LABEL_SOURCES)
    seed: int = option(0, "seed of the chain (same seed, same options: the same chain)", low=0, high=2**32 - 1)


@dataclass(kw_only=True, slots=True)
class MHState(SolverState):
    """MH's warm start (`Result.state`, `init_state`): the chain's final sample, which starts the next chain,
    and the lowest-energy sample it saw (both (N,) uint8)."""

    sample: np.ndarray = field(metadata=carried("cell"))
    best_sample: np.ndarray | None = field(default=None, metadata=carried("cell"))


def _initial_map(graph, options: MHOptions, init_state: MHState | None, rng: np.random.Generator) -> np.ndarray:
    expect_state(init_state, MHState, "MH")
    if init_state is not None:
        x0 = np.asarray(init_state.sample)
        if x0.size != graph.n_cells:
            raise UserError(f"MH initial map has {x0.size} cells, the grid has {graph.n_cells}")
        return (x0.reshape(-1) != 0).astype(np.uint8)
    if options.init == "random":
        return (rng.random(graph.n_cells) < 0.5).astype(np.uint8)
    return np.zeros(graph.n_cells, dtype=np.uint8)


def solve(graph, model, options: MHOptions | None = None, stop: Stop | None = None, *, callback: Callback = None,
          init_state: MHState | None = None) -> Result:
    """Run one MH chain until `stop` holds: max_iters sweeps, max_seconds CPU seconds, or convergence,
    which is only tested once the marginals collect samples (after burn-in).

    init_state: `Result.state` of an earlier MH run (its final sample starts the chain).
    Same seed, same options -> the same chain, labels and marginals.
    """
    options = MHOptions() if options is None else options
    heat_map, heat_ratio, burn_in = options.heat_map, options.heat_ratio, options.burn_in
    trace_every, labels_from, seed = options.trace_every, options.labels_from, options.seed
    tracer = Tracer(stop, options, callback=callback)
    tracer.converging = False  # a chain in burn-in has not converged, whatever its energy does
    max_iters, max_seconds = tracer.max_iters, tracer.max_seconds
    rng = np.random.default_rng(seed)
    chain = Chain(graph, model, _initial_map(graph, options, init_state, rng), heat_map=heat_map,
                  heat_ratio=heat_ratio)
    burn_sweeps = burn_in * max_iters
    burn_seconds = burn_in * max_seconds
    sweep_len = chain.n_proposable
    best, best_energy = chain.x.copy(), chain.energy
    max_drift = 0.0
    sweeps = 0
    burn_in_sweeps = None
    go = tracer.record(0, chain.energy) and sweep_len > 0
    while go:
        if not chain.sampling and (sweeps >= burn_sweeps or tracer.elapsed() >= burn_seconds):
            chain.start_sampling()
            tracer.converging = True
            burn_in_sweeps = sweeps
        target = chain.clock + int(min(trace_every, max_iters - sweeps)) * sweep_len
        while chain.clock < target:
            chain.run(min(target - chain.clock, _PIECE), int(rng.integers(2**32)))
            if tracer.elapsed() >= max_seconds:
                break
        whole, part = divmod(chain.clock, sweep_len)
        sweeps = whole if part == 0 else chain.clock / sweep_len  # fractional only when time ran out
        max_drift = max(max_drift, chain.resync())
        if chain.energy < best_energy:
            best_energy = chain.energy
            best[:] = chain.x
        go = tracer.record(sweeps, chain.energy)

    marginals = chain.marginals()
    source = labels_from if (labels_from != "marginals" or marginals is not None) else "sample"
    if source == "marginals":
        labels = (marginals > 0.5).astype(np.uint8)
    elif source == "best":
        labels = best.copy()
    else:
        labels = chain.x.copy()
    proposals = max(chain.clock, 1)
    info = {
        "sweeps": sweeps,
        "proposals": chain.clock,
        "proposable_cells": sweep_len,
        "heat_cells": int(chain.heat.shape[0]),
        "acceptance_rate": chain.n_accepted / proposals,
        "factors_per_proposal": float(chain.counters[C_FACTOR_VISITS]) / proposals,
        "rescans_per_proposal": float(chain.counters[C_RESCANS]) / proposals,
        "mean_rescan_cells": float(chain.counters[C_RESCAN_CELLS]) / max(int(chain.counters[C_RESCANS]), 1),
        "burn_in_sweeps": burn_in_sweeps,
        "samples": chain.clock - chain.t_burn if chain.sampling else 0,
        "labels_from": source,
        "sample_energy": chain.energy,
        "best_sample_energy": best_energy,
        "max_energy_drift": max_drift,
        "stopped_by": tracer.stopped_by or ("nothing to sample" if sweep_len == 0 else None),
    }
    return Result(method="mh-heat" if heat_map else "mh", labels=labels, energy=energy(graph, model, labels),
                  marginals=marginals, trace=tracer.array(), info=info,
                  state=MHState(sample=chain.x.copy(), best_sample=best))
