"""Messages of a pattern-based ray factor in O(n) (paper Sec. V): min-marginals (max-product BP, DD, SRMP),
sum-product messages in the log domain (BP-sum), and the exact slave minimum of dual decomposition.

Each kernel reads a ray's first-hit table g(0..n-1) and all-free energy A (model.factors.ray_energies),
its unaries from a local buffer d, and writes a local buffer out, so every solver gathers and scatters
its own per-edge state around them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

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
