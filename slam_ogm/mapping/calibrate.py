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
- The sensor's sigma(r) = sigma0 + sigma1 r comes from each scan's own geometry (`noise.range_noise`:
  every beam against the line through its two neighbours' end points), not from residuals to a map: a
  map's cells cannot say where in them a surface lies, and at noise below a cell that quantisation is
  the whole residual (the fit it replaced found sigma0 0 on every log tried). It holds no pose error
  (one scan's beams share their pose) and no map, so it cannot creep from round to round. The EM's own
  spread about the map's walls (pose error and quantisation included) tells hits from other readings
  and is recorded as spread0, spread1.
- A sample: every k-th scan, at most CALIBRATION_RAYS rays: calibration costs a share of the map.
The model's cell term (cell_sigma cells, in quadrature) is held fixed beside the sensor's sigma0, sigma1.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numba import njit

from ..core.errors import UserError
from ..graph.tracing import trace_rays
from ..io.inputs import read_input
from ..model.sensor import BEAM_FIELDS, SensorModel, hit_shape_fields
from .config import MappingConfig
from .noise import RangeNoise, nelder_mead, range_noise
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


def _fit_spread(e, z, r, s0, s1, cell) -> tuple[float, float]:
    """Weighted ML of the residuals' spread sigma(z) = s0 + s1 z (cell term in quadrature): what the
    E-step needs to tell hits from other readings (Nelder-Mead on log s0, log s1)."""
    if r.sum() <= 0:
        return s0, s1

    def nll(p):
        a, b = math.exp(p[0]), math.exp(p[1])
        s = np.maximum(np.sqrt((a + b * z) ** 2 + cell * cell), _SIGMA_FLOOR)
        return float(np.sum(r * (np.log(s) + 0.5 * (e / s) ** 2)))

    x = nelder_mead(nll, np.log([max(s0, 1e-3), max(s1, 1e-4)]), step=0.7)
    a, b = math.exp(x[0]), math.exp(x[1])
    return a if a > 1e-5 else 0.0, b if b > 1e-6 else 0.0


def fit_mixture(model: SensorModel, z, d, hit, z_max: float, resolution: float, *, sensor=None,
                iters: int = 15) -> SensorModel:
    """EM for the beam mixture with the first-hit distances d fixed (one map); the model's
    cell term (cell_sigma cells of `resolution`) is kept. `sensor` = (sigma0, sigma1) is the sensor's own
    noise (`noise.range_noise`), which the model keeps; the EM's spread about the map's walls (pose error
    and the cells' quantisation included) tells hits from other readings and is recorded as spread0,
    spread1. Without `sensor` the spread is the model's sigma too.
    """
    w = _normalised(model.beam_params())
    cell = model.cell_sigma * resolution
    n = z.shape[0]
    a = hit & np.isfinite(d)
    e = np.where(a, z - np.nan_to_num(d), 0.0)
    # the E-step's sigma is the residuals' whole spread (pose error and cell quantisation included), so
    # that a hit is told from a random reading; the model keeps the sensor's own (`sensor`)
    w["sigma0"], w["sigma1"] = max(w["sigma0"], model.spread0), max(w["sigma1"], model.spread1)
    spread_rays = np.flatnonzero(a)
    if spread_rays.size > SPREAD_RAYS:  # evenly over the rays: every part of the log, every range
        spread_rays = spread_rays[np.linspace(0, spread_rays.size - 1, SPREAD_RAYS).astype(np.int64)]
    for _ in range(iters):
        before = np.array([w[k] for k in BEAM_FIELDS])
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
        w["sigma0"], w["sigma1"] = _fit_spread(e[spread_rays], z[spread_rays], r[0, spread_rays], w["sigma0"],
                                               w["sigma1"], cell)
        after = np.array([w[k] for k in BEAM_FIELDS])
        if np.all(np.abs(after - before) <= EM_TOL * np.maximum(np.abs(before), 1e-3)):
            break
    spread = {"spread0": float(w["sigma0"]), "spread1": float(w["sigma1"])}
    if sensor is not None:
        w["sigma0"], w["sigma1"] = (float(v) for v in sensor)
    return replace(model, kind="beam", z_max=float(z_max), **spread, **{k: float(w[k]) for k in BEAM_FIELDS})


def every_kth_scan(scans, max_rays: int) -> np.ndarray:
    """Indices of every k-th scan, k the smallest that keeps about `max_rays` beams."""
    k = max(1, int(math.ceil(scans.n_rays / max(max_rays, 1))))
    return np.arange(0, scans.n_scans, k)


@dataclass
class Calibration:
    model: SensorModel
    rounds: list[dict] = field(default_factory=list)  # per round: the fitted parameters and log-likelihood
    noise: dict = field(default_factory=dict)  # noise.range_noise's fit of the sensor (RangeNoise.to_json)
    choice: dict = field(default_factory=dict)  # selection.choose_model's: the candidates' scores, the winner
    belief_scale_per_ray: float | None = None  # probability.py: BP's beliefs to probabilities (choose_model's)
    conditional_scale_per_ray: float | None = None  # and the conditional beliefs of DD's and SRMP's labels
    # selection.choose_model's: (per-cell beliefs, what) of the winner's BP-max map of the fitting scans, for the map
    # of the whole log to start from (mapping.solve.run_solver's start_map) rather than map a sample of its own;
    # not part of the record
    start_map: tuple | None = field(default=None, repr=False, compare=False)

    def summary(self) -> dict:
        """What the fit found, for the map's record (MappingConfig.calibration)."""
        out = {"noise": self.noise, "rounds": self.rounds}
        if self.choice:
            out["choice"] = self.choice
        for key in ("belief_scale_per_ray", "conditional_scale_per_ray"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out

    def to_json(self, **extra) -> dict:
        params = self.model.beam_params() if self.model.kind == "beam" else {}
        return {"model": self.model.kind, **params, **extra, **self.summary()}


# The fit is a few parameters: a few hundred thousand readings pin them down, and a map of that many
# rays is one that the calibration's BP-max round builds in about a second. (Calibrating on every ray
# of the 1.7 M-ray simulated hospital log took 34 s of a 75-s default map.)
CALIBRATION_RAYS = 250_000


CALIBRATION_SOLVER = "bp-max"  # the maps of rounds after the first
CALIBRATION_ROUNDS = 2
# the residuals' spread is two parameters: the E-step's weighted fit of it reads this many rays at most
SPREAD_RAYS = 20_000
EM_TOL = 1e-3  # the mixture's EM stops when no parameter moves by more than this share


def calibrate(scans, grid, *, usable_range: float, min_chord: float = 0.5, rounds: int = CALIBRATION_ROUNDS,
              solver: str = CALIBRATION_SOLVER, solver_iters: int = 10, seed: int = 0, model: SensorModel | None = None,
              progress=None, max_rays: int = CALIBRATION_RAYS, noise: RangeNoise | None = None) -> Calibration:
    """Fit the beam model to `scans` (at most about `max_rays` beams of them: every k-th scan) on `grid`:
    maps from the even scans of the sample, the mixture from its odd ones, alternated `rounds` times.
    Each round traces its sample as the model of the round wants (SensorModel.overshoot), with the
    usable range and min_chord of the map to come.

    The sensor's sigma comes from the whole sample's scans (`noise.range_noise`), once, unless `noise` gives it.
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
    if noise is None:  # the sensor's own: no map, no round, nothing to drift
        noise = range_noise(scans.subset(picked))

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
    out = Calibration(model, noise=noise.to_json())
    for k in range(rounds):
        fit_graph = traced(held, model)
        z = fit_graph.ray_range.astype(np.float64)
        hit = np.asarray(fit_graph.hit, dtype=bool)
        d = first_hit_distances(fit_graph, labels)
        model = fit_mixture(model, z, d, hit, z_max, res, sensor=(noise.sigma0, noise.sigma1))
        out.rounds.append({**model.beam_params(), "log_likelihood": log_likelihood(model, z, d, hit, z_max, res)})
        if progress is not None:
            progress(k + 1, out.rounds[-1])
        if k + 1 < rounds:
            map_graph = traced(mapped, model)
            config = MappingConfig(method=solver, model=model, max_iters=solver_iters, seed=seed)
            labels = run_solver(map_graph, config).labels
    out.model = model
    return out


def refit_mixture(model: SensorModel, graph, labels: np.ndarray, noise: RangeNoise) -> SensorModel:
    """`model`'s mixture fitted again against the map `labels` of `graph`'s rays (the sensor's sigma kept)."""
    z = graph.ray_range.astype(np.float64)
    hit = np.asarray(graph.hit, dtype=bool)
    return fit_mixture(model, z, first_hit_distances(graph, labels), hit, float(model.z_max),
                       float(graph.grid.resolution), sensor=(noise.sigma0, noise.sigma1))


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
