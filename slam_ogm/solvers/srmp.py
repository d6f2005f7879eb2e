"""Monotone block-coordinate ascent on the ray-factor dual: no step size, a certified gap.

Dual ("unary pool" form). Every edge (ray f, cell k) carries r_fk (float32) and every cell
a unary u_k (float64) with the reparametrisation identity u_k + sum_{f ∋ k} r_fk = 0, so
E(x) = sum_k u_k x_k + sum_f [theta_f(x_f) + sum_{k in f} r_fk x_k] for every labelling and

    D(r) = sum_k min(0, u_k) + sum_f min_x [theta_f(x) + sum_{k in f} r_fk x_k]  <=  min_x E(x),

the dual of the local-polytope LP of the ray factors, which subgradient DD (paper Sec. V-B,
Alg. 2) ascends with a step size. `_bound` evaluates D from r alone (u = -sum r, float64), so
the certificate never rests on rounding drift in the stored u.

Method. Kolmogorov's SRMP ("A new look at reweighted message passing", TPAMI 2015), which
generalises TRW-S ("Convergent tree-reweighted message passing", TPAMI 2006), visits the
cells in order and, at each, collects every factor's min-marginal and hands each factor an
equal share back. Visiting cells costs O(n) per (ray, cell) pair here, O(E n) a sweep, since
a ray's min-marginal at one cell depends on all its cells. This solver turns the schedule
around: it visits the rays (scan by scan, beam by beam; then in reverse) and does, per ray,
the same two moves on the star "ray f + its cells" (Sontag, Globerson & Jaakkola,
"Introduction to dual decomposition for inference", 2011, Sec. 1.5-1.6: block coordinate
ascent on a factor's star, as in MPLP):
  1. absorb: r_fk += w u_k, u_k -= w u_k, w = 1 / (factors of cell k not yet visited in this
     sweep, f included), SRMP's equal split (the first two sweeps absorb all of u_k, w = 1).
     Never lowers D: min(0, u) <= min over x of u x.
  2. push back, cell by cell along the ray: M_k = (min over x_k = 1) - (min over x_k = 0) of the
     ray's current residual; r_fk -= v_k M_k, u_k += v_k M_k with v_k = omega (1 - 1/deg k):
     pushing all of M_k (v = 1) leaves D unchanged, a fraction cannot lower it (the residual
     is a convex combination of the ray before and after the full push). The 1/deg k the ray
     keeps is SRMP's share for it; a cell of one ray keeps nothing, since nothing else can
     use it: full pushes stall even on trees, the pushed cells hiding the ray's preference
     (see `push_fractions`).
So D is non-decreasing at every ray update, up to the float32 rounding of r (an ulp an edge;
tests/test_srmp.py records D after every single update). There is no step size.

O(n) per ray, O(E) per sweep. With d_j the absorbed differences and c(m) = g(m) + d_m + S(m),
S(m) = sum_{j>m} min(0, d_j) (the cost of "first occupied cell is m": cells before it free,
cells after it at their own best), the residual's min-marginal at k is
    M_k(1) = min(c(k), P(k) + max(0, d_k)),   M_k(0) = min(P(k) + max(0, -d_k), Q(k)),
P(k) = min_{m<k} c(m), Q(k) = min(A, min_{m>k} c(m)). Pushing outwards (k = 0, 1, ...), a change
of d_k shifts every c(m), m < k, by one amount (k is in all their free suffixes) and leaves
Q(k+1) alone (it reads only d_j, j > k+1, not pushed yet): one suffix pre-pass gives Q, and P
is carried in O(1) per cell. The mirrored push (k = n-1, ..., 0) pre-computes the prefix side
and carries the suffix (`_ray_inward`). Both are checked against brute force, push by push.

Schedule: forward sweeps push sensor -> end, backward sweeps end -> sensor; the run opens
with a forward and a backward sweep of full absorption, which lift D most of the way at once,
and pushes with scale 1 for 10 sweeps before the `omega` option (default 0.8) takes over:
full pushes climb fastest early, partial ones stall later (measured on the cave world and on
small instances whose LP was solved exactly). Pushing sensor -> end only is a poor choice:
a ray's whole free-space budget (e_other - e_hit_last for PCSM) lands on its first cell,
next to the sensor, where nothing disputes it, and D stays at the trivial bound.

Limits. Like TRW-S, MPLP and max-sum diffusion, coordinate ascent on this non-smooth dual can
stop short of the LP optimum (where no ray's star improves D); and the LP is not tight for
PCSM: a ray pays e_other once however many cells before its end are occupied, an "or" that
fractional labellings undercut. The gap reported is certified, not small.

Primal: x_k = [b_k < 0] with b_k = u_k + sum_f (min-marginal of ray f's residual at k), what
the reparametrised model as a whole prefers (u alone leaves most cells at exactly 0), then
`icm_passes` rounds of iterated conditional modes over the rays: a ray-major pass gives every
cell's single-flip energy change at once, and the cells it finds worth flipping are flipped
one at a time with exact per-ray bookkeeping (occupied count, first occupied position), their
rays found by one pass over the edges (no transpose is kept). The best labelling seen is
returned. Decoding runs after every sweep while it finds better labels, then at doubling
intervals (up to 8 sweeps) and after the last sweep.

One pass per sweep. The push pass also carries the best first hit in the pushed (stored,
float32) values, which gives the updated factor's minimum; before a decoding, a third pass over
those values gives its min-marginals (a sweep without it costs 4-16 % less; once decoding stops
finding better labels, one sweep in 2, then 4, then 8 is decoded). A ray's r does not change
again in the sweep, so the sums of these over the rays, with sum_k min(0, u_k), are D(r) after
every sweep and b after a decoded one: no separate bound pass (a time budget that ends on a sweep
it was not expected to end has its b recomputed from r, `_exact_bound`). u is recomputed as
-sum r every 16 sweeps, so that float64 drift in the swept u cannot build up.

Both cores. The rays are split into blocks whose rays lie in one strip of the grid, phase by
phase (solvers/rayblocks.py); the blocks of a phase touch disjoint cells, so workers sweep
them at once, and the run is that of one sequential sweep in the blocks' order, bit for bit,
for every thread count. Sums (the bound, the energy) are taken per block and added in block
order, so they do not depend on the thread count either.

Warm start: `init_state` from a run on a graph whose first rays are this graph's (same grid,
new scans appended): r is reused on those edges, new edges start at 0 and u is recomputed as
-sum r, so the identity, hence the bound, holds exactly.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit

from ..model.factors import edge_signature, first_hit_energy_called, max_ray_length, ray_energies, warm_edge_values
from ..model.tables import graph_args
from .base import Callback, Options, Result, SolverState, Stop, Tracer, carried, expect_state, option
from .rayblocks import Workers, plan_blocks

_FAR = 1e300  # +inf for the scans, finite so that no inf - inf can appear
_FULL_SWEEPS = 2  # opening sweeps of every run that absorb each unary whole
_EARLY_SWEEPS = 10  # sweeps that push with scale 1 (fastest early) before `omega` takes over
_FLIP_TOL = 1e-12  # ICM keeps a flip only if it gains more than this fraction of the energy
_MAX_POLISH_INTERVAL = 8  # sweeps between decodings once they stop finding better labels
_RESYNC_SWEEPS = 16  # every so many sweeps u is recomputed as -sum r, so that float64 drift cannot build up


def push_fractions(degree: np.ndarray, omega: float) -> np.ndarray:
    """(N,) fraction of a ray's min-marginal pushed into each cell: omega (1 - 1/degree).

    Only a cell's own rays can use what it holds. A cell of one ray keeps nothing: a push
    there is dead to every other ray and hides the pushing ray's preference behind it (with
    full pushes the bound stalls even on trees: rays [0 1 2], [3 1 4], [4 5 6 7] under GSM,
    tests/test_srmp.py). A cell of c rays hands the pushing ray its 1/c share straight back,
    SRMP's equal split.
    """
    return omega * (1.0 - 1.0 / np.maximum(degree, 1).astype(np.float64))


# ----------------------------------------------------------------------------------------------
# A ray update's arguments, grouped (numba reads named tuples' fields by name; one tuple type,
# one compiled specialisation)
# ----------------------------------------------------------------------------------------------

class Dual(NamedTuple):
    """The arrays of the dual a ray update reads and writes."""

    r: np.ndarray       # (E,) float32 the reparametrisation r_fk
    u: np.ndarray       # (N,) float64 the unaries u_k (u + sum_f r_fk = 0)
    belief: np.ndarray  # (N,) float64 the beliefs b, to which an update adds its factor's min-marginals


class Shares(NamedTuple):
    """How much of each cell's unary a ray absorbs, and how much of its min-marginal it pushes back."""

    share_of: np.ndarray   # share of u_k absorbed by a factor of cell k with c factors left: share_of[c]
    remaining: np.ndarray  # (N,) int32 factors of each cell not visited yet in the sweep (consumed)
    push: np.ndarray       # (N,) fraction of the min-marginal pushed into each cell (`push_fractions`)


