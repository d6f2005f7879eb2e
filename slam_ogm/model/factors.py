"""Per-ray energies of the forward model, shared by every forward-model solver.

A ray f owns edges ray_ptr[f]:ray_ptr[f+1]; `ray_energies` writes its first-hit table
g_f(0..n-1) into a scratch buffer and returns A_f (see model/sensor.py). Everything else,
in messages.py and in the solvers, works from (g, A) and is O(n) per ray:

  labels_energy, first_hit_energy           theta of a labelling (tables.energy: of a whole map)
  model_energies                            g and A of one ray under PCSM, GSM or the beam model
  RayArgs                                   the graph and model as the one argument of every kernel
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ..core.errors import UserError
from .sensor import (
    BEAM,
    GSM,
    P_B_CELL2,
    P_B_CHORD,
    P_B_CHORD_MIN,
    P_B_FLOOR2,
    P_B_HALF_DIAG,
    P_B_HIT,
    P_B_LAMBDA,
    P_B_MAX,
    P_B_MISS_FREE,
    P_B_MISS_OCC,
    P_B_OFFSET,
    P_B_PASS,
    P_B_RANDD,
    P_B_SHAPE,
    P_B_SHORT,
    P_B_SIGMA0,
    P_B_SIGMA1,
    P_B_SIGMA_ZMAX,
    P_B_ZMAX,
    P_GSM_FREE,
    P_HIT_FREE,
    P_HIT_LAST,
    P_INV2VAR,
    P_KIND,
    P_LOGNORM,
    P_MISS_FREE,
    P_OTHER,
    PCSM,
)


@njit(cache=True)
def max_ray_length(ray_ptr):
    best = 0
    for f in range(ray_ptr.shape[0] - 1):
        n = ray_ptr[f + 1] - ray_ptr[f]
        if n > best:
            best = n
    return best


class RayArgs(NamedTuple):
    """The one argument every solver kernel takes for the graph and the model (`ga`): numba reads
    its fields by name, and one tuple type means one compiled specialisation per kernel."""

    params: np.ndarray      # SensorModel.params()
    ray_ptr: np.ndarray     # RayGraph's CSR arrays (see graph/raygraph.py)
    ray_cells: np.ndarray
    hit: np.ndarray
    ray_range: np.ndarray
    ray_dist: np.ndarray
    dist_scale: float
    ray_chord: np.ndarray
    table: np.ndarray       # (E,) float32 every edge's g_f(m), stored (`graph_args`), or empty: computed
    table_free: np.ndarray  # (F,) float32 every ray's A_f, beside it


def check_traced_for(graph, model) -> None:
    """A graph traced past the readings holds cells behind them that only the chord shape's hit term reads:
    the paper's models would take the last one for the reading's (PCSM's "all free but the last"), the normal
    shape would see a wall behind a reading as one before it. Refuse those. (The chord shape takes any graph:
    on one whose rays end at their readings it is the same model with fewer cells in each factor.)"""
    if graph.past_readings and not (model.kind == "beam" and model.hit_shape == "chord"):
        raise ValueError(f"the ray graph was traced {graph.overshoot[0]:.4g} + {graph.overshoot[1]:.4g} r m past its "
                         f"readings, which the {model.kind} model ({model.hit_shape} hit) cannot read: trace it with "
                         f"overshoot=model.overshoot()")


# ----------------------------------------------------------------------------------------------
# Allocation-free energy of a labelling
# ----------------------------------------------------------------------------------------------

_BEAM_CUT = 8.0  # beyond 8 sigma the hit density is below 1e-14 of its peak: left out


@njit(cache=True)
def _beam_far(params):
    """(shift, width^2) of BEAM's test for a cell far before a hit ray's reading: the chord shape's cell
    may reach half a diagonal past its middle, and its width has no cell term."""
    if params[P_B_SHAPE] != 0.0:
        return params[P_B_HALF_DIAG], params[P_B_FLOOR2]
    return 0.0, params[P_B_CELL2]


@njit(cache=True)
def _beam_far_before(params, z, d):
    """True when a cell whose chord has its middle at d lies more than _BEAM_CUT sigmas before the reading z
    of a hit ray: there BEAM's energy is the constant P_B_PASS (`constant_prefix` makes the same test)."""
    shift, c2 = _beam_far(params)
    lin = params[P_B_SIGMA0] + params[P_B_SIGMA1] * z
    e = z - d - shift
    return e > 0.0 and e * e >= _BEAM_CUT * _BEAM_CUT * (lin * lin + c2)


@njit(cache=True)  # a call, not inlined: compiled once, not into every kernel (3 s of a cold start); the
def _beam_theta(params, hit, z, d, chord, at_end):  # solvers read its values from tables on large graphs
    """BEAM's energy (model/sensor.py) of a ray whose first occupied cell has its chord's middle at d and
    `chord` units of chord (or none: at_end).

    Far before the end (beyond _BEAM_CUT sigmas) the energy is a constant and costs one compare;
    erfc and log are paid only for the few cells near the end.
    """
    if hit:
        if at_end:
            s = params[P_B_SIGMA_ZMAX]
            u = (z - params[P_B_ZMAX]) / s
            p = params[P_B_SHORT] * np.exp(-params[P_B_LAMBDA] * z) + params[P_B_RANDD]
            if abs(u) < _BEAM_CUT:
                p += params[P_B_MAX] * np.exp(-0.5 * u * u) / (2.5066282746310002 * s)
            return params[P_B_OFFSET] - np.log(p)
        if _beam_far_before(params, z, d):  # only a random reading explains it
            return params[P_B_PASS]
        lin = params[P_B_SIGMA0] + params[P_B_SIGMA1] * z
        p = params[P_B_RANDD]
        if params[P_B_SHAPE] != 0.0:
            half = 0.5 * chord * params[P_B_CHORD]
            a = d - half
            if z < a:
                p += params[P_B_SHORT] * np.exp(-params[P_B_LAMBDA] * z)
            # the chord's uniform blurred by the noise: (Phi((z - a) / s) - Phi((z - b) / s)) / (b - a)
            s = np.sqrt(2.0 * (lin * lin + params[P_B_FLOOR2]))
            inside = 0.5 * (math.erfc((a - z) / s) - math.erfc((d + half - z) / s))
            p += params[P_B_HIT] * inside / max(2.0 * half, params[P_B_CHORD_MIN])
            return params[P_B_OFFSET] - np.log(p)
        s2 = lin * lin + params[P_B_CELL2]
        e = z - d
        if e < 0.0:
            p += params[P_B_SHORT] * np.exp(-params[P_B_LAMBDA] * z)
        if e * e < _BEAM_CUT * _BEAM_CUT * s2:
            p += params[P_B_HIT] * 0.3989422804014327 * np.exp(-0.5 * e * e / s2) / np.sqrt(s2)
        return params[P_B_OFFSET] - np.log(p)
    if at_end:
        return params[P_B_MISS_FREE]
    lin = params[P_B_SIGMA0] + params[P_B_SIGMA1] * d
    s2 = lin * lin + params[P_B_CELL2]
    e = params[P_B_ZMAX] - d
    if e > 0.0 and e * e >= _BEAM_CUT * _BEAM_CUT * s2:
        return params[P_B_MISS_OCC]
    # a hit at d read at or past z_max: the normal upper tail Q(v) = erfc(v / sqrt 2) / 2
    return params[P_B_OFFSET] - np.log(params[P_B_MAX] + params[P_B_HIT] * 0.5 * math.erfc(e / np.sqrt(2.0 * s2)))


@njit(cache=True, inline="always")
def theta_first_hit(params, hit, z, dist, chord, dist_scale, n, m):
    """theta_f from values at hand: the ray's return flag `hit`, range `z` and length `n`, and
    `dist` (fixed point) and `chord` (raygraph's units) of its m-th edge, read only by GSM and BEAM
    when m < n. The one place that turns a first-occupied position into an energy; `ray_energies`
    fills a whole table of it.
    """
    if params[P_KIND] == BEAM:
        return _beam_theta(params, hit, z, dist * dist_scale, chord, m == n)
    if params[P_KIND] == GSM:
        if m == n:
            return params[P_GSM_FREE] if hit else params[P_LOGNORM]
        d = dist * dist_scale - z
        return d * d * params[P_INV2VAR] + params[P_LOGNORM]
    if m == n:
        return params[P_HIT_FREE] if hit else params[P_MISS_FREE]
    if hit and m == n - 1:
        return params[P_HIT_LAST]
    return params[P_OTHER]


# theta_first_hit as a called function, for a term needed once a ray (where a call costs nothing): a
# kernel that inlines ray_energies then compiles one copy of theta, its per-cell loop's, not two.
theta_first_hit_called = njit(cache=True, nogil=True)(theta_first_hit.py_func)


@njit(cache=True, inline="always")
def first_hit_energy(ga, f, m):
    """theta_f when the first occupied cell of ray f is the m-th (m = n: all free), in O(1)."""
    start = ga.ray_ptr[f]
    n = ga.ray_ptr[f + 1] - start
    e = start + m if m < n else start
    return theta_first_hit(ga.params, ga.hit[f], ga.ray_range[f], ga.ray_dist[e], ga.ray_chord[e], ga.dist_scale, n, m)


# first_hit_energy as a called function, for kernels that need one ray's theta now and then: inlined
# at every call site, theta would be compiled once per site.
first_hit_energy_called = njit(cache=True, nogil=True)(first_hit_energy.py_func)


@njit(cache=True, inline="always")
def labelled_energy(ga, f, first):
    """theta_f when its first occupied cell is the `first`-th, as `ray_energies` gives it: from the stored
    tables where there are some (so that a sum over rays mixes no two precisions), else computed."""
    if ga.table.shape[0] > 0:
        start = ga.ray_ptr[f]
        return np.float64(ga.table[start + first]) if first < ga.ray_ptr[f + 1] - start \
            else np.float64(ga.table_free[f])
    return first_hit_energy_called(ga, f, first)


@njit(cache=True, inline="always")
def constant_prefix(params, hit, z, ray_dist, start, n, dist_scale, g):
    """Fill g[0:m0] for the leading cells whose theta is a constant of the ray, and return m0.

    Most of a ray's cells lie far before its end, where the beam model's theta_first_hit is one
    constant (its pass or miss-occupied energy). This loop is `theta_first_hit`'s own tests on
    local scalars (g and params are both float64 arrays, so numba must otherwise reload params
    and re-dispatch on the kind at every cell): the values are bit for bit the same.
    """
    kind = params[P_KIND]
    if kind == BEAM:
        cut2 = _BEAM_CUT * _BEAM_CUT
        if hit:
            shift, c2 = _beam_far(params)
            lin = params[P_B_SIGMA0] + params[P_B_SIGMA1] * z
            far = cut2 * (lin * lin + c2)
            value = params[P_B_PASS]
            for m in range(n):
                e = z - ray_dist[start + m] * dist_scale - shift
                if not (e > 0.0 and e * e >= far):
                    return m
                g[m] = value
            return n
        zmax, s0, s1, c2 = params[P_B_ZMAX], params[P_B_SIGMA0], params[P_B_SIGMA1], params[P_B_CELL2]
        value = params[P_B_MISS_OCC]
        for m in range(n):
            d = ray_dist[start + m] * dist_scale
            lin = s0 + s1 * d
            e = zmax - d
            if not (e > 0.0 and e * e >= cut2 * (lin * lin + c2)):
                return m
            g[m] = value
        return n
    return 0  # GSM: no constant stretch (PCSM is all constants: `_pcsm_energies`)


@njit(cache=True, inline="always")
def ray_energies(ga, f, g):
    """Fill g[0:n] (float64) with the energy of "first occupied cell is the m-th" and return A_f (all
    free): from the stored tables where `graph_args` made them, else computed."""
    if ga.table.shape[0] > 0:
        start = ga.ray_ptr[f]
        for m in range(ga.ray_ptr[f + 1] - start):
            g[m] = ga.table[start + m]
        return np.float64(ga.table_free[f])
    return computed_energies(ga, f, g)


@njit(cache=True, inline="always")
def computed_energies(ga, f, g):
    """`ray_energies` computed from the model. PCSM's three constants are written here; the GSM and
    beam model are a call, once a ray: inlined into every kernel that reads ray energies, their code
    was compiled once per kernel, a second or more each, most of a cold first run."""
    params, ray_ptr, _, hit, ray_range, ray_dist, dist_scale, ray_chord, _, _ = ga
    start = ray_ptr[f]
    n = ray_ptr[f + 1] - start
    if params[P_KIND] == PCSM:
        return _pcsm_energies(params, hit[f], n, g)
    return model_energies(params, hit[f], ray_range[f], ray_dist, ray_chord, start, n, dist_scale, g)


@njit(cache=True, inline="always")
def _pcsm_energies(params, hit, n, g):
    """PCSM's g[0:n] and A_f: e_other everywhere, a hit ray's last cell e_hit_last (theta's own patterns)."""
    value = params[P_OTHER]
    for m in range(n):
        g[m] = value
    if hit and n > 0:
        g[n - 1] = params[P_HIT_LAST]
    return params[P_HIT_FREE] if hit else params[P_MISS_FREE]


@njit(cache=True, nogil=True)
def model_energies(params, h, z, ray_dist, ray_chord, start, n, dist_scale, g):
    """g[0:n] and A_f of a ray at edges start:start+n whose return flag is h and range z (GSM and beam;
    PCSM: `_pcsm_energies`). The per-cell loop keeps theta inlined: a call there costs 2.5x."""
    m0 = constant_prefix(params, h, z, ray_dist, start, n, dist_scale, g)
    for m in range(m0, n):
        g[m] = theta_first_hit(params, h, z, ray_dist[start + m], ray_chord[start + m], dist_scale, n, m)
    return theta_first_hit_called(params, h, z, ray_dist[start], ray_chord[start], dist_scale, n, n)


@njit(cache=True, inline="always")
def first_occupied(ray_cells, start, n, labels):
    """Position of the first cell of the ray at edges start:start+n that `labels` marks occupied (n: none)."""
    for k in range(n):
        if labels[ray_cells[start + k]] != 0:
            return k
    return n


@njit(cache=True, parallel=True)
def flip_energy_edges(ga, max_len, blocks, labels, out):
    """out[e] = theta_f with edge e's cell occupied less theta_f with it free, every other cell as `labels`
    has it (out: (E,), ray blocks on every core): a cell's conditional energy difference is the sum over its
    edges (what one MH proposal computes, cell by cell). Only cells up to the first occupied one matter: before
    it, occupied would make that cell the first hit; at it, free hands the hit to the next occupied cell."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    for b in prange(blocks.shape[0] - 1):
        g = np.empty(max_len)
        for f in range(blocks[b], blocks[b + 1]):
            start = ray_ptr[f]
            n = ray_ptr[f + 1] - start
            a = ray_energies(ga, f, g)
            m = first_occupied(ray_cells, start, n, labels)
            now = g[m] if m < n else a
            for k in range(m):
                out[start + k] = g[k] - now
            if m < n:
                after = m + 1 + first_occupied(ray_cells, start + m + 1, n - m - 1, labels)
                out[start + m] = now - (g[after] if after < n else a)
                for k in range(m + 1, n):
                    out[start + k] = 0.0


@njit(cache=True)
def labels_energy(ga, labels):
    """sum_f theta_f(labels): each ray is walked only up to its first occupied cell, nothing is allocated."""
    ray_ptr, ray_cells = ga.ray_ptr, ga.ray_cells
    total = 0.0
    for f in range(ray_ptr.shape[0] - 1):
        start = ray_ptr[f]
        total += first_hit_energy(ga, f, first_occupied(ray_cells, start, ray_ptr[f + 1] - start, labels))
    return total


# ----------------------------------------------------------------------------------------------
# One ray against per-cell unary terms
#
# Every kernel below sees one ray as (g[0:n], A) and unary differences d[0:n]: the cost of
# x_k = 1 minus the cost of x_k = 0. A labelling whose first occupied cell is m costs
#     g[m] + d[m] + sum_{j>m} d[j] x[j]     (cells before m are free and cost 0),
# or A when all cells are free. The cells after the first hit are unconstrained, which is
# what makes every quantity an O(n) scan: relative to letting every cell take its own best
# value, forcing cell j free costs off(d_j) and making it the hit costs on(d_j), where
#     max-product:  on(d) = max(d, 0),        off(d) = max(-d, 0),   "+" of options = min
#     sum-product:  on(d) = log(1 + e^d),     off(d) = log(1 + e^-d), "+" of options = softmin
# (softmin(a, b) = -log(e^-a + e^-b)); on(d) - off(d) = d in both semirings. Two scans:
#     R[k]   = best over first hits m >= k (or none) of the cells k.., cells < k forced free:
#              R[n] = A,   R[k] = plus(g[k] + on(d_k), off(d_k) + R[k+1])
#     Q[k]   = best over first hits m < k, relative to forcing cells < k free:
#              Q[0] = +inf,   Q[k+1] = plus(Q[k], g[k] + on(d_k)) - off(d_k)
# give the factor's leave-one-out message to cell k (its own d_k left out):
#     M_k(1) = plus(Q[k], g[k]),   M_k(0) = plus(Q[k], R[k+1]),   message = M_k(1) - M_k(0),
# and the min-marginal difference with d_k included is exactly that message + d_k.
# Everything is float64 in energies (log domain), so energies like 1/900/1000 never underflow.
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# Per-edge solver state that survives a change of graph (warm starts)
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EdgeSignature:
    """What identifies a graph's first rays, for a warm start on a graph that extends them: how many rays
    and edges they are, and a CRC of their cell lists' hashes."""

    n_rays: int
    n_edges: int
    edge_crc: int


def edge_signature(graph, n_rays: int | None = None) -> EdgeSignature:
    """The signature of the first `n_rays` rays of `graph` (all by default), from the cell lists' hashes
    (RayGraph.ray_hashes: a splice signs its graph at the cost of its new rays)."""
    f = graph.n_rays if n_rays is None else n_rays
    e = int(graph.ray_ptr[f])
    whole = f == graph.n_rays
    crc = graph._edge_crc if whole else None
    if crc is None:
        crc = zlib.crc32(memoryview(graph.ray_hashes()[:f]))
        if whole:
            graph._edge_crc = crc  # its cells stay (but an OnlineMapper's graph only until its next update)
    return EdgeSignature(n_rays=f, n_edges=e, edge_crc=crc)


def warm_edge_values(graph, values, signature: EdgeSignature | None, *, name: str = "edge values",
                     in_place: bool = False) -> np.ndarray:
    """(E,) float32 copy of `values`, one per edge of an earlier graph signed `signature`, for `graph`: zero
    on the edges the earlier graph did not have.

    The earlier graph must be this graph or a prefix of it: the same first rays (same cells, same order),
    new rays only appended (e.g. more scans). With in_place the caller hands its array over: when it is
    already this graph's float32 edge array it is returned itself, to be overwritten (no edge-sized copy;
    `OnlineMapper`'s updates). `name` names the values in errors.
    """
    values = np.asarray(values, dtype=np.float32).reshape(-1)
    if signature is None:
        raise UserError(f"init_state's {name} come without the signature of their graph (edge_signature)")
    f0 = signature.n_rays
    e0 = values.shape[0]
    if not (0 <= f0 <= graph.n_rays) or int(graph.ray_ptr[f0]) != e0 or signature.n_edges != e0:
        raise UserError(f"init_state's {name} hold {e0} edges of {f0} rays: not a prefix of this graph "
                        f"({graph.n_edges} edges, {graph.n_rays} rays)")
    if edge_signature(graph, f0).edge_crc != signature.edge_crc:
        raise UserError(f"init_state's {name} come from a graph whose first {f0} rays cross other cells than "
                        f"this graph's")
    if in_place and e0 == graph.n_edges and values.flags.c_contiguous:
        return values
    out = np.zeros(graph.n_edges, dtype=np.float32)
    out[:e0] = values
    return out


# ----------------------------------------------------------------------------------------------
# Ties: cells no ray can see
# ----------------------------------------------------------------------------------------------


