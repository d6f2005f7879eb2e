"""The log-odds inverse sensor model: the baseline every forward-model solver is measured against.

Each ray lowers the log-odds of the cells it passes through by `l_free` and, if it
has a return, raises its last cell by `l_occ`; the sum is clamped after every
update, as OctoMap does, so that a cell can change its mind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..factors import energy, graph_args
from ..models import SensorModel
from .base import Result, Tracer


@dataclass(frozen=True)
class ISMConfig:
    p_occ: float = 0.7      # inverse sensor model at the end of a hit ray
    p_free: float = 0.4     # ... and along it
    p_min: float = 0.12     # clamping thresholds (OctoMap's defaults)
    p_max: float = 0.97
    p_prior: float = 0.5

    def logodds(self) -> tuple[float, float, float, float, float]:
        lo = lambda p: float(np.log(p / (1.0 - p)))  # noqa: E731
        prior = lo(self.p_prior)
        return lo(self.p_occ) - prior, lo(self.p_free) - prior, lo(self.p_min), lo(self.p_max), prior


@njit(cache=True)
def ism_update(ga, l_occ, l_free, l_min, l_max, logodds):
    """Apply every ray's inverse-sensor-model update to `logodds` in place (ga: factors.RayArgs;
    the model parameters in it are not read)."""
    ray_ptr, ray_cells, hit = ga.ray_ptr, ga.ray_cells, ga.hit
    for f in range(ray_ptr.shape[0] - 1):
        end = ray_ptr[f + 1]
        last = end - 1 if hit[f] else end
        for e in range(ray_ptr[f], last):
            c = ray_cells[e]
            v = logodds[c] + l_free
            logodds[c] = l_min if v < l_min else v
        if hit[f]:
            c = ray_cells[last]
            v = logodds[c] + l_occ
            logodds[c] = l_max if v > l_max else v


def ism_logodds(graph, config: ISMConfig = ISMConfig()) -> np.ndarray:
    l_occ, l_free, l_min, l_max, prior = config.logodds()
    logodds = np.full(graph.n_cells, prior, dtype=np.float32)
    ism_update(graph_args(graph, SensorModel()), np.float32(l_occ), np.float32(l_free),
               np.float32(l_min), np.float32(l_max), logodds)
    return logodds


def solve(graph, model, *, max_iters: int = 1, max_seconds: float = float("inf"), seed: int = 0, callback=None,
          config: ISMConfig = ISMConfig()) -> Result:
    """Occupancy from the ISM; the energy reported is the forward-model energy of its thresholded map."""
    tracer = Tracer(max_iters=max_iters, max_seconds=max_seconds, callback=callback)
    logodds = ism_logodds(graph, config)
    prob = (1.0 / (1.0 + np.exp(-logodds))).astype(np.float32)
    labels = (logodds > 0).astype(np.uint8)
    e = energy(graph, model, labels)
    tracer.record(1, e)
    return Result(method="ism", labels=labels, energy=e, marginals=prob, trace=tracer.array(),
                  info={"config": config.__dict__})
