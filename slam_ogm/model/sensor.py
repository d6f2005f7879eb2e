"""Forward sensor models as pattern-based ray factors (paper Sec. VI-A/B).

Both of the paper's models depend on a ray's labelling only through the position
m of the first occupied cell along the ray (m = n when every cell is free):

    theta_f(x) = g_f(m)   if some cell is occupied and the first one is the m-th,
                 A_f      if all n cells are free.

PCSM (eq. 26), ray with a return:  g(n-1) = e_hit_last (pattern R1, "all free but the
last"), A = e_hit_free (pattern R2, "all free"), g(m < n-1) = e_other ("otherwise").
PCSM, no-return ray:                A = e_miss_free, g(m) = e_other for every m.
GSM (eq. 25, 28-31): g(m) = (delta(m) - z)^2 / (2 sigma^2) + log(sqrt(2 pi) sigma), the
patterns "first occupied cell is the m-th"; all-free (the paper's "otherwise") costs
`gsm_free_energy` for a ray with a return; a no-return ray is read as z = its traced
length, so its all-free case costs log(sqrt(2 pi) sigma), a perfect match.

BEAM, a calibrated mixture in the spirit of Thrun's beam model (Probabilistic Robotics
Sec. 6.3; Thrun 2003, "Learning occupancy grid maps with forward sensor models"), energies
-log p(z | first occupied cell m), with range noise sigma(r) = sigma0 + sigma1 r (the sensor's,
as `calibrate` fits it) and phi(x; mu, s) the normal density. The hit term h has two shapes
(`hit_shape`, HIT_SHAPES):
  "normal" (default): h = phi(z; d, s), d the middle of m's chord, s = sqrt((hit_scale sigma(z))^2 +
    (cell_sigma res)^2) (see CELL_SIGMA, HIT_SCALE); rays end at their reading.
  "chord": a cell is occupied when some part of it is, so the beam stops somewhere along its chord
    [a, b] through the first occupied cell, anywhere alike; h is that uniform blurred by the noise,
        h(z; a, b) = (Phi((z - a) / s) - Phi((z - b) / s)) / (b - a),   s = sigma(z) (floored at res / 20),
    which for a noise-free sensor is 1 / chord inside the cell of the reading and 0 elsewhere, as the
    ISM has it, and for a noisy one is symmetric about z. A hit ray is traced HIT_REACH sigma(z) past
    its reading (`SensorModel.overshoot`), so the cells behind the reading, where a reading that
    noise made short has its wall, are in the factor: traced only up to the reading, the MAP map's
    walls thicken towards the sensor and predict new scans short.
    ray with a return z, first occupied cell m (chord [a, b], d its middle; "normal": a = b = d):
        p = w_hit h + w_short lambda e^(-lambda z) [z < a] + w_rand / z_max
    ray with a return z, all free (whatever stopped it lies beyond the ray's last cell):
        p = w_short lambda e^(-lambda z) + w_rand / z_max + w_max phi(z; z_max, sigma(z_max))
        (the last term: a no-return read short by noise, as Stage's lasernoise makes them)
    no-return ray, first occupied cell at d:
        P = w_max + w_hit Q((z_max - d) / s(d))   (a failed return, or noise pushing a hit past z_max;
        s(d) = sqrt(sigma(d)^2 + (cell_sigma res)^2), the chord's uniform as a normal of its spread)
    no-return ray, all free:  P = w_hit + w_max
Energies are -log p plus one constant, log of an upper bound of p, so that they are >= 0
(chords shorter than a quarter cell count as a quarter cell there, so that the bound holds).
The hit term is what makes the end of a ray soft: a cell crossed within about sigma of the
measured range may be the one that stopped the beam, so a ray grazing a wall does not
vote it free. Far from the end a crossed occupied cell costs the constant -log(w_rand / z_max).
`slam_ogm.mapping.calibrate` fits the weights, sigma0, sigma1 and lambda to a log.

This "first-hit" form covers every labelling of the ray exactly, so each per-factor
kernel (energy, slave minimum, min-marginals, sum-product messages) is O(n) with prefix
and suffix scans. The model travels to numba kernels as a small float64 vector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import limits
from ..core.errors import UserError
from ..graph.raygraph import chord_scale_for

PCSM = 0
GSM = 1
BEAM = 2
MODEL_KINDS = ("pcsm", "gsm", "beam")

# Layout of the parameter vector handed to kernels.
P_KIND, P_HIT_LAST, P_HIT_FREE, P_OTHER, P_MISS_FREE, P_INV2VAR, P_LOGNORM, P_GSM_FREE = range(8)
# BEAM: weights (a density's w / (sqrt(2 pi))), noise, short-reading rate, max range and the
# energies that do not depend on the cell (precomputed so that most cells cost one compare).
(P_B_HIT, P_B_SHORT, P_B_MAX, P_B_RANDD, P_B_SIGMA0, P_B_SIGMA1, P_B_LAMBDA, P_B_ZMAX, P_B_PASS,
 P_B_MISS_OCC, P_B_MISS_FREE, P_B_SIGMA_ZMAX, P_B_OFFSET, P_B_CELL2, P_B_FLOOR2, P_B_CHORD, P_B_CHORD_MIN,
 P_B_HALF_DIAG, P_B_SHAPE) = range(8, 27)
N_PARAMS = 27
# The hit term's shape (HIT_SHAPES, the module docstring): "normal", about the middle of the cell's chord
# with the cell term below, on rays that end at their reading; or "chord", the chord's uniform blurred by
# the sensor's noise, on rays traced HIT_REACH sigma(z) past their reading.
HIT_SHAPES = ("normal", "chord")
# "normal": where in its cell a surface lies is unknown, and a beam may cross the free part of a wall cell
# and stop in the next: the hit term gets cell_sigma cells in quadrature. Held-out prediction wants it
# narrower, floor-plan F1 wider; one cell is the width that keeps every floor plan (and the demo) above the
# ISM (the measurements: scripts/studies/model_constants/README.md). No-return rays use it in both shapes.
CELL_SIGMA = 1.0
# "normal": the hit term is narrower than the sensor's own noise, sigma(r) = hit_scale (sigma0 + sigma1 r).
# A ray is traced only up to its reading, so a reading that noise made short demands a wall at its own end,
# while a long one pays little, by the hit term's width, for a wall before it: the MAP map's walls
# thicken towards the sensor by about that width, and a map predicts new scans short. Half the sensor's
# sigma keeps both real logs and floor plans above the ISM (scripts/studies/model_constants/README.md).
# "chord" removes that cause (the cells behind the reading are in the factor) and uses hit_scale 1.
HIT_SCALE = 0.5
# "chord": a hit ray is traced this many sigma(z) past its reading (the hit term's weight beyond is below 1 %).
HIT_REACH = 3.0
HIT_FLOOR = 0.05  # cells: the least sigma of the chord's hit term, so that a noise-free sensor's is not a step
CHORD_MIN = 0.25  # cells: shorter chords count as this in the hit term's 1 / chord (the bound above it)
BEAM_FIELDS = ("w_hit", "w_short", "w_max", "w_rand", "sigma0", "sigma1", "lambda_short")


@dataclass(frozen=True)
class SensorModel:
    kind: str = "pcsm"
    e_hit_last: float = 1.0
    e_hit_free: float = 900.0
    e_other: float = 1000.0
    e_miss_free: float = 1.0
    sigma: float = 0.05
    gsm_free_energy: float = 50.0
    # BEAM (see the module docstring); weights are normalised to sum 1
    w_hit: float = 0.8
    w_short: float = 0.05
    w_max: float = 0.1
    w_rand: float = 0.05
    sigma0: float = 0.01
    sigma1: float = 0.01
    lambda_short: float = 1.0
    z_max: float = 0.0  # sensor's no-return range; 0: the scans' (taken from the ray graph)
    hit_scale: float = HIT_SCALE  # the hit term's width as a share of the sensor's sigma (see HIT_SCALE)
    spread0: float = 0.0  # calibration's record: the residuals' whole spread (pose error included), which
    spread1: float = 0.0  # the E-step uses; sigma0, sigma1 are the part neighbouring beams do not share
    cell_sigma: float = CELL_SIGMA  # cells added to sigma(r): where in its cell the surface lies is unknown
    hit_shape: str = "normal"  # HIT_SHAPES: the hit term about the chord's middle, or the chord's own uniform

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise UserError(f"unknown sensor model {self.kind!r}: choose {', '.join(MODEL_KINDS)}")
        limits.SIGMA.check(self.sigma, "GSM sigma")
        for name in ("e_hit_last", "e_hit_free", "e_other", "e_miss_free", "gsm_free_energy"):
            if not math.isfinite(getattr(self, name)):
                raise UserError(f"sensor model energy {name} must be finite, got {getattr(self, name)}")
        if self.hit_shape not in HIT_SHAPES:
            raise UserError(f"beam model hit_shape must be one of {', '.join(HIT_SHAPES)}, got {self.hit_shape!r}")
        if self.kind == "beam":
            for name in BEAM_FIELDS + ("z_max", "cell_sigma", "hit_scale"):
                v = getattr(self, name)
                if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                    raise UserError(f"beam model {name} must be a number >= 0, got {v!r}")
            if not (self.w_hit > 0 and self.w_rand > 0):
                raise UserError(f"beam model w_hit and w_rand must be positive, got {self.w_hit}, {self.w_rand}")

    def beam_params(self) -> dict:
        """The beam model's fitted quantities (what `calibrate` writes and --model-params reads)."""
        return {k: float(getattr(self, k)) for k in BEAM_FIELDS + ("z_max",)}

    def overshoot(self) -> tuple[float, float]:
        """(a, b): a hit ray is traced a + b * range metres past its reading (tracing.trace_rays).
        The beam model's chord shape wants the cells within HIT_REACH sigma(z) behind the reading; the
        others want rays that end in the cell of their reading."""
        if self.kind != "beam" or self.hit_shape != "chord":
            return (0.0, 0.0)
        return (HIT_REACH * self.hit_scale * self.sigma0, HIT_REACH * self.hit_scale * self.sigma1)

    def params(self, max_range: float = float("nan"), resolution: float = 0.0) -> np.ndarray:
        """The kernels' parameter vector; `max_range` is the scans' no-return range (BEAM's default z_max),
        `resolution` the grid's cell size (BEAM adds cell_sigma cells to its noise)."""
        p = np.zeros(N_PARAMS, dtype=np.float64)
        p[P_KIND] = {"pcsm": PCSM, "gsm": GSM, "beam": BEAM}[self.kind]
        if self.kind == "beam":
            _beam_params(self, max_range, resolution, p)
        p[P_HIT_LAST] = self.e_hit_last
        p[P_HIT_FREE] = self.e_hit_free
        p[P_OTHER] = self.e_other
        p[P_MISS_FREE] = self.e_miss_free
        p[P_INV2VAR] = 1.0 / (2.0 * self.sigma**2)
        p[P_LOGNORM] = np.log(np.sqrt(2.0 * np.pi) * self.sigma)
        p[P_GSM_FREE] = self.gsm_free_energy
        return p


