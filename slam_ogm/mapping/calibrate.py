"""Fit the beam sensor model (model/sensor.py, kind "beam") to a log by alternating maximum likelihood.

After Thrun, "Learning occupancy grid maps with forward sensor models" (Autonomous Robots
2003): with a map fixed, every ray's first occupied cell is known, so each reading is a
draw from the mixture at a known distance d and the mixture's parameters follow by EM
(responsibilities of the hit, short, max-range and random components; weights, the
short-reading rate and the readings' spread). Then the map is rebuilt with the refitted
model, and the two steps alternate (two rounds; the first map is the ISM's, the next BP-max's).

What keeps it honest and cheap:
- Held out: maps come from the even scans of the sample, the fit from the odd ones. A reading that
  helped build a wall sits on it whatever the sensor's noise.
- The sensor's sigma(r) = sigma0 + sigma1 r comes from the DIFFERENCES of neighbouring beams'
  residuals, each beam marched past its reading to the map's first wall (scan_prediction), pairs in
  one cell of each other. Neighbours share the pose's error and the map's error at that wall, which
  a residual holds besides the sensor's noise, and the model's rays are independent given the map:
  only the unshared part belongs in its sigma. The EM's own spread (everything) tells hits from other
  readings and is recorded as spread0, spread1. Residuals on the map's own rays would not do: the
  map was built to agree with them, and a sigma fitted there creeps up from round to round
  (tests/test_calibrate.py checks the fit against the simulator's noise, round after round).
- A sample: every k-th scan, at most CALIBRATION_RAYS rays: calibration costs a share of the map.
The model's cell term (cell_sigma cells, in quadrature) is held fixed and the sensor's sigma0,
sigma1 are fitted beside it; a sensor below the cell's resolution fits 0, 0 and the cell term
is then the hit's whole width.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numba import njit

from ..core.errors import UserError
from ..eval.scan_prediction import predicted_ranges
from ..graph.tracing import trace_rays
from ..io.inputs import read_input
from ..model.sensor import BEAM_FIELDS, SensorModel, hit_shape_fields
from .config import MappingConfig
from .solve import check_crosses, run_solver

_SQRT2PI = math.sqrt(2.0 * math.pi)
_SIGMA_FLOOR = 1e-4  # metres: keeps the density finite when residuals vanish


@njit(cache=True)
def _first_hits(ray_ptr, ray_cells, ray_dist, dist_scale, labels, out):
    """out[f] = distance (m) of ray f's first occupied cell, NaN when all its cells are free."""
    for f in range(ray_ptr.shape[0] - 1):
        out[f] = np.nan
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            if labels[ray_cells[e]] != 0:
                out[f] = ray_dist[e] * dist_scale
                break


def first_hit_distances(graph, labels: np.ndarray) -> np.ndarray:
    """(F,) distance of every ray's first occupied cell under `labels` (NaN: none)."""
    out = np.empty(graph.n_rays, dtype=np.float64)
    _first_hits(graph.ray_ptr, graph.ray_cells, graph.ray_dist, float(graph.dist_scale),
                np.ascontiguousarray(labels, dtype=np.uint8).reshape(-1), out)
    return out


def _phi(x, s):
    return np.exp(-0.5 * (x / s) ** 2) / (_SQRT2PI * s)


def _q(v):
    """Upper tail of the standard normal, vectorised without SciPy."""
    return 0.5 * np.vectorize(math.erfc, otypes=[float])(np.asarray(v) / math.sqrt(2.0))


def _components(w: dict, z, d, hit, z_max, cell) -> np.ndarray:
    """(4, F) unnormalised likelihoods of the hit, short, max and random components per ray
    (`cell`: the model's cell term in metres, combined with sigma in quadrature)."""
    s0, s1, lam = w["sigma0"], w["sigma1"], w["lambda_short"]

    def sig(r):
        return np.maximum(np.sqrt((s0 + s1 * r) ** 2 + cell * cell), _SIGMA_FLOOR)

    f = z.shape[0]
    c = np.zeros((4, f))
    has_d = np.isfinite(d)
    dd = np.where(has_d, d, 0.0)
    sz = sig(z)
    short = w["w_short"] * lam * np.exp(-lam * z)
    rand = w["w_rand"] / z_max
    # returns
    a = hit & has_d
    c[0, a] = w["w_hit"] * _phi(z[a] - dd[a], sz[a])
    c[1, a] = np.where(z[a] < dd[a], short[a], 0.0)
    c[3, a] = rand
    b = hit & ~has_d
    c[1, b] = short[b]
    c[3, b] = rand
    c[2, b] = w["w_max"] * _phi(z[b] - z_max, sig(z_max))
    # no-returns
    nr = ~hit & has_d
    if nr.any():
        sd = sig(dd[nr])
        c[0, nr] = w["w_hit"] * _q((z_max - dd[nr]) / sd)
        c[2, nr] = w["w_max"]
    nf = ~hit & ~has_d
    c[0, nf] = w["w_hit"]
    c[2, nf] = w["w_max"]
    return c


