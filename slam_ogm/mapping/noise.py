"""The sensor's range noise sigma(r) = sigma0 + sigma1 r, from each scan's own geometry: no map needed.

A map's cells cannot say where a surface lies within them, so residuals to a map's first occupied cell
hold the cell's quantisation beside the sensor's noise: at noise below a cell (real SICK and Hokuyo
lidars at 0.05 m cells) the quantisation is the whole residual, and a fit that takes it out leaves
sigma 0 (measured: sigma0 0 on every log tried, sigma1 0 on a simulation with 0.02 m noise).

Three neighbouring beams of one scan (i-1, i, i+1) that hit one smooth surface see it almost as a line,
and in the sensor's own frame, so neither the pose's error nor the map takes part. The line through the
end points of beams i-1 and i+1 meets beam i at

    z_hat = z1 z3 sin(a3 - a1) / (z3 sin(a3 - a2) + z1 sin(a2 - a1))      (exact for a plane, any incidence)

and the residual e = z2 - z_hat is, to first order, n2 - g1 n1 - g3 n3 with g = dz_hat/dz: normal with
variance v = sigma(z2)^2 + g1^2 sigma(z1)^2 + g3^2 sigma(z3)^2. Corners, edges and gaps between objects
make other residuals: EM fits the mixture of that normal and a uniform outlier over [-L, L] (the share of
outliers and sigma0, sigma1 by weighted maximum likelihood). Measured on simulated logs (tests/test_noise.py,
the simulator's noise as the oracle): within 5 % of the true sigma at 0.01 and 0.02 m additive and 3 and
5 % multiplicative noise, 181 and 361 beams.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.scans import LaserScans

NOISE_TRIPLES = 20_000   # triples of beams the fit uses at most (two parameters: far more than enough)
OUTLIER_REACH = 0.5      # of the sensor's max range: residuals beyond L = this share are not surfaces
EM_ROUNDS = 40
_VAR_FLOOR = 1e-12


@dataclass(frozen=True)
class RangeNoise:
    sigma0: float         # metres
    sigma1: float         # per metre of range
    outliers: float       # share of the triples that are not one surface (corners, edges, gaps)
    n_triples: int

    def to_json(self) -> dict:
        return {"sigma0": self.sigma0, "sigma1": self.sigma1, "outliers": self.outliers, "n_triples": self.n_triples}


def beam_triples(scans: LaserScans, max_triples: int = NOISE_TRIPLES):
    """(e, z1, z2, z3, g1, g3) of every three neighbouring returning beams of a scan (evenly thinned to
    `max_triples`): the middle beam's residual to the line through its neighbours' end points, the
    three readings, and the residual's gradients in the outer readings."""
    r = scans.ranges.astype(np.float64)
    ok = scans.hit
    a = scans.angles
    both = ok[:, :-2] & ok[:, 1:-1] & ok[:, 2:]
    t, k = np.nonzero(both)
    if t.size > max_triples:
        keep = np.linspace(0, t.size - 1, max_triples).astype(np.int64)
        t, k = t[keep], k[keep]
    z1, z2, z3 = r[t, k], r[t, k + 1], r[t, k + 2]
    s21, s32, s31 = np.sin(a[k + 1] - a[k]), np.sin(a[k + 2] - a[k + 1]), np.sin(a[k + 2] - a[k])
    den = z3 * s32 + z1 * s21
    good = np.abs(den) > 1e-9
    z1, z2, z3, s21, s32, s31, den = (x[good] for x in (z1, z2, z3, s21, s32, s31, den))
    z_hat = z1 * z3 * s31 / den
    g1 = z3 * z3 * s31 * s32 / (den * den)
    g3 = z1 * z1 * s31 * s21 / (den * den)
    return z2 - z_hat, z1, z2, z3, g1, g3


def range_noise(scans: LaserScans, *, max_triples: int = NOISE_TRIPLES) -> RangeNoise:
    """sigma(r) = sigma0 + sigma1 r of the scans' sensor, by EM on neighbouring beams' residuals (module doc)."""
    e, z1, z2, z3, g1, g3 = beam_triples(scans, max_triples)
    reach = OUTLIER_REACH * float(scans.max_range if math.isfinite(scans.max_range) else np.nanmax(scans.ranges))
    inside = np.abs(e) < reach
    e, z1, z2, z3, g1, g3 = (x[inside] for x in (e, z1, z2, z3, g1, g3))
    if e.size < 10:
        return RangeNoise(0.0, 0.0, 0.0, int(e.size))
    e2 = e * e
    g1s, g3s = g1 * g1, g3 * g3

    def variance(s0, s1):
        return np.maximum((s0 + s1 * z2) ** 2 + g1s * (s0 + s1 * z1) ** 2 + g3s * (s0 + s1 * z3) ** 2, _VAR_FLOOR)

    mad = float(np.median(np.abs(e))) / 0.6745 / math.sqrt(1.5)  # a robust start: the middle's spread
    s0, s1, outliers = max(mad, 1e-3), 1e-3, 0.2
    uniform = 1.0 / (2.0 * reach)
    x = np.log([s0, s1])
    for _ in range(EM_ROUNDS):
        v = variance(s0, s1)
        inlier = (1.0 - outliers) * np.exp(-0.5 * e2 / v) / np.sqrt(2.0 * math.pi * v)
        w = inlier / (inlier + outliers * uniform)
        outliers = float(np.clip(1.0 - w.mean(), 1e-4, 0.99))

        def nll(p, w=w):
            vv = variance(math.exp(p[0]), math.exp(p[1]))
            return float(np.sum(w * (np.log(vv) + e2 / vv)))

        x_new = nelder_mead(nll, x, step=0.5)
        moved = float(np.max(np.abs(x_new - x)))
        x = x_new
        s0, s1 = math.exp(x[0]), math.exp(x[1])
        if moved < 2e-3:
            break
    return RangeNoise(s0 if s0 > 1e-5 else 0.0, s1 if s1 > 1e-6 else 0.0, outliers, int(e.size))


def nelder_mead(f, x0, *, step: float, iters: int = 120, tol: float = 1e-7) -> np.ndarray:
    """Minimise f from x0 by Nelder-Mead (the package's fits have two or three parameters: no SciPy)."""
    n = len(x0)
    pts = [np.asarray(x0, dtype=float)] + [np.asarray(x0, dtype=float) + step * np.eye(n)[i] for i in range(n)]
    vals = [f(p) for p in pts]
    for _ in range(iters):
        order = np.argsort(vals)
        pts = [pts[i] for i in order]
        vals = [vals[i] for i in order]
        if abs(vals[-1] - vals[0]) <= tol * (abs(vals[0]) + 1e-12):
            break
        centre = np.mean(pts[:-1], axis=0)
        refl = centre + (centre - pts[-1])
        fr = f(refl)
        if fr < vals[0]:
            exp_ = centre + 2.0 * (centre - pts[-1])
            fe = f(exp_)
            pts[-1], vals[-1] = (exp_, fe) if fe < fr else (refl, fr)
        elif fr < vals[-2]:
            pts[-1], vals[-1] = refl, fr
        else:
            con = centre + 0.5 * (pts[-1] - centre)
            fc = f(con)
            if fc < vals[-1]:
                pts[-1], vals[-1] = con, fc
            else:
                pts = [pts[0]] + [pts[0] + 0.5 * (p - pts[0]) for p in pts[1:]]
                vals = [vals[0]] + [f(p) for p in pts[1:]]
    return pts[int(np.argmin(vals))]