def hit_shape_fields(shape: str) -> dict:
    """The beam model's fields for a hit shape: "chord" goes with the sensor's own width (hit_scale 1)
    and, for no-return rays, the chord's spread (cell_sigma 1 / sqrt 12); "normal" with the defaults."""
    if shape not in HIT_SHAPES:
        raise UserError(f"unknown hit shape {shape!r}: choose {', '.join(HIT_SHAPES)}")
    if shape == "chord":
        return {"hit_shape": "chord", "hit_scale": 1.0, "cell_sigma": 1.0 / math.sqrt(12.0)}
    return {"hit_shape": "normal", "hit_scale": HIT_SCALE, "cell_sigma": CELL_SIGMA}


def beam_sigma(model: SensorModel, r, resolution: float):
    """The beam model's normal width at range r on a grid of `resolution`, the chord's spread in quadrature:
    sqrt((hit_scale sigma(r))^2 + (cell_sigma resolution)^2) (no-return rays, and calibration's fit)."""
    return np.sqrt((model.hit_scale * (model.sigma0 + model.sigma1 * np.asarray(r, dtype=np.float64))) ** 2
                   + (model.cell_sigma * float(resolution)) ** 2)


def _beam_params(model: SensorModel, max_range: float, resolution: float, p: np.ndarray) -> None:
    z_max = model.z_max if model.z_max > 0 else float(max_range)
    if not (np.isfinite(z_max) and z_max > 0):
        raise UserError("beam model: no maximum range known (set z_max, or trace the scans with one)")
    total = model.w_hit + model.w_short + model.w_max + model.w_rand
    w_hit, w_short, w_max, w_rand = (w / total for w in (model.w_hit, model.w_short, model.w_max, model.w_rand))
    p[P_B_HIT] = w_hit
    p[P_B_SHORT] = w_short * model.lambda_short
    p[P_B_MAX] = w_max
    p[P_B_RANDD] = w_rand / z_max
    res = float(resolution)
    if not (res > 0 and np.isfinite(res)):
        raise ValueError(f"beam model: the grid's resolution is needed, got {resolution}")
    p[P_B_SIGMA0] = model.hit_scale * model.sigma0
    p[P_B_CELL2] = (model.cell_sigma * res) ** 2
    chord = model.hit_shape == "chord"
    if not (chord or p[P_B_SIGMA0] > 0 or model.hit_scale * model.sigma1 > 0 or p[P_B_CELL2] > 0):
        raise UserError("beam model needs sigma0 > 0, sigma1 > 0 or cell_sigma > 0 (and hit_scale > 0 for the first two)")
    p[P_B_SHAPE] = 1.0 if chord else 0.0
    p[P_B_FLOOR2] = (HIT_FLOOR * res) ** 2
    p[P_B_CHORD] = chord_scale_for(res)  # metres per unit of the graph's ray_chord
    p[P_B_CHORD_MIN] = CHORD_MIN * res
    p[P_B_HALF_DIAG] = 0.5 * np.sqrt(2.0) * res
    p[P_B_SIGMA1] = model.hit_scale * model.sigma1
    p[P_B_LAMBDA] = model.lambda_short
    p[P_B_ZMAX] = z_max
    p[P_B_SIGMA_ZMAX] = float(beam_sigma(model, z_max, resolution))
    # log of an upper bound on every p (density or probability): energies come out >= 0, so
    # that a relative gap (energy - bound) / energy means something (the chord's hit term is at most
    # 1 / chord; the normal's sigma is smallest at r = 0, and a sensor without any floor is bounded at 0.1 m)
    if chord:
        hit_top = w_hit / p[P_B_CHORD_MIN]
    else:
        s_min = float(beam_sigma(model, 0.0, resolution)) or float(beam_sigma(model, 0.1, resolution))
        hit_top = w_hit / (np.sqrt(2.0 * np.pi) * s_min)
    top = hit_top + p[P_B_SHORT] + p[P_B_RANDD] + w_max / (np.sqrt(2.0 * np.pi) * p[P_B_SIGMA_ZMAX])
    p[P_B_OFFSET] = max(float(np.log(min(top, 1e300))), 0.0)
    p[P_B_PASS] = -np.log(w_rand / z_max) + p[P_B_OFFSET]
    p[P_B_MISS_OCC] = (-np.log(w_max) if w_max > 0 else 700.0) + p[P_B_OFFSET]
    p[P_B_MISS_FREE] = -np.log(w_hit + w_max) + p[P_B_OFFSET]