def log_likelihood(model: SensorModel, z, d, hit, z_max, resolution: float) -> float:
    """Sum over rays of log p(z | first occupied cell at d) under the beam model (weights normalised)."""
    w = _normalised(model.beam_params())
    c = _components(w, z, d, hit, z_max, model.cell_sigma * resolution)
    return float(np.sum(np.log(np.maximum(c.sum(axis=0), 1e-300))))


def _normalised(w: dict) -> dict:
    w = dict(w)
    total = sum(w[k] for k in ("w_hit", "w_short", "w_max", "w_rand"))
    for k in ("w_hit", "w_short", "w_max", "w_rand"):
        w[k] /= total
    return w


def neighbour_pairs(scan_of_ray: np.ndarray, usable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(i, j): rays i and j = the next usable ray of the same scan (neighbouring beams), both usable."""
    idx = np.nonzero(usable)[0]
    same = scan_of_ray[idx[1:]] == scan_of_ray[idx[:-1]]
    return idx[:-1][same], idx[1:][same]


def _fit_spread(e, z, r, s0, s1, cell) -> tuple[float, float]:
    """Weighted ML of the residuals' spread sigma(z) = s0 + s1 z (cell term in quadrature): what the
    E-step needs to tell hits from other readings (Nelder-Mead on log s0, log s1)."""
    if r.sum() <= 0:
        return s0, s1

    def nll(p):
        a, b = math.exp(p[0]), math.exp(p[1])
        s = np.maximum(np.sqrt((a + b * z) ** 2 + cell * cell), _SIGMA_FLOOR)
        return float(np.sum(r * (np.log(s) + 0.5 * (e / s) ** 2)))

    x = _nelder_mead(nll, np.log([max(s0, 1e-3), max(s1, 1e-4)]), step=0.7)
    a, b = math.exp(x[0]), math.exp(x[1])
    return a if a > 1e-5 else 0.0, b if b > 1e-6 else 0.0


def _fit_sigma(e, z, pairs, s0, s1, cell) -> tuple[float, float]:
    """ML of the sensor's sigma(z) = s0 + s1 z from the DIFFERENCES of neighbouring beams' residuals e
    (Nelder-Mead on log s0, log s1), starting from (s0, s1).

    A residual is the beam's own noise plus what its whole scan shares: the pose's error, which moves
    every beam of a scan together. The model's rays are independent given the map, so only the first
    part belongs in sigma; a sigma that also holds the pose error lets every scan's misplaced wall
    stand beside the others, and the map's walls thicken towards the sensor (measured: held-out
    prediction within one cell on aces 0.467 with sigma fitted to the residuals, 0.548 with 0).
    Neighbouring beams (0.25-1 deg apart) share the pose error almost exactly, so
    e_i - e_j ~ N(0, v_i + v_j), v = sigma(z)^2 + cell^2, holds only the independent part.
    """
    i, j = pairs
    if i.size == 0:
        return s0, s1
    de, zi, zj = e[i] - e[j], z[i], z[j]

    def nll(p):
        a, b = math.exp(p[0]), math.exp(p[1])
        v = (a + b * zi) ** 2 + (a + b * zj) ** 2 + 2.0 * cell * cell
        v = np.maximum(v, _SIGMA_FLOOR ** 2)
        return float(np.sum(0.5 * np.log(v) + 0.5 * de * de / v))

    x = _nelder_mead(nll, np.log([max(s0, 1e-3), max(s1, 1e-4)]), step=0.7)
    a, b = math.exp(x[0]), math.exp(x[1])
    return a if a > 1e-5 else 0.0, b if b > 1e-6 else 0.0


def _nelder_mead(f, x0, *, step: float, iters: int = 120, tol: float = 1e-7) -> np.ndarray:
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


def fit_mixture(model: SensorModel, z, d, hit, z_max: float, resolution: float, *, residuals=None,
                iters: int = 15) -> SensorModel:
    """EM for the beam mixture with the first-hit distances d fixed (one map); the model's
    cell term (cell_sigma cells of `resolution`) is kept, sigma0 and sigma1 fitted on top from
    neighbouring beams' residual differences (`_fit_sigma`) of `residuals` = (z, d, scan index): readings and the map's first-hit distances, per
    returning beam in beam order (default: these rays' own, as one scan)."""
    w = _normalised(model.beam_params())
    cell = model.cell_sigma * resolution
    n = z.shape[0]
    a = hit & np.isfinite(d)
    e = np.where(a, z - np.nan_to_num(d), 0.0)
    # the E-step's sigma is the residuals' whole spread (pose error included), so that a hit is told
    # from a random reading; the model keeps only the part neighbouring beams do not share (_fit_sigma)
    w["sigma0"], w["sigma1"] = max(w["sigma0"], model.spread0), max(w["sigma1"], model.spread1)
    for _ in range(iters):
        c = _components(w, z, d, hit, z_max, cell)
        tot = np.maximum(c.sum(axis=0), 1e-300)
        r = c / tot
        share = r.sum(axis=1) / n
        # keep every component alive: a weight of 0 would make some reading impossible
        share = np.maximum(share, 1e-4)
        share /= share.sum()
        w["w_hit"], w["w_short"], w["w_max"], w["w_rand"] = (float(v) for v in share)
        rs = r[1]
        if rs.sum() > 0:
            w["lambda_short"] = float(np.clip(rs.sum() / max(float((rs * z).sum()), 1e-9), 1e-3, 1e3))
        w["sigma0"], w["sigma1"] = _fit_spread(e[a], z[a], r[0, a], w["sigma0"], w["sigma1"], cell)
    spread = {"spread0": float(w["sigma0"]), "spread1": float(w["sigma1"])}
    if residuals is None:
        residuals = (z[a], d[a], np.zeros(int(a.sum()), np.int64))
    w["sigma0"], w["sigma1"] = sensor_sigma(*residuals, w["sigma0"], w["sigma1"], cell, resolution)
    return replace(model, kind="beam", z_max=float(z_max), **spread, **{k: float(w[k]) for k in BEAM_FIELDS})


def sensor_sigma(z, d, scan, spread0: float, spread1: float, cell: float, resolution: float) -> tuple[float, float]:
    """The sensor's (sigma0, sigma1) from readings z and the map's first-hit distances d (NaN/inf: none)
    of returning beams in beam order, `scan` their scan index. A pair of neighbours counts when their
    first hits are in one cell's reach of each other (one wall: the map's own error there is shared and
    cancels; without this rule the fitted sigma1 comes out too wide) and their
    difference is within 4 spreads (an outlier is not noise). Responsibilities, or a cut on each
    residual, would shave the hit's tails off (the map's first hit is not centred on the readings)
    and bias sigma low."""
    e = np.asarray(z, np.float64) - np.asarray(d, np.float64)
    ok = np.isfinite(e)
    i, j = neighbour_pairs(np.asarray(scan), ok)
    e = np.where(ok, e, 0.0)
    spread_z = np.sqrt((spread0 + spread1 * z) ** 2 + cell * cell)
    keep = (np.abs(e[i] - e[j]) <= 4.0 * np.hypot(spread_z[i], spread_z[j])) & (np.abs(d[i] - d[j]) <= resolution)
    return _fit_sigma(e, z, (i[keep], j[keep]), spread0, spread1, cell)


def every_kth_scan(scans, max_rays: int) -> np.ndarray:
    """Indices of every k-th scan, k the smallest that keeps about `max_rays` beams."""
    k = max(1, int(math.ceil(scans.n_rays / max(max_rays, 1))))
    return np.arange(0, scans.n_scans, k)


@dataclass
class Calibration:
    model: SensorModel
    rounds: list[dict] = field(default_factory=list)  # per round: the fitted parameters and log-likelihood

    def to_json(self, **extra) -> dict:
        return {"model": "beam", **self.model.beam_params(), **extra, "rounds": self.rounds}


# The fit is a few parameters: a few hundred thousand readings pin them down, and a map of that many
# rays is one that the calibration's BP-max round builds in about a second. (Calibrating on every ray
# of the 1.7 M-ray simulated hospital log took 34 s of a 75-s default map.)
CALIBRATION_RAYS = 250_000


CALIBRATION_SOLVER = "bp-max"  # the maps of rounds after the first


def calibrate(scans, grid, *, usable_range: float, min_chord: float = 0.5, rounds: int = 2,
              solver: str = CALIBRATION_SOLVER, solver_iters: int = 10, seed: int = 0, model: SensorModel | None = None,
              progress=None, max_rays: int = CALIBRATION_RAYS) -> Calibration:
    """Fit the beam model to `scans` (at most about `max_rays` beams of them: every k-th scan) on `grid`:
    maps from the even scans of the sample, the mixture from its odd ones, alternated `rounds` times.
    Each round traces its sample as the model of the round wants (SensorModel.overshoot), with the
    usable range and min_chord of the map to come.

    The sensor's sigma comes from readings marched past their measured range to the map's first wall
    (`scan_prediction.predicted_ranges`): a ray of the graph ends near its reading, so one that falls
    short of the map's wall sees none, and its residual, the early side of the noise, would be left out
    (sigma0 0.026 instead of 0.05 on the test's cave).
    """
    if rounds < 1:
        raise UserError(f"calibration needs at least one round, got {rounds}")
    z_max = float(scans.max_range) if math.isfinite(scans.max_range) else float(np.nanmax(scans.ranges))
    model = SensorModel("beam", z_max=z_max) if model is None else replace(model, kind="beam", z_max=z_max)
    res = float(grid.resolution)
    picked = every_kth_scan(scans, max_rays)
    # a reading that helped build a wall sits on it whatever the sensor's noise: fit on other scans
    map_idx, fit_idx = (picked[0::2], picked[1::2]) if picked.size >= 2 else (picked, picked)
    mapped, held = scans.subset(map_idx), scans.subset(fit_idx)

    graphs: dict = {}  # the normal shape's rounds all want the same graphs: trace each once

    def traced(part, for_model):
        key = (id(part), for_model.overshoot())
        if key not in graphs:
            graphs[key] = trace_rays(part, grid, usable_range=usable_range, min_chord=min_chord,
                                     overshoot=for_model.overshoot())
            check_crosses(graphs[key], scans)
        return graphs[key]

    map_graph = traced(mapped, SensorModel())
    # only the ISM labels are read: under PCSM its result needs no pass of beam-model energies
    labels = run_solver(map_graph, MappingConfig(method="ism", model=SensorModel(), seed=seed)).labels
    out = Calibration(model)
    for k in range(rounds):
        fit_graph = traced(held, model)
        z = fit_graph.ray_range.astype(np.float64)
        hit = np.asarray(fit_graph.hit, dtype=bool)
        d = first_hit_distances(fit_graph, labels)
        occupied = (labels.reshape(-1) == 1) & map_graph.observed
        measured, predicted = predicted_ranges(held, grid, occupied)
        residuals = (measured, predicted, np.nonzero(held.hit)[0])
        model = fit_mixture(model, z, d, hit, z_max, res, residuals=residuals)
        out.rounds.append({**model.beam_params(), "log_likelihood": log_likelihood(model, z, d, hit, z_max, res)})
        if progress is not None:
            progress(k + 1, out.rounds[-1])
        if k + 1 < rounds:
            map_graph = traced(mapped, model)
            config = MappingConfig(method=solver, model=model, max_iters=solver_iters, seed=seed)
            labels = run_solver(map_graph, config).labels
    out.model = model
    return out


def read_model_params(path: str | Path) -> SensorModel:
    """The beam model of a `calibrate` JSON (or any JSON object with the beam fields)."""
    path = Path(path)
    raw = read_input(path, "model parameter file")
    try:
        doc = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file") from None
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: expected a JSON object of beam model parameters")
    missing = [k for k in BEAM_FIELDS if k not in doc]
    if missing:
        raise UserError(f"{path}: model parameters lack {', '.join(missing)}")
    values = {}
    if "hit_shape" in doc:
        values.update(hit_shape_fields(doc["hit_shape"]) if isinstance(doc["hit_shape"], str) else
                      {"hit_shape": doc["hit_shape"]})  # not a string: SensorModel says what is wrong
    for k in BEAM_FIELDS + ("z_max", "cell_sigma", "hit_scale"):
        if k not in doc:
            continue
        v = doc[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise UserError(f"{path}: model parameter {k} must be a number >= 0, got {v!r}")
        values[k] = float(v)
    return SensorModel("beam", **values)