class RayMode(NamedTuple):
    """What a ray update does."""

    absorb: bool   # add each cell's share of u to d
    shared: bool   # that share is share_of[remaining[k]], and remaining is decremented (else all of u_k)
    write: bool    # push, store the new r and settle u (else measure only: nothing moves)
    beliefs: bool  # add the updated factor's min-marginals to belief


class Scratch(NamedTuple):
    """One thread's buffers for ray updates, max_len each."""

    g: np.ndarray   # the ray's first-hit energies
    q: np.ndarray   # the outward pass's Q(k); the inward pass's best first hit before k
    h: np.ndarray   # the outward pass's g(k) + S(k)
    d: np.ndarray   # the ray's differences, absorbed then pushed
    mm: np.ndarray  # the residual's min-marginal difference at each cell as it was pushed


MEASURE = RayMode(absorb=False, shared=False, write=False, beliefs=False)  # a factor's minimum, nothing moved
SWEEP_BELIEFS = RayMode(absorb=True, shared=True, write=True, beliefs=True)  # a sweep's update, beliefs added


@njit(cache=True, inline="always")
def _scratch(max_len):
    """Buffers for the ray updates of one thread."""
    return Scratch(np.empty(max_len), np.empty(max_len), np.empty(max_len), np.empty(max_len), np.empty(max_len))


