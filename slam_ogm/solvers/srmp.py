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
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..model.factors import edge_signature, first_hit_energy_called, max_ray_length, ray_energies, warm_edge_values
from ..model.tables import graph_args
from .base import Callback, Options, Result, Stop, Tracer, option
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
# One ray: absorb, push, write back (fused: two passes over the ray's edges)
# ----------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def _absorb(ray_cells, e, r, u, share_of, remaining, absorb, shared):
    """d for edge e: r_e plus (absorb) its share of the cell's unary."""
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


@njit(cache=True, nogil=True)
def _ray_outward(ga, f, r, u, belief, share_of, remaining, push, absorb, shared, write, beliefs, g, q, h, d, mm):
    """Update ray f pushing sensor -> end; returns the factor's minimum before and after the push.

    absorb: add each cell's share of u to d (shared: share_of[remaining[k]], and remaining
    is decremented; else all of it). write: push push[k] (a per-cell fraction) of the
    residual's min-marginal into each cell, store the new r, settle the cells' u and (beliefs) add
    the min-marginals of the updated factor to belief (else nothing moves, "after" is "before").
    mm[k]: the residual's min-marginal difference when cell k was pushed (write False: the
    factor's min-marginals). g, q, h, d: scratch of length n.

    In the notation of the module docstring, with y = P(k) + max(0, -d_k) (the best first hit
    before k, cell k left out) and h_k = g(k) + S(k): M_k(1) = min(h_k, y) + d_k and
    M_k(0) = min(y, Q(k)); pushing a fraction w of M_k(1) - M_k(0) gives
    P(k+1) = min(y, (1 - w) M_k(1) + w M_k(0)). A second chain carries the best first hit
    before k in the stored (float32) values: at the end it is the updated factor's best first hit,
    so its minimum (the bound) needs no third pass; a backward pass over the stored values gives
    its min-marginals (the beliefs), when asked for.
    """
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_chord = ga[:8]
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


@njit(cache=True, nogil=True)
def _ray_inward(ga, f, r, u, belief, share_of, remaining, push, absorb, shared, beliefs, g, lead, d, mm):
    """The mirror of `_ray_outward` (always writing): cells are pushed end -> sensor.

    The pre-pass keeps lead[k] = min_{m<k} [g(m) + d_m + sum_{m<j<k} min(0, d_j)], the best
    first hit before k with cell k and the cells beyond it left out; pushes only touch those
    beyond, so everything is carried relative to S(k): with qr = Q(k) - S(k),
    M_k(1) - S(k) = min(g(k), lead_k) + d_k and M_k(0) - S(k) = min(lead_k, qr).
    Returns the factor's minimum before and after the push (the latter from the stored values)
    and (beliefs) adds the updated factor's min-marginals to belief.
    """
    params, ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_chord = ga[:8]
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
def _sweep_inward(ga, max_len, r, u, belief, part, order, block_ptr, blocks, reverse, push, share_of, remaining,
                  beliefs):
    """Factor updates pushing end -> sensor over every ray of `blocks`, in order or in reverse;
    part[b] = the sum of block b's factor minima after its updates (the bound's factor side).

    Each factor absorbs share_of[remaining[k]] of u_k, e.g. 1 / (cell k's factors not visited
    yet); remaining holds every cell's degree at the sweep's start and is consumed. A kernel per
    direction: a cold first run compiles only the one it runs.
    """
    g = np.empty(max_len)
    q = np.empty(max_len)
    d = np.empty(max_len)
    mm = np.empty(max_len)
    for j in range(blocks.shape[0]):
        b, lo, n = _block_at(block_ptr, blocks, j, reverse)
        total = 0.0
        for t in range(n):
            f = order[lo + n - 1 - t] if reverse else order[lo + t]
            total += _ray_inward(ga, f, r, u, belief, share_of, remaining, push, True, True, beliefs, g, q, d, mm)[1]
        part[b] = total


@njit(cache=True, nogil=True)
def _sweep_outward(ga, max_len, r, u, belief, part, order, block_ptr, blocks, reverse, push, share_of, remaining,
                   beliefs):
    """`_sweep_inward` pushing sensor -> end."""
    g = np.empty(max_len)
    q = np.empty(max_len)
    h = np.empty(max_len)
    d = np.empty(max_len)
    mm = np.empty(max_len)
    for j in range(blocks.shape[0]):
        b, lo, n = _block_at(block_ptr, blocks, j, reverse)
        total = 0.0
        for t in range(n):
            f = order[lo + n - 1 - t] if reverse else order[lo + t]
            total += _ray_outward(ga, f, r, u, belief, share_of, remaining, push, True, True, True, beliefs, g, q, h, d,
                                   mm)[1]
        part[b] = total


