"""Per-ray factor kernels shared by every forward-model solver.

A ray f owns edges ray_ptr[f]:ray_ptr[f+1]; `ray_energies` writes its first-hit table
g_f(0..n-1) into a scratch buffer and returns A_f (see models.py). Everything else
in this module, and in the solvers, works from (g, A) and is O(n) per ray:

  energy, labels_energy, first_hit_energy   theta of a labelling
  ray_min_marginals                         max-product messages / min-marginals (BP, DD, TRW-S)
  ray_sum_messages                          sum-product messages in the log domain (BP)
  ray_slave_min                             exact slave minimum and argmin (DD)
  ray_slave_min_marginals                   both of the last two in one pass (DD's weighted primal)

The per-ray kernels read a ray's unaries from a local buffer d and write a local buffer
out, so each solver gathers and scatters its own per-edge state around them.
"""

from __future__ import annotations

import math
import zlib
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from ..core.errors import UserError
from ..core.workspace import empty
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


def energy(graph, model, labels: np.ndarray) -> float:
    """Forward-model energy sum_f theta_f(x_f) of a labelling (N,) of the grid's cells."""
    labels = np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1)
    if labels.shape[0] != graph.n_cells:
        raise ValueError(f"labels have {labels.shape[0]} cells, the graph has {graph.n_cells}")
    return float(labels_energy(graph_args(graph, model, tables=False), labels))  # reads no table


class RayArgs(NamedTuple):
    """The one argument every solver kernel takes for the graph and the model (`ga`): numba reads
    its fields by name, and one tuple type means one compiled specialisation per kernel."""

    params: np.ndarray      # SensorModel.params()
    ray_ptr: np.ndarray     # RayGraph's CSR arrays (see raytrace.py)
    ray_cells: np.ndarray
    hit: np.ndarray
    ray_range: np.ndarray
    ray_dist: np.ndarray
    dist_scale: float
    ray_chord: np.ndarray
    table: np.ndarray       # (E,) float32 every edge's g_f(m), stored (`graph_args`), or empty: computed
    table_free: np.ndarray  # (F,) float32 every ray's A_f, beside it


# The GSM's and beam model's per-cell energies cost exp and log near each ray's end, every sweep of every
# solver (beam BP-max 1.49x, SRMP 1.45x, DD 1.57x PCSM's iteration on the built-in cave, one thread); on
# graphs of at least TABLE_MIN_EDGES edges they are computed once and stored as float32 (4 bytes an
# edge), within TABLE_MAX_BYTES: up to about 390 M edges, so that a 600 M-edge DD run (24.5 bytes an edge
# with the graph's 11) stays within 16 GB. PCSM's are constants, and stay computed. Smaller graphs (the
# oracle tests' among them) keep the exact float64 path.
TABLE_MIN_EDGES = 2_000_000
TABLE_MAX_BYTES = 3 * 2**29


def graph_args(graph, model, *, tables: bool | None = None, workspace=None) -> RayArgs:
    """The kernels' argument `ga` for `graph` under `model`; `tables`: store the ray energies (default:
    GSM and BEAM on graphs of TABLE_MIN_EDGES edges or more, within TABLE_MAX_BYTES, or where the graph
    has them already: a spliced graph carries its rays' tables, online/splice.py), in `workspace`'s
    buffers "tables:*" when one is given (for a graph that is done with before the next is)."""
    check_traced_for(graph, model)
    params = model.params(graph.max_range, graph.grid.resolution)
    ga = RayArgs(params, graph.ray_ptr, graph.ray_cells, graph.hit, graph.ray_range, graph.ray_dist,
                 float(graph.dist_scale), graph.ray_chord, _NO_TABLE, _NO_TABLE)
    key = params.tobytes()
    cache = graph.__dict__.setdefault("_energy_tables", {})
    if tables is None:
        tables = key in cache or tables_pay(graph, model)
    if not tables:
        return ga
    if key not in cache:
        cache.clear()  # one model's tables at a time: a graph is solved under one model
        table = empty(workspace, "tables:edges", graph.n_edges, np.float32)
        free = empty(workspace, "tables:rays", graph.n_rays, np.float32)
        _fill_tables(ga, max_ray_length(graph.ray_ptr), table, free)
        cache[key] = (table, free)
    return ga._replace(table=cache[key][0], table_free=cache[key][1])