# ----------------------------------------------------------------------------------------------
# One ray: absorb, push, write back (fused: two passes over the ray's edges)
# ----------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def _absorb(ray_cells, e, r, u, share_of, remaining, absorb, shared):
    """d for edge e: r_e plus (absorb) its share of the cell's unary (the arrays of `Dual` and `Shares`, the
    flags of `RayMode`, passed apart: an array read from a tuple per edge costs a reference count)."""
    dk = np.float64(r[e])
    if absorb:
        cell = ray_cells[e]
        if shared:
            dk += u[cell] * share_of[remaining[cell]]
            remaining[cell] -= 1
        else:
            dk += u[cell]
    return dk


@njit(cache=True, inline="always")
def _write_back(ray_cells, e, r, u, nd):
    """Store d_e as float32 and give the cell exactly what the edge lost (u + sum r stays 0);
    returns the stored value."""
    new = np.float32(nd)
    u[ray_cells[e]] -= np.float64(new) - np.float64(r[e])
    r[e] = new
    return np.float64(new)


@njit(cache=True, inline="always")
def _final_marginal(g, lead, d, qr):
    """The residual's min-marginal difference at a cell from the best first hit before it (lead),
    after it relative to the suffix (qr), its own first-hit energy g and value d."""
    return min(g, lead) + d - min(lead, qr)


# The ray updates are inlined where they are called: a call that passes the named tuples to a kernel
# compiled apart costs the sweeps 2.5-3x their time (cave, 0.05 m); inlined, they cost what separate
# arrays did, or less.
@njit(cache=True, inline="always")
def _ray_outward(ga, f, dual, shares, mode, scratch):
    """Update ray f pushing sensor -> end; returns the factor's minimum before and after the push.

    mode (`RayMode`): absorb adds each cell's share of u to d (shared: shares.share_of[remaining[k]], and
    remaining is decremented; else all of it). write pushes shares.push[k] (a per-cell fraction) of the
    residual's min-marginal into each cell, stores the new r, settles the cells' u and (beliefs) adds
    the min-marginals of the updated factor to dual.belief (else nothing moves, "after" is "before").
    scratch.mm[k]: the residual's min-marginal difference when cell k was pushed (write False: the
    factor's min-marginals).

    In the notation of the module docstring, with y = P(k) + max(0, -d_k) (the best first hit
    before k, cell k left out) and h_k = g(k) + S(k): M_k(1) = min(h_k, y) + d_k and
    M_k(0) = min(y, Q(k)); pushing a fraction w of M_k(1) - M_k(0) gives
    P(k+1) = min(y, (1 - w) M_k(1) + w M_k(0)). A second chain carries the best first hit
    before k in the stored (float32) values: at the end it is the updated factor's best first hit,
    so its minimum (the bound) needs no third pass; a backward pass over the stored values gives
    its min-marginals (the beliefs), when asked for.
    """
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    r, u, belief = dual  # unpacked once: an array read from a tuple in the loops would cost a reference count
    share_of, remaining, push = shares
    absorb, shared, write, beliefs = mode
    g, q, h, d, mm = scratch
    start = ray_ptr[f]
    n = ray_ptr[f + 1] - start
    a = ray_energies(ga, f, g)
    best = a
    s = 0.0
    for k in range(n - 1, -1, -1):
        dk = _absorb(ray_cells, start + k, r, u, share_of, remaining, absorb, shared)
        d[k] = dk
        q[k] = best
        hk = g[k] + s
        h[k] = hk
        if hk + dk < best:
            best = hk + dk
        if dk < 0.0:
            s += dk
    p = _FAR
    ahead = _FAR  # the best first hit before k in the pushed (stored) values: min-marginals after the update
    for k in range(n):
        dk = d[k]
        b = max(-dk, 0.0)
        y = p + b
        m1 = min(h[k], y) + dk
        m0 = min(y, q[k])
        mm[k] = m1 - m0
        if not write:  # measuring only: nothing moves
            p = min(p, h[k] + dk)
            continue
        w = push[ray_cells[start + k]]
        # P(k+1) = min(y, (1 - w) M_k(1) + w M_k(0)), expanded into a min of terms affine in p so
        # that the loop-carried chain is one multiply-add and two min levels
        v = 1.0 - w
        a1 = v * (h[k] + dk)
        p = min(min(p + (b + v * min(dk, 0.0)), a1 + w * q[k]),
                min((a1 + w * b) + w * p, (v * (dk + b) + w * q[k]) + v * p))
        nd = _write_back(ray_cells, start + k, r, u, dk - w * (m1 - m0))
        d[k] = nd
        h[k] = ahead
        ahead = min(ahead + min(nd, 0.0), g[k] + nd)
    if not write:
        return best, best
    if beliefs:  # a backward pass over the stored values: the factor's min-marginals after the push
        qr = a
        for k in range(n - 1, -1, -1):
            nd = d[k]
            belief[ray_cells[start + k]] += _final_marginal(g[k], h[k], nd, qr)
            qr = min(qr - min(nd, 0.0), g[k] + max(nd, 0.0))
    return best, min(a, ahead)


