"""The log-odds inverse sensor model: the baseline every forward-model solver is measured against.

Each ray lowers the log-odds of the cells it passes through by `l_free` and, if it
has a return, raises the cell of its reading by `l_occ`; the sum is clamped after every
update, as OctoMap does, so that a cell can change its mind. The cell of the reading is a
hit ray's last one, unless the graph was traced past the readings (the beam model's chord shape):
then it is the one `RayGraph.free_ends` names, and the cells after it are left alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from ..core.errors import UserError
from ..graph.parallel import cell_part
from ..model.tables import energy
from .base import Callback, Options, Result, SolverState, Stop, Tracer, option

_P = dict(low=0.0, high=1.0, low_open=True, high_open=True)


@dataclass(frozen=True)
class ISMOptions(Options):
    solver = "ism"
    default_iters = 1

    p_occ: float = option(0.7, "inverse sensor model at the end of a hit ray", **_P)
    p_free: float = option(0.4, "inverse sensor model along a ray", **_P)
    p_min: float = option(0.12, "lower clamping threshold (OctoMap's default)", **_P)
    p_max: float = option(0.97, "upper clamping threshold (OctoMap's default)", **_P)
    p_prior: float = option(0.5, "prior occupancy of every cell", **_P)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.p_min < self.p_prior < self.p_max):
            raise UserError(f"ism needs p_min < p_prior < p_max, got {self.p_min}, {self.p_prior}, {self.p_max}")

    def logodds(self) -> tuple[float, float, float, float, float]:
        lo = lambda p: float(np.log(p / (1.0 - p)))  # noqa: E731
        prior = lo(self.p_prior)
        return lo(self.p_occ) - prior, lo(self.p_free) - prior, lo(self.p_min), lo(self.p_max), prior


@njit(cache=True, parallel=True)
def ism_update(ray_ptr, ray_cells, hit, free_end, l_occ, l_free, l_min, l_max, logodds, n_parts):
    """Apply every ray's inverse-sensor-model update to `logodds` in place, rays in order.

    The clamp makes the result depend on the order of a cell's updates, so the cells are split
    into n_parts parts (`parallel.cell_part`), each streaming all rays and updating only its own
    cells: the same numbers for any n_parts (and so on any thread count)."""
    n_cells = logodds.shape[0]
    for p in prange(n_parts):
        lo, hi = cell_part(n_cells, p, n_parts)
        for f in range(ray_ptr.shape[0] - 1):
            last = free_end[f]
            for e in range(ray_ptr[f], last):
                c = ray_cells[e]
                if c >= lo and c < hi:
                    v = logodds[c] + l_free
                    logodds[c] = l_min if v < l_min else v
            if hit[f]:
                c = ray_cells[last]
                if c >= lo and c < hi:
                    v = logodds[c] + l_occ
                    logodds[c] = l_max if v > l_max else v


def ism_logodds(graph, options: ISMOptions = ISMOptions()) -> np.ndarray:
    l_occ, l_free, l_min, l_max, prior = options.logodds()
    logodds = np.full(graph.n_cells, prior, dtype=np.float32)
    ism_update(graph.ray_ptr, graph.ray_cells, graph.hit, graph.free_ends(), np.float32(l_occ), np.float32(l_free),
               np.float32(l_min), np.float32(l_max), logodds, numba.get_num_threads())
    return logodds


def occupancy_of(logodds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ISM's (labels (N,) uint8, P(occupied) (N,) float32) of its log-odds."""
    return (logodds > 0).astype(np.uint8), (1.0 / (1.0 + np.exp(-logodds))).astype(np.float32)


def solve(graph, model, options: ISMOptions | None = None, stop: Stop | None = None, *, callback: Callback = None,
          init_state: SolverState | None = None) -> Result:
    """Occupancy from the ISM in one pass; the energy reported is the forward-model energy of its
    thresholded map. `stop` only bounds the one pass (it has no iterations to stop between);
    `init_state` is not supported (the ISM is a single pass)."""
    options = ISMOptions() if options is None else options
    if init_state is not None:
        raise UserError("ism takes no initial state: it is a single pass over the rays")
    tracer = Tracer(stop, options, callback=callback)
    logodds = ism_logodds(graph, options)
    labels, prob = occupancy_of(logodds)
    e = energy(graph, model, labels)
    tracer.record(1, e)
    return Result(method="ism", labels=labels, energy=e, marginals=prob, trace=tracer.array(),
                  info={"options": options.to_dict(), "stopped_by": "one pass"})