def sweep(blocks, ga, max_len, r, u, belief, reverse: bool, inward: bool, push, share_of, remaining,
          beliefs: bool = True) -> None:
    """One sweep over every ray on the blocks' workers (see `_sweep_inward`); beliefs: add the
    updated factors' min-marginals to belief (else belief is left as it is)."""
    plan = blocks.plan
    kernel = _sweep_inward if inward else _sweep_outward
    blocks.run(lambda bl: kernel(ga, max_len, r, u, belief, blocks.part, plan.order, plan.block_ptr, bl, reverse,
                                 push, share_of, remaining, beliefs), reverse)


@njit(cache=True)
def _sweep_traced(ga, max_len, r, u, belief, order, reverse, inward, push, share_of, remaining, trail):
    """The sweep in `order` on one thread, recording D after every factor update (debug, tiny
    graphs): trail (F + 1,), carried exactly from the change of the factor's minimum and of the
    touched min(0, u_k) (trail[0] = D before)."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    n_rays = ray_ptr.shape[0] - 1
    g = np.empty(max_len)
    q = np.empty(max_len)
    h = np.empty(max_len)
    d = np.empty(max_len)
    mm = np.empty(max_len)
    unused = np.zeros(1, dtype=np.int32)
    for t in range(n_rays):
        f = order[n_rays - 1 - t] if reverse else order[t]
        measure = (ga, f, r, u, belief, share_of, unused, push, False, False, False, False, g, q, h, d, mm)
        change = -_ray_outward(*measure)[0]
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            change -= min(u[ray_cells[e]], 0.0)
        if inward:
            _ray_inward(ga, f, r, u, belief, share_of, remaining, push, True, True, True, g, q, d, mm)
        else:
            _ray_outward(ga, f, r, u, belief, share_of, remaining, push, True, True, True, True, g, q, h, d, mm)
        change += _ray_outward(*measure)[0]
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            change += min(u[ray_cells[e]], 0.0)
        trail[t + 1] = trail[t] + change


@njit(cache=True, nogil=True)
def _bound_blocks(ga, max_len, r, u, belief, part, order, block_ptr, blocks):
    """The factor side of D(r) per block (part[b]) and, scattered into u and belief (zeroed by
    the caller), -sum_f r_fk and the sum of the factors' min-marginal differences at each cell."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    g = np.empty(max_len)
    q = np.empty(max_len)
    h = np.empty(max_len)
    d = np.empty(max_len)
    mm = np.empty(max_len)
    unused = np.zeros(1, dtype=np.int32)
    for j in range(blocks.shape[0]):
        b = blocks[j]
        total = 0.0
        for t in range(block_ptr[b], block_ptr[b + 1]):
            f = order[t]
            start = ray_ptr[f]
            total += _ray_outward(ga, f, r, u, belief, q, unused, q, False, False, False, False, g, q, h, d, mm)[0]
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


def _exact_bound(blocks: _Blocks, ga, max_len, r, u, belief) -> float:
    """D(r), with u = -sum_f r_fk recomputed in float64 (drift in the swept u is dropped), and belief
    (b) as a sweep that adds the beliefs leaves it."""
    u[:] = 0.0
    belief[:] = 0.0
    plan = blocks.plan
    blocks.run(lambda bl: _bound_blocks(ga, max_len, r, u, belief, blocks.part, plan.order, plan.block_ptr, bl))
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


def warm_reparam(graph, state: dict) -> np.ndarray:
    """(E,) float32 r for `graph` from an earlier run's state (its graph a prefix of this one)."""
    return warm_edge_values(graph, state, "reparam")