@njit(cache=True, inline="always")
def _ray_inward(ga, f, dual, shares, mode, scratch):
    """The mirror of `_ray_outward` (always writing, whatever mode.write): cells are pushed end -> sensor.

    The pre-pass keeps lead[k] = min_{m<k} [g(m) + d_m + sum_{m<j<k} min(0, d_j)] (in scratch.q), the best
    first hit before k with cell k and the cells beyond it left out; pushes only touch those
    beyond, so everything is carried relative to S(k): with qr = Q(k) - S(k),
    M_k(1) - S(k) = min(g(k), lead_k) + d_k and M_k(0) - S(k) = min(lead_k, qr).
    Returns the factor's minimum before and after the push (the latter from the stored values)
    and (mode.beliefs) adds the updated factor's min-marginals to dual.belief.
    """
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    r, u, belief = dual
    share_of, remaining, push = shares
    absorb, shared, beliefs = mode.absorb, mode.shared, mode.beliefs
    g, lead, d, mm = scratch.g, scratch.q, scratch.d, scratch.mm
    start = ray_ptr[f]
    n = ray_ptr[f + 1] - start
    a = ray_energies(ga, f, g)
    best = _FAR
    for k in range(n):
        dk = _absorb(ray_cells, start + k, r, u, share_of, remaining, absorb, shared)
        d[k] = dk
        lead[k] = best
        best = min(best + min(dk, 0.0), g[k] + dk)
    minimum = min(a, best)
    qr = a
    stored = a  # qr in the pushed (stored) values: the minimum and min-marginals after the update
    below = 0.0
    for k in range(n - 1, -1, -1):
        dk = d[k]
        lk = lead[k]
        m = min(g[k], lk) + dk - min(lk, qr)
        mm[k] = m
        nd = dk - push[ray_cells[start + k]] * m
        qr = min(qr - min(nd, 0.0), g[k] + max(nd, 0.0))
        nd32 = _write_back(ray_cells, start + k, r, u, nd)
        d[k] = nd32
        lead[k] = stored
        stored = min(stored - min(nd32, 0.0), g[k] + max(nd32, 0.0))
        below += min(nd32, 0.0)
    if beliefs:  # a forward pass over the stored values: the min-marginals after the push
        ahead = _FAR
        for k in range(n):
            nd = d[k]
            belief[ray_cells[start + k]] += _final_marginal(g[k], ahead, nd, lead[k])
            ahead = min(ahead + min(nd, 0.0), g[k] + nd)
    return minimum, stored + below


# ----------------------------------------------------------------------------------------------
# Sweeps and the bound, block by block (solvers/rayblocks.py: blocks of a phase touch disjoint
# cells, so these run on every core with results independent of the thread count)
# ----------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def _block_at(block_ptr, blocks, j, reverse):
    """The j-th block a sweep visits (reverse: from the last), its first ray and its ray count."""
    b = blocks[blocks.shape[0] - 1 - j] if reverse else blocks[j]
    return b, block_ptr[b], block_ptr[b + 1] - block_ptr[b]


@njit(cache=True, nogil=True)
def _sweep_inward(ga, max_len, dual, shares, beliefs, part, order, block_ptr, blocks, reverse):
    """Factor updates pushing end -> sensor over every ray of `blocks`, in order or in reverse;
    part[b] = the sum of block b's factor minima after its updates (the bound's factor side);
    beliefs: each update adds its factor's min-marginals to dual.belief.

    Each factor absorbs share_of[remaining[k]] of u_k, e.g. 1 / (cell k's factors not visited
    yet); remaining holds every cell's degree at the sweep's start and is consumed. A kernel per
    direction: a cold first run compiles only the one it runs.
    """
    # the flags a sweep always sets are constants here, so that the compiled update drops their branches
    mode = RayMode(absorb=True, shared=True, write=True, beliefs=beliefs)
    scratch = _scratch(max_len)
    for j in range(blocks.shape[0]):
        b, lo, n = _block_at(block_ptr, blocks, j, reverse)
        total = 0.0
        for t in range(n):
            f = order[lo + n - 1 - t] if reverse else order[lo + t]
            total += _ray_inward(ga, f, dual, shares, mode, scratch)[1]
        part[b] = total


@njit(cache=True, nogil=True)
def _sweep_outward(ga, max_len, dual, shares, beliefs, part, order, block_ptr, blocks, reverse):
    """`_sweep_inward` pushing sensor -> end."""
    mode = RayMode(absorb=True, shared=True, write=True, beliefs=beliefs)
    scratch = _scratch(max_len)
    for j in range(blocks.shape[0]):
        b, lo, n = _block_at(block_ptr, blocks, j, reverse)
        total = 0.0
        for t in range(n):
            f = order[lo + n - 1 - t] if reverse else order[lo + t]
            total += _ray_outward(ga, f, dual, shares, mode, scratch)[1]
        part[b] = total


