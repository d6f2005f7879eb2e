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

This "first-hit" form covers every labelling of the ray exactly, so each per-factor
kernel (energy, slave minimum, min-marginals, sum-product messages) is O(n) with prefix
and suffix scans. The model travels to numba kernels as a small float64 vector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import limits
from .errors import UserError

PCSM = 0
GSM = 1

# Layout of the parameter vector handed to kernels.
P_KIND, P_HIT_LAST, P_HIT_FREE, P_OTHER, P_MISS_FREE, P_INV2VAR, P_LOGNORM, P_GSM_FREE = range(8)


@dataclass(frozen=True)
class SensorModel:
    kind: str = "pcsm"
    e_hit_last: float = 1.0
    e_hit_free: float = 900.0
    e_other: float = 1000.0
    e_miss_free: float = 1.0
    sigma: float = 0.05
    gsm_free_energy: float = 50.0

    def __post_init__(self) -> None:
        if self.kind not in ("pcsm", "gsm"):
            raise UserError(f"unknown sensor model {self.kind!r}: choose pcsm or gsm")
        limits.SIGMA.check(self.sigma, "GSM sigma")
        for name in ("e_hit_last", "e_hit_free", "e_other", "e_miss_free", "gsm_free_energy"):
            if not math.isfinite(getattr(self, name)):
                raise UserError(f"sensor model energy {name} must be finite, got {getattr(self, name)}")

    def params(self) -> np.ndarray:
        p = np.zeros(8, dtype=np.float64)
        p[P_KIND] = PCSM if self.kind == "pcsm" else GSM
        p[P_HIT_LAST] = self.e_hit_last
        p[P_HIT_FREE] = self.e_hit_free
        p[P_OTHER] = self.e_other
        p[P_MISS_FREE] = self.e_miss_free
        p[P_INV2VAR] = 1.0 / (2.0 * self.sigma**2)
        p[P_LOGNORM] = np.log(np.sqrt(2.0 * np.pi) * self.sigma)
        p[P_GSM_FREE] = self.gsm_free_energy
        return p