_NO_TABLE = np.zeros(0, dtype=np.float32)


def reserve_tables(workspace, n_rays: int, n_edges: int) -> None:
    """Room in `workspace` for the tables `graph_args` makes there for a graph of n_rays rays, n_edges edges."""
    workspace.reserve("tables:edges", n_edges, np.float32)
    workspace.reserve("tables:rays", n_rays, np.float32)


def tables_pay(graph, model) -> bool:
    """Whether `graph_args` stores the ray energies of `graph` under `model` by default: GSM and BEAM (PCSM's
    are three constants) on graphs of TABLE_MIN_EDGES edges or more, within TABLE_MAX_BYTES."""
    return (model.kind != "pcsm" and graph.n_edges >= TABLE_MIN_EDGES
            and 4 * (graph.n_edges + graph.n_rays) <= TABLE_MAX_BYTES)


def has_tables(graph, model) -> bool:
    """Whether `graph` holds its ray energies under `model` (graph_args would read them, not fill them)."""
    return model.params(graph.max_range, graph.grid.resolution).tobytes() in graph.__dict__.get("_energy_tables", {})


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
    """BEAM's energy (models.py) of a ray whose first occupied cell has its chord's middle at d and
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
    `dist` (fixed point) and `chord` (raytrace's units) of its m-th edge, read only by GSM and BEAM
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


_TABLE_BLOCK = 4096  # rays a thread fills between two looks at the work queue


@njit(cache=True, parallel=True)
def _fill_tables(ga, max_len, table, free):
    """Every ray's computed energies into its slice of `table` and its A_f into `free` (rays apart: the
    same values on any thread count). Through a float64 buffer: `model_energies` then has one
    specialisation, the solvers'."""
    n_rays = ga.ray_ptr.shape[0] - 1
    for b in prange((n_rays + _TABLE_BLOCK - 1) // _TABLE_BLOCK):
        g = np.empty(max_len)
        for f in range(b * _TABLE_BLOCK, min(n_rays, (b + 1) * _TABLE_BLOCK)):
            start = ga.ray_ptr[f]
            free[f] = computed_energies(ga, f, g)
            for m in range(ga.ray_ptr[f + 1] - start):
                table[start + m] = g[m]


@njit(cache=True, inline="always")
def first_occupied(ray_cells, start, n, labels):
    """Position of the first cell of the ray at edges start:start+n that `labels` marks occupied (n: none)."""
    for k in range(n):
        if labels[ray_cells[start + k]] != 0:
            return k
    return n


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

_FAR = 1e300          # +inf for the scans, kept finite so that no inf - inf can appear
_SOFT_CUTOFF = 36.0   # log1p(exp(-36)) = 2.3e-16: below float64 resolution of the terms it corrects


@njit(cache=True, inline="always")
def softmin(a, b):
    """-log(exp(-a) + exp(-b)), stable for any magnitudes."""
    lo = min(a, b)
    gap = abs(a - b)
    if gap < _SOFT_CUTOFF:  # beyond it the correction is below float64 resolution
        lo -= np.log1p(np.exp(-gap))
    return lo


@njit(cache=True, inline="always")
def softplus(x):
    """log(1 + exp(x)), stable for any magnitude."""
    out = max(x, 0.0)
    ax = abs(x)
    if ax < _SOFT_CUTOFF:
        out += np.log1p(np.exp(-ax))
    return out


@njit(cache=True, inline="always")
def _ray_messages(g, a, d, n, soft, include_own, out, work, want_argmin, x):
    """Shared body of the message kernels (soft and want_argmin are constants after inlining).

    Written with c_m = P_m + g[m] + on(d_m), the cost of first hit m on top of every cell at
    its own best (P_m = sum_{j<m} off(d_j), c_n = P_n + A), so that Q[k] = min_{m<k} c_m - P_k
    and R[k] = min_{m>=k} c_m - P_k: each scan then carries only a running (soft)min, not an
    add-then-min chain, which halves its latency. With want_argmin (max-product only) x[0:n]
    receives the minimising labelling, chosen exactly as `ray_slave_min` chooses it;
    otherwise x is never touched.
    """
    c = work[: n + 1]
    p = work[n + 1: 2 * n + 2]
    run = 0.0
    best = _FAR
    arg = n
    for k in range(n):
        dk = d[k]
        if soft:
            off = softplus(-dk)
            ck = run + g[k] + off + dk  # on(d) = off(d) + d
        else:
            off = max(-dk, 0.0)
            ck = run + g[k] + max(dk, 0.0)  # rounded as in ray_slave_min, so that ties break alike
        c[k] = ck
        p[k] = run
        out[k] = best  # min over first hits before k, parked for the backward scan
        if want_argmin and ck < best:
            arg = k
        best = softmin(best, ck) if soft else min(best, ck)
        run += off
    c[n] = run + a
    p[n] = run
    if want_argmin and c[n] < best:
        arg = n
    s = c[n]
    for k in range(n - 1, -1, -1):
        q = out[k] - p[k]
        gk = g[k]
        rk = s - p[k + 1]
        if soft:
            if q - max(gk, rk) > _SOFT_CUTOFF:  # the usual case: hits before k are out of the running
                msg = gk - rk
            else:
                msg = softmin(q, gk) - softmin(q, rk)
            s = softmin(s, c[k])
        else:
            msg = min(q, gk) - min(q, rk)
            s = min(s, c[k])
        out[k] = msg + d[k] if include_own else msg
        if want_argmin:
            x[k] = 1 if k == arg or (k > arg and d[k] < 0.0) else 0
    return s - run


@njit(cache=True)
def ray_min_marginals(g, a, d, n, include_own, out, work):
    """Max-product (min-sum) messages of one ray factor, O(n).

    out[k] = M_k(1) - M_k(0) with M_k(v) = min over labellings with x_k = v of
    theta(x) + sum_{j != k} d_j x_j: the factor-to-cell message of max-product BP given
    the cells' incoming d. With include_own, d_k is counted too (out[k] grows by d_k):
    the min-marginal difference of the reparametrised factor, as DD and TRW-S want it.
    work is scratch of at least 2n + 2 entries. Returns min_x theta(x) + sum_j d_j x_j.
    """
    return _ray_messages(g, a, d, n, False, include_own, out, work, False, out)


@njit(cache=True)
def ray_sum_messages(g, a, d, n, include_own, out, work):
    """Sum-product messages of one ray factor in the log domain, O(n) (paper eq. 32-33, first-hit form).

    d_j = log mu_j(0) - log mu_j(1) is cell j's incoming message as an energy difference;
    out[k] = -log sum_{x: x_k=1} exp(-theta(x) - sum_{j != k} d_j x_j) minus the same for x_k = 0,
    the factor-to-cell message as an energy difference (include_own adds d_k: the log-odds
    of the factor's belief about x_k). work is scratch of 2n + 2 entries.
    Returns the free energy -log sum_x exp(-theta(x) - sum_j d_j x_j).
    """
    return _ray_messages(g, a, d, n, True, include_own, out, work, False, out)


@njit(cache=True)
def ray_slave_min_marginals(g, a, d, n, x, out, work):
    """`ray_slave_min` and `ray_min_marginals` (own d included) of one ray in a single pair of scans.

    x[0:n] receives the argmin labelling (the same one `ray_slave_min` returns), out[0:n] the
    min-marginal differences of theta + d.x; work is scratch of 2n + 2. Returns the minimum.
    """
    return _ray_messages(g, a, d, n, False, True, out, work, True, x)


@njit(cache=True)
def ray_slave_min(g, a, d, n, x):
    """min over x of theta(x) + sum_k d_k x_k and its argmin, written to x[0:n] (uint8), O(n).

    This is the DD slave of paper eq. 23 solved exactly. Sec. VI-D minimises the
    "otherwise" pattern of PCSM by an n-best search that excludes the explicit patterns;
    in the first-hit form every labelling has exactly one first occupied position m, so
    trying each m (cells before it free, the m-th occupied, the rest at their own best)
    plus the all-free case is that exclusion done exactly. Ties go to the nearest hit,
    and a cell after the hit with d = 0 stays free.
    """
    lead = 0.0  # cost of keeping cells 0..k-1 free, relative to their own best values
    base = 0.0  # sum_j min(d_j, 0): every cell at its own best
    best = _FAR
    arg = n
    for k in range(n):
        dk = d[k]
        c = lead + g[k] + max(dk, 0.0)
        if c < best:
            best = c
            arg = k
        if dk < 0.0:
            lead -= dk
            base += dk
    if lead + a < best:
        best = lead + a
        arg = n
    for k in range(n):
        if k < arg:
            x[k] = 0
        elif k == arg:
            x[k] = 1
        else:
            x[k] = 1 if d[k] < 0.0 else 0
    return base + best


# ----------------------------------------------------------------------------------------------
# Per-edge solver state that survives a change of graph (warm starts)
# ----------------------------------------------------------------------------------------------

def edge_signature(graph, n_rays: int | None = None) -> dict:
    """What identifies the first `n_rays` rays of `graph`: counts and a CRC of their cell lists' hashes
    (RayGraph.ray_hashes: a splice signs its graph at the cost of its new rays)."""
    f = graph.n_rays if n_rays is None else n_rays
    e = int(graph.ray_ptr[f])
    whole = f == graph.n_rays
    crc = graph._edge_crc if whole else None
    if crc is None:
        crc = zlib.crc32(memoryview(graph.ray_hashes()[:f]))
        if whole:
            graph._edge_crc = crc  # its cells stay (but an OnlineMapper's graph only until its next update)
    return {"n_rays": f, "n_edges": e, "edge_crc": crc}


def warm_edge_values(graph, state: dict, key: str) -> np.ndarray:
    """(E,) float32 copy of state[key] for `graph`, zero on the edges the earlier graph did not have.

    The earlier run's graph must be this graph or a prefix of it: the same first rays
    (same cells, same order), new rays only appended (e.g. more scans). That is checked
    through the signature `edge_signature` stored in the state. With state["in_place"] the
    caller hands its array over: when it is already this graph's float32 edge array it is
    returned itself, to be overwritten (no edge-sized copy; `OnlineMapper`'s updates).
    """
    if key not in state:
        raise UserError(f"init_state has no {key!r}: it comes from another solver")
    values = np.asarray(state[key], dtype=np.float32).reshape(-1)
    f0 = int(state.get("n_rays", -1))
    e0 = values.shape[0]
    if not (0 <= f0 <= graph.n_rays) or int(graph.ray_ptr[f0]) != e0 or int(state.get("n_edges", -1)) != e0:
        raise UserError(f"init_state {key!r} holds {e0} edges of {f0} rays: not a prefix of this graph "
                        f"({graph.n_edges} edges, {graph.n_rays} rays)")
    if edge_signature(graph, f0)["edge_crc"] != state.get("edge_crc"):
        raise UserError(f"init_state {key!r} comes from a graph whose first {f0} rays cross other cells than "
                        f"this graph's")
    if state.get("in_place") and e0 == graph.n_edges and values.flags.c_contiguous:
        return values
    out = np.zeros(graph.n_edges, dtype=np.float32)
    out[:e0] = values
    return out


# ----------------------------------------------------------------------------------------------
# Ties: cells no ray can see
# ----------------------------------------------------------------------------------------------

SHADOW_REACH_CELLS = 2.0


@njit(cache=True)
def _shadow_tally(ray_ptr, ray_cells, hit, ray_range, ray_dist, dist_scale, ray_past, reach, labels, rays, first,
                  sign, seen_free, shadowed):
    """For each ray f listed: the cells before its first occupied one (seen free) and, for a return, the cells
    after it up to the reading's and within `reach` of it (shadowed), counted with `sign` into seen_free and
    shadowed. sign 1 finds the first occupied cell under labels (into first[f]); sign -1 uses first[f]."""
    for i in range(rays.shape[0]):
        f = rays[i]
        start = ray_ptr[f]
        n = ray_ptr[f + 1] - start
        if sign > 0:
            first[f] = first_occupied(ray_cells, start, n, labels)
        m = first[f]
        for k in range(m):
            seen_free[ray_cells[start + k]] += sign
        if hit[f]:
            near = ray_range[f] - reach
            for k in range(m + 1, n - ray_past[f]):
                if ray_dist[start + k] * dist_scale >= near:
                    shadowed[ray_cells[start + k]] += sign


class ShadowTally:
    """`fill_shadows` kept up to date while rays come and go and labels change (`OnlineMapper`): per cell, how
    many rays see it free and how many returns shadow it; per ray (`first`, (F,) int32, the caller's to keep
    in step with the graph), the first occupied cell it was counted at. A ray is taken out with the labels it
    was counted under, and counted again when cells on it changed label."""

    def __init__(self, n_cells: int, *, reach_cells: float = SHADOW_REACH_CELLS):
        self.seen_free = np.zeros(n_cells, dtype=np.int32)
        self.shadowed = np.zeros(n_cells, dtype=np.int32)
        self.reach_cells = float(reach_cells)

    def count(self, graph, rays: np.ndarray, labels: np.ndarray, first: np.ndarray, sign: int) -> None:
        """Add (sign 1, under `labels`) or take out (sign -1) what the rays listed in `rays` see."""
        _shadow_tally(graph.ray_ptr, graph.ray_cells, graph.hit, graph.ray_range, graph.ray_dist,
                      float(graph.dist_scale), graph.ray_past, self.reach_cells * graph.grid.resolution,
                      np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1),
                      np.ascontiguousarray(rays, dtype=np.int64), first, int(sign), self.seen_free, self.shadowed)

    def filled(self, labels: np.ndarray) -> np.ndarray:
        """`fill_shadows` of the labels every counted ray was counted under."""
        out = np.array(labels, dtype=np.uint8).reshape(-1)
        out[(self.shadowed > 0) & (self.seen_free == 0)] = 1
        return out


def fill_shadows(graph, labels: np.ndarray, *, reach_cells: float = SHADOW_REACH_CELLS) -> np.ndarray:
    """`labels` with every shadowed cell occupied; the energy is exactly the same.

    A cell is shadowed when each ray that reaches it crosses an occupied cell first, and
    at least one of them is a return that ends within `reach_cells` cells beyond it: no
    ray can tell whether it is free, so a first-hit energy leaves it at a tie (and each
    solver breaks the tie its own way: BP-max mostly occupied, DD and SRMP free). The
    return says the short stretch between the first occupied cell and the measured range
    is the obstacle's, so the tie goes to occupied: thick walls, as a bitmap floor plan has
    them. Farther from a return the tie stays as the solver left it (a beam that crossed
    an occupied cell long before its end, e.g. through a thin wall, says nothing about the
    room behind).
    """
    tally = ShadowTally(graph.n_cells, reach_cells=reach_cells)
    tally.count(graph, np.arange(graph.n_rays), labels, np.empty(graph.n_rays, dtype=np.int32), 1)
    return tally.filled(labels)