def sweep(blocks, ga, max_len, dual: Dual, shares: Shares, reverse: bool, inward: bool, beliefs: bool = True) -> None:
    """One sweep over every ray on the blocks' workers (see `_sweep_inward`); beliefs: add the
    updated factors' min-marginals to dual.belief (else it is left as it is)."""
    plan = blocks.plan
    kernel = _sweep_inward if inward else _sweep_outward
    blocks.run(lambda bl: kernel(ga, max_len, dual, shares, beliefs, blocks.part, plan.order, plan.block_ptr, bl,
                                 reverse), reverse)


@njit(cache=True)
def _sweep_traced(ga, max_len, dual, shares, order, reverse, inward, trail):
    """The sweep in `order` on one thread, recording D after every factor update (debug, tiny
    graphs): trail (F + 1,), carried exactly from the change of the factor's minimum and of the
    touched min(0, u_k) (trail[0] = D before)."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    u = dual.u
    n_rays = ray_ptr.shape[0] - 1
    scratch = _scratch(max_len)
    idle = Shares(shares.share_of, np.zeros(1, dtype=np.int32), shares.push)  # read by no measuring update
    for t in range(n_rays):
        f = order[n_rays - 1 - t] if reverse else order[t]
        change = -_ray_outward(ga, f, dual, idle, MEASURE, scratch)[0]
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            change -= min(u[ray_cells[e]], 0.0)
        if inward:
            _ray_inward(ga, f, dual, shares, SWEEP_BELIEFS, scratch)
        else:
            _ray_outward(ga, f, dual, shares, SWEEP_BELIEFS, scratch)
        change += _ray_outward(ga, f, dual, idle, MEASURE, scratch)[0]
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            change += min(u[ray_cells[e]], 0.0)
        trail[t + 1] = trail[t] + change


@njit(cache=True, nogil=True)
def _bound_blocks(ga, max_len, dual, part, order, block_ptr, blocks):
    """The factor side of D(r) per block (part[b]) and, scattered into dual.u and dual.belief (zeroed by
    the caller), -sum_f r_fk and the sum of the factors' min-marginal differences at each cell."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    r, u, belief = dual
    scratch = _scratch(max_len)
    mm = scratch.mm
    idle = Shares(scratch.q, np.zeros(1, dtype=np.int32), scratch.q)  # read by no measuring update
    for j in range(blocks.shape[0]):
        b = blocks[j]
        total = 0.0
        for t in range(block_ptr[b], block_ptr[b + 1]):
            f = order[t]
            start = ray_ptr[f]
            total += _ray_outward(ga, f, dual, idle, MEASURE, scratch)[0]
            for k in range(ray_ptr[f + 1] - start):
                cell = ray_cells[start + k]
                u[cell] -= np.float64(r[start + k])
                belief[cell] += mm[k]
        part[b] = total


def unary_term(u: np.ndarray) -> float:
    """sum_k min(0, u_k): the cells' side of D."""
    return float(np.minimum(u, 0.0).sum())


class _Blocks:
    """A graph's ray blocks (`rayblocks.plan_blocks`) and the workers that sweep them."""

    def __init__(self, graph, workers: Workers):
        self.plan = plan_blocks(graph)
        self.workers = workers
        self.bins = self.plan.bins(workers.threads)
        self.part = np.zeros(self.plan.block_edges.shape[0], dtype=np.float64)

    def run(self, kernel, reverse: bool = False) -> None:
        """kernel(blocks) over every phase, in order (reverse: backward)."""
        for p in (range(len(self.bins) - 1, -1, -1) if reverse else range(len(self.bins))):
            self.workers.run(kernel, self.bins[p])

    def factor_total(self) -> float:
        """The sum of the blocks' parts, in block order (the same for every thread count)."""
        return float(self.part.sum())


def _exact_bound(blocks: _Blocks, ga, max_len, dual: Dual) -> float:
    """D(r), with u = -sum_f r_fk recomputed in float64 (drift in the swept u is dropped), and belief
    (b) as a sweep that adds the beliefs leaves it."""
    u, belief = dual.u, dual.belief
    u[:] = 0.0
    belief[:] = 0.0
    plan = blocks.plan
    blocks.run(lambda bl: _bound_blocks(ga, max_len, dual, blocks.part, plan.order, plan.block_ptr, bl))
    belief += u
    return blocks.factor_total() + unary_term(u)


# ----------------------------------------------------------------------------------------------
# Primal: decode, then iterated conditional modes
# ----------------------------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _screen_blocks(ga, max_len, x, count, first, gain, part, order, block_ptr, blocks):
    """Energy change of flipping each cell alone, for all cells in one ray-major pass.

    Also refreshes count[f] (occupied cells of ray f) and first[f] (position of the first one,
    n if none). Only a ray's cells up to its first occupied one can change its energy: turning
    on a cell before it moves the first hit there, turning off the first one moves it to the
    second. gain (N,) is zeroed by the caller; part[b] = block b's energy under x.
    """
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_chord = ga[:8]
    g = np.empty(max_len)
    for j in range(blocks.shape[0]):
        b = blocks[j]
        total = 0.0
        for t in range(block_ptr[b], block_ptr[b + 1]):
            f = order[t]
            start = ray_ptr[f]
            n = ray_ptr[f + 1] - start
            a = ray_energies(ga, f, g)
            fm = n
            sm = n
            cnt = 0
            for k in range(n):
                if x[ray_cells[start + k]] != 0:
                    if cnt == 0:
                        fm = k
                    elif cnt == 1:
                        sm = k
                    cnt += 1
            count[f] = cnt
            first[f] = fm
            now = g[fm] if fm < n else a
            total += now
            for k in range(fm):
                gain[ray_cells[start + k]] += g[k] - now
            if fm < n:
                gain[ray_cells[start + fm]] += (g[sm] if sm < n else a) - now
        part[b] = total