def solve(graph, model, options: SRMPOptions | None = None, stop: Stop | None = None, *,
          callback: Callback = None, init_state: dict | None = None, trail: list | None = None,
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
    threads: workers (default numba's thread count); the result is the same for every count.
    trail: debug (tiny graphs): if a list, each sweep appends an (F + 1,) array of D before
    and after every single factor update. The solver is deterministic.
    """
    options = SRMPOptions() if options is None else options
    omega, icm_passes = options.omega, options.icm_passes
    tracer = Tracer(stop, options, callback=callback)
    with Workers(threads) as workers:
        return _solve(graph, model, omega, icm_passes, tracer, init_state, trail, workers)


def _solve(graph, model, omega, icm_passes, tracer, init_state, trail, workers) -> Result:
    ga = graph_args(graph, model)
    max_len = max(1, int(max_ray_length(graph.ray_ptr)))
    n_cells, n_rays = graph.n_cells, graph.n_rays
    blocks = _Blocks(graph, workers)
    plan = blocks.plan
    r = warm_reparam(graph, init_state) if init_state else np.zeros(graph.n_edges, dtype=np.float32)
    u = np.zeros(n_cells, dtype=np.float64)
    belief = np.zeros(n_cells, dtype=np.float64)
    # A warm start's bound (which also sets u = -sum r); a cold start's r and u are 0.
    bound0 = _exact_bound(blocks, ga, max_len, r, u, belief) if init_state else -math.inf
    degree = graph.degree()  # edges through each cell: rays, since a ray crosses a cell once
    observed = degree > 0
    share_of = 1.0 / np.maximum(np.arange(int(degree.max(initial=0)) + 1, dtype=np.float64), 1.0)
    whole = np.ones_like(share_of)  # full absorption: every factor takes all of u_k
    remaining = np.empty(n_cells, dtype=np.int32)
    early, late = push_fractions(degree, 1.0), push_fractions(degree, omega)
    polisher = _Polisher(graph, ga, blocks, degree)
    labels = np.zeros(n_cells, dtype=np.uint8)
    best_labels = np.zeros(n_cells, dtype=np.uint8)
    best_energy = math.inf
    if init_state and np.shape(init_state.get("labels")) == (n_cells,):
        best_labels[:] = init_state["labels"]
        best_energy = polisher.polish(best_labels, icm_passes)
    best_bound = bound0
    warm = bool(init_state)
    sweep_seconds: list[float] = []
    sweep_wall: list[float] = []
    bounds: list[float] = []
    iteration = 0
    next_polish, interval, polishes = 1, 1, 0
    started = 0.0  # elapsed wall-clock seconds when the current iteration started
    while True:
        # every run, cold or warm, opens with sweeps of full absorption (see the module docstring)
        reverse = iteration % 2 == 1
        shared = iteration >= _FULL_SWEEPS
        inward = reverse or not shared
        if iteration and iteration % _RESYNC_SWEEPS == 0:
            _exact_bound(blocks, ga, max_len, r, u, belief)  # u = -sum r again: float64 drift dropped
        remaining[:] = degree
        belief[:] = 0.0
        push = early if iteration < _EARLY_SWEEPS else late
        shares = share_of if shared else whole
        t0, w0 = time.process_time(), time.perf_counter()
        if trail is not None:
            steps = np.zeros(n_rays + 1)
            steps[0] = _exact_bound(blocks, ga, max_len, r, u, belief)
            belief[:] = 0.0
            # a copy of the sweep run one ray at a time, measuring D after each; the real sweep follows
            rc, uc, bc, rem = r.copy(), u.copy(), belief.copy(), remaining.copy()
            _sweep_traced(ga, max_len, rc, uc, bc, plan.order, reverse, inward, push, shares, rem, steps)
            trail.append(steps)
        # the beliefs cost a third pass over each ray: only for a sweep that is decoded, or that the
        # time budget will likely end, judged by the last iteration's time, decoding included (if it
        # ends on another, its beliefs are recomputed from r below)
        started, last_started = tracer.elapsed(), started
        with_beliefs = iteration + 1 >= min(next_polish, tracer.max_iters) or (
            iteration > 0 and 2 * started - last_started >= tracer.max_seconds)
        sweep(blocks, ga, max_len, r, u, belief, reverse, inward, push, shares, remaining, with_beliefs)
        bound = blocks.factor_total() + unary_term(u)
        belief += u
        sweep_seconds.append(time.process_time() - t0)  # CPU of every worker
        sweep_wall.append(time.perf_counter() - w0)
        iteration += 1
        bounds.append(bound)
        best_bound = max(best_bound, bound)
        # decode and polish when due: after every sweep while that finds better labels, then at
        # doubling intervals (up to _MAX_POLISH_INTERVAL sweeps), and after the last sweep
        if iteration >= next_polish or tracer.out_of_budget(iteration):
            if not with_beliefs:
                _exact_bound(blocks, ga, max_len, r, u, belief)
            np.logical_and(observed, belief < 0.0, out=labels.view(np.bool_))
            e = polisher.polish(labels, icm_passes)
            polishes += 1
            interval = 1 if e < best_energy else min(2 * interval, _MAX_POLISH_INTERVAL)
            next_polish = iteration + interval
            if e < best_energy:
                best_energy = e
                best_labels[:] = labels
        if not tracer.record(iteration, best_energy, best_bound):
            break
    state = {"reparam": r, "unary": u, "labels": best_labels.copy(), **edge_signature(graph)}
    edges_per_s = [graph.n_edges / s for s in sweep_seconds if s > 0]
    info = {"sweeps": iteration, "stopped_by": tracer.stopped_by, "omega": omega, "icm_passes": icm_passes,
            "warm_start": warm, "threads": workers.threads, "strip_width": plan.width,
            "initial_bound": bound0 if warm else None, "bounds": bounds, "sweep_seconds": sweep_seconds,
            "sweep_wall_seconds": sweep_wall, "polishes": polishes,
            "edges_per_second_median": float(np.median(edges_per_s)) if edges_per_s else math.nan}
    return Result(method="srmp", labels=best_labels, energy=float(best_energy), bound=best_bound,
                  trace=tracer.array(), info=info, state=state)