@njit(cache=True)
def _gather(ray_ptr, ray_cells, slot, cand_ptr, slot_ray, slot_pos):
    """For each candidate cell c (slot[cell] = c, else -1): its rays and the cell's position on
    each, in ray order, into slot_ray/slot_pos[cand_ptr[c]:cand_ptr[c + 1]] (a transpose of the
    candidates alone: no edge-sized array is kept)."""
    fill = cand_ptr[:-1].copy()
    for f in range(ray_ptr.shape[0] - 1):
        start = ray_ptr[f]
        for e in range(start, ray_ptr[f + 1]):
            c = slot[ray_cells[e]]
            if c >= 0:
                slot_ray[fill[c]] = f
                slot_pos[fill[c]] = e - start
                fill[c] += 1


@njit(cache=True)
def _flip_candidates(ga, candidates, cand_ptr, slot_ray, slot_pos, x, count, first, new_first, tol):
    """Sequential single-cell ICM over `candidates`: each flip is re-evaluated exactly and kept
    when it lowers the energy by more than tol. Returns (flips, energy change)."""
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_chord = ga[:8]
    flips = 0
    total = 0.0
    for t in range(candidates.shape[0]):
        i = candidates[t]
        lo = cand_ptr[t]
        hi = cand_ptr[t + 1]
        turn_on = x[i] == 0
        de = 0.0
        for s in range(lo, hi):
            f = slot_ray[s]
            start = ray_ptr[f]
            p = slot_pos[s]
            fm = np.int64(first[f])  # int64 like nf: one specialisation of the call, not two
            nf = fm
            if turn_on:
                if p < fm:
                    nf = p
            elif p == fm:
                if count[f] == 1:
                    nf = ray_ptr[f + 1] - start
                else:
                    nf = p + 1
                    while x[ray_cells[start + nf]] == 0:
                        nf += 1
            new_first[s - lo] = nf
            if nf != fm:
                de += first_hit_energy_called(ga, f, nf) - first_hit_energy_called(ga, f, fm)
        if de < -tol:
            x[i] = 1 if turn_on else 0
            step = 1 if turn_on else -1
            for s in range(lo, hi):
                f = slot_ray[s]
                count[f] += step
                first[f] = new_first[s - lo]
            flips += 1
            total += de
    return flips, total


class _Polisher:
    """ICM over the ray factors: screen every cell in one ray-major pass (on every core), then
    flip the promising ones one at a time with exact bookkeeping (the screen's gains go stale as
    cells flip; the exact check does not)."""

    def __init__(self, graph, ga: tuple, blocks: _Blocks, degree: np.ndarray):
        self.ga = ga
        self.graph = graph
        self.blocks = blocks
        self.degree = degree
        self.max_len = max(1, int(max_ray_length(graph.ray_ptr)))
        self.count = np.zeros(graph.n_rays, dtype=np.int32)
        self.first = np.zeros(graph.n_rays, dtype=np.int32)
        self.gain = np.zeros(graph.n_cells, dtype=np.float64)
        self.slot = np.full(graph.n_cells, -1, dtype=np.int32)
        self.part = np.zeros(blocks.part.shape[0], dtype=np.float64)
        self.new_first = np.zeros(max(1, int(degree.max(initial=0))), dtype=np.int32)

    def screen(self, labels: np.ndarray) -> float:
        """gain, count and first for `labels`; returns their energy."""
        plan = self.blocks.plan
        self.gain[:] = 0.0
        self.blocks.run(lambda bl: _screen_blocks(self.ga, self.max_len, labels, self.count, self.first, self.gain,
                                                  self.part, plan.order, plan.block_ptr, bl))
        return float(self.part.sum())

    def polish(self, labels: np.ndarray, passes: int) -> float:
        """Improve `labels` in place by up to `passes` rounds of screening and flips; returns their energy."""
        for _ in range(max(1, passes)):
            energy = self.screen(labels)
            if passes == 0:
                break
            tol = _FLIP_TOL * max(1.0, abs(energy))
            # no early exit on an empty list: one code path, compiled on any graph (solvers.compile_kernels)
            candidates = np.flatnonzero(self.gain < -tol).astype(np.int32)
            cand_ptr = np.zeros(candidates.shape[0] + 1, dtype=np.int64)
            np.cumsum(self.degree[candidates], out=cand_ptr[1:])
            slot_ray = np.empty(int(cand_ptr[-1]), dtype=np.int32)
            slot_pos = np.empty(int(cand_ptr[-1]), dtype=np.int32)
            self.slot[candidates] = np.arange(candidates.shape[0], dtype=np.int32)
            _gather(self.graph.ray_ptr, self.graph.ray_cells, self.slot, cand_ptr, slot_ray, slot_pos)
            self.slot[candidates] = -1
            flips, change = _flip_candidates(self.ga, candidates, cand_ptr, slot_ray, slot_pos, labels, self.count,
                                             self.first, self.new_first, tol)
            energy += change
            if flips == 0:
                break
        return energy


# ----------------------------------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SRMPOptions(Options):
    solver = "srmp"
    bounded = True
    default_iters = 200

    omega: float = option(0.8, "scale of the push fractions from sweep 10 on (smaller climbs slower, stalls "
                          "later; PCSM suits 0.8, GSM about 0.5)", low=0.0, high=1.0, low_open=True)
    icm_passes: int = option(2, "rounds of iterated conditional modes on each sweep's decoded labels", low=0, high=1000)


@dataclass(kw_only=True, slots=True)
class SRMPState(SolverState):
    """SRMP's warm start (`Result.state`, `init_state`).

    reparam  (E,) float32 r, one per edge of the graph `signature` names or of a prefix of this one (the
             same grid, new scans appended): reused on those edges, new edges start at 0
    unary    (N,) float64 u at the end of the run (a warm start recomputes it as -sum r, so that the
             identity, hence the bound, holds exactly)
    labels   (N,) uint8 the best labels: a warm start polishes them into its first primal candidate
    """

    reparam: np.ndarray = field(metadata=carried("edge"))
    unary: np.ndarray | None = field(default=None, metadata=carried("cell"))
    labels: np.ndarray | None = field(default=None, metadata=carried("cell"))


def warm_reparam(graph, state: SRMPState) -> np.ndarray:
    """(E,) float32 r for `graph` from an earlier run's state (its graph a prefix of this one)."""
    return warm_edge_values(graph, state.reparam, state.signature, name="reparam", in_place=state.in_place)


def solve(graph, model, options: SRMPOptions | None = None, stop: Stop | None = None, *,
          callback: Callback = None, init_state: SRMPState | None = None, trail: list | None = None,
          threads: int | None = None) -> Result:
    """Block-coordinate ascent on the ray dual; `Result.bound` is a certified lower bound.

    One iteration is one sweep over every ray (alternately forward and backward), which also
    yields the bound and, before a decoding, the beliefs; then, when due, the decoded labels and
    `icm_passes` ICM passes (after every sweep while they improve, then at doubling intervals of up to 8
    sweeps, and after the last one, so that the primal does not cost more than the sweeps). Stops
    by `stop` (sweeps, wall-clock time, gap (best energy - best bound) <= gap_tol * |energy|,
    convergence). omega: scale of the push fractions omega (1 - 1/degree) (`push_fractions`)
    from sweep 10 on (the first 10 push with scale 1): smaller climbs slower and stalls later.
    On the cave world 0.8 suits PCSM; GSM does better with about 0.5.
    init_state: see `SRMPState`.
    threads: workers (default numba's thread count); the result is the same for every count.
    trail: debug (tiny graphs): if a list, each sweep appends an (F + 1,) array of D before
    and after every single factor update. The solver is deterministic.
    """
    options = SRMPOptions() if options is None else options
    expect_state(init_state, SRMPState, "SRMP")
    tracer = Tracer(stop, options, callback=callback)
    with Workers(threads) as workers:
        run = _Run(graph, model, options, tracer, init_state, workers)
        while True:
            run.sweep(trail)
            run.decode_when_due()
            if not tracer.record(run.iteration, run.best_energy, run.best_bound):
                return run.result()


class _Run:
    """One SRMP solve: the dual, the push fractions and shares, the primal polisher and the best labels."""

    def __init__(self, graph, model, options: SRMPOptions, tracer: Tracer, init_state: SRMPState | None,
                 workers: Workers):
        self.graph, self.options, self.tracer, self.workers = graph, options, tracer, workers
        self.ga = ga = graph_args(graph, model)
        self.max_len = max(1, int(max_ray_length(graph.ray_ptr)))
        n_cells = graph.n_cells
        self.blocks = _Blocks(graph, workers)
        r = warm_reparam(graph, init_state) if init_state is not None else np.zeros(graph.n_edges, dtype=np.float32)
        self.dual = Dual(r, np.zeros(n_cells, dtype=np.float64), np.zeros(n_cells, dtype=np.float64))
        # A warm start's bound (which also sets u = -sum r); a cold start's r and u are 0.
        self.warm = init_state is not None
        self.bound0 = self._exact_bound() if self.warm else -math.inf
        self.degree = degree = graph.degree()  # edges through each cell: rays, since a ray crosses a cell once
        self.observed = degree > 0
        self.share_of = 1.0 / np.maximum(np.arange(int(degree.max(initial=0)) + 1, dtype=np.float64), 1.0)
        self.whole = np.ones_like(self.share_of)  # full absorption: every factor takes all of u_k
        self.remaining = np.empty(n_cells, dtype=np.int32)
        self.early, self.late = push_fractions(degree, 1.0), push_fractions(degree, options.omega)
        self.polisher = _Polisher(graph, ga, self.blocks, degree)
        self.labels = np.zeros(n_cells, dtype=np.uint8)
        self.best_labels = np.zeros(n_cells, dtype=np.uint8)
        self.best_energy = math.inf
        if init_state is not None and np.shape(init_state.labels) == (n_cells,):
            self.best_labels[:] = init_state.labels
            self.best_energy = self.polisher.polish(self.best_labels, options.icm_passes)
        self.best_bound = self.bound0
        self.sweep_seconds: list[float] = []
        self.sweep_wall: list[float] = []
        self.bounds: list[float] = []
        self.iteration = 0
        self.next_polish, self.interval, self.polishes = 1, 1, 0
        self.started = 0.0  # elapsed wall-clock seconds when the current iteration started
        self.with_beliefs = False  # whether the last sweep added the beliefs

    def _exact_bound(self) -> float:
        return _exact_bound(self.blocks, self.ga, self.max_len, self.dual)

    def sweep(self, trail: list | None) -> None:
        """The next sweep (every run, cold or warm, opens with sweeps of full absorption, see the module
        docstring), with the bound it gives; `trail`: see `solve`."""
        iteration, tracer, dual = self.iteration, self.tracer, self.dual
        reverse = iteration % 2 == 1
        shared = iteration >= _FULL_SWEEPS
        inward = reverse or not shared
        if iteration and iteration % _RESYNC_SWEEPS == 0:
            self._exact_bound()  # u = -sum r again: float64 drift dropped
        self.remaining[:] = self.degree
        dual.belief[:] = 0.0
        push = self.early if iteration < _EARLY_SWEEPS else self.late
        shares = Shares(self.share_of if shared else self.whole, self.remaining, push)
        t0, w0 = time.process_time(), time.perf_counter()
        if trail is not None:
            trail.append(self._traced_updates(shares, reverse, inward))
        # the beliefs cost a third pass over each ray: only for a sweep that is decoded, or that the
        # time budget will likely end, judged by the last iteration's time, decoding included (if it
        # ends on another, its beliefs are recomputed from r before the decoding)
        started, last_started = tracer.elapsed(), self.started
        self.started = started
        self.with_beliefs = iteration + 1 >= min(self.next_polish, tracer.max_iters) or (
            iteration > 0 and 2 * started - last_started >= tracer.max_seconds)
        sweep(self.blocks, self.ga, self.max_len, dual, shares, reverse, inward, self.with_beliefs)
        bound = self.blocks.factor_total() + unary_term(dual.u)
        belief = dual.belief
        belief += dual.u
        self.sweep_seconds.append(time.process_time() - t0)  # CPU of every worker
        self.sweep_wall.append(time.perf_counter() - w0)
        self.iteration += 1
        self.bounds.append(bound)
        self.best_bound = max(self.best_bound, bound)

    def _traced_updates(self, shares: Shares, reverse: bool, inward: bool) -> np.ndarray:
        """D before and after every single factor update of the coming sweep, run on copies (debug)."""
        steps = np.zeros(self.graph.n_rays + 1)
        steps[0] = self._exact_bound()
        self.dual.belief[:] = 0.0
        # a copy of the sweep run one ray at a time, measuring D after each; the real sweep follows
        copies = Dual(*(a.copy() for a in self.dual))
        _sweep_traced(self.ga, self.max_len, copies, shares._replace(remaining=shares.remaining.copy()),
                      self.blocks.plan.order, reverse, inward, steps)
        return steps

    def decode_when_due(self) -> None:
        """Decode and polish when due: after every sweep while that finds better labels, then at doubling
        intervals (up to _MAX_POLISH_INTERVAL sweeps), and after the last sweep."""
        iteration = self.iteration
        if not (iteration >= self.next_polish or self.tracer.out_of_budget(iteration)):
            return
        if not self.with_beliefs:
            self._exact_bound()
        np.logical_and(self.observed, self.dual.belief < 0.0, out=self.labels.view(np.bool_))
        e = self.polisher.polish(self.labels, self.options.icm_passes)
        self.polishes += 1
        self.interval = 1 if e < self.best_energy else min(2 * self.interval, _MAX_POLISH_INTERVAL)
        self.next_polish = iteration + self.interval
        if e < self.best_energy:
            self.best_energy = e
            self.best_labels[:] = self.labels

    def result(self) -> Result:
        graph, o = self.graph, self.options
        state = SRMPState(reparam=self.dual.r, unary=self.dual.u, labels=self.best_labels.copy(),
                          signature=edge_signature(graph))
        edges_per_s = [graph.n_edges / s for s in self.sweep_seconds if s > 0]
        info = {"sweeps": self.iteration, "stopped_by": self.tracer.stopped_by, "omega": o.omega,
                "icm_passes": o.icm_passes, "warm_start": self.warm, "threads": self.workers.threads,
                "strip_width": self.blocks.plan.width, "initial_bound": self.bound0 if self.warm else None,
                "bounds": self.bounds, "sweep_seconds": self.sweep_seconds, "sweep_wall_seconds": self.sweep_wall,
                "polishes": self.polishes,
                "edges_per_second_median": float(np.median(edges_per_s)) if edges_per_s else math.nan}
        return Result(method="srmp", labels=self.best_labels, energy=float(self.best_energy), bound=self.best_bound,
                      trace=self.tracer.array(), info=info, state=state)
