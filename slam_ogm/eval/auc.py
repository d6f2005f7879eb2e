"""ROC AUC of a map's occupancy probabilities on held-out scans: the Hilbert-maps protocol.

Ramos and Ott (Hilbert maps, RSS 2015) score a map by the area under the ROC curve of its
P(occupied) at points labelled by held-out scans. Here, for every held-out *returning* beam (range r
from the sensor pose, direction theta + angle):

  occupied  its end point, at distance r (one point a beam);
  free      the points at distances 0, s, 2 s, ... <= r - 0.1 m along it, with s the map's cell size
            (floor((r - 0.1) / s) + 1 points; none when r < 0.1 m). The sensor's own position counts.

No-return beams give no point: they have no end point to label occupied, and their free extent depends on
how far a map traces them (its usable range), which would make the test set differ between maps of one log.

A point scores the probability of the cell it lies in (`GridSpec` cells: [x0 + i s, x0 + (i + 1) s)),
0.5 when the map never observed that cell or the point lies off the grid. The AUC is Mann-Whitney's
U / (n_occ n_free) with average ranks for ties (`roc_auc`): 1 when every occupied point scores above
every free one, 0.5 for a map that cannot tell them apart, ties counting a half.

Maps without probabilities (dd, srmp) are scored on their labels (`label_probabilities`:
occupied 1, free 0, unobserved 0.5): a three-level score whose AUC is coarse but honest.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..core.errors import UserError
from ..core.grid import GridSpec
from ..core.scans import LaserScans

FREE_SHORT = 0.1  # m: free points stop this far short of a beam's end
UNKNOWN_SCORE = 0.5


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve of `scores` for the positives `labels` (bool or 0/1), ties counting a half.

    The rank-sum (Mann-Whitney) form: with 1-based ranks averaged over tied scores, AUC = (R_pos -
    n_pos (n_pos + 1) / 2) / (n_pos n_neg). Ranks are kept doubled in int64, so the sum is exact.
    nan when either class is empty.
    """
    scores = np.asarray(scores).reshape(-1)
    labels = np.asarray(labels).reshape(-1).astype(bool)
    if scores.shape != labels.shape:
        raise ValueError(f"{scores.size} scores for {labels.size} labels")
    if np.issubdtype(scores.dtype, np.floating) and np.isnan(scores).any():
        raise ValueError("scores hold nan")
    n = scores.size
    n_pos = int(np.count_nonzero(labels))
    n_neg = n - n_pos
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(scores, kind="stable")
    ranked = scores[order]
    # tie groups: [start, end) in sorted order; their doubled average 1-based rank is start + end + 1
    new = np.empty(n, bool)
    new[0] = True
    np.not_equal(ranked[1:], ranked[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    ends = np.append(starts[1:], n)
    group = np.cumsum(new) - 1
    doubled = (starts + ends + 1).astype(np.int64)[group]  # per sorted position
    rank_sum2 = int(doubled[labels[order]].sum())
    u2 = rank_sum2 - n_pos * (n_pos + 1)  # 2 U
    return u2 / (2.0 * n_pos * n_neg)


def label_probabilities(labels: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """P(occupied) of a map that has only labels: 1 occupied, 0 free, 0.5 where it observed nothing (float32)."""
    labels = np.asarray(labels).reshape(-1)
    observed = np.asarray(observed, bool).reshape(-1)
    return np.where(observed, (labels == 1).astype(np.float32), np.float32(UNKNOWN_SCORE)).astype(np.float32)


@njit(cache=True)
def _beam_points(poses, angles, scan, beam, ranges, first, step, short, ox, oy, res, nx, ny, cell, label, dist):
    """For returning beam b (scan[b], beam[b], ranges[b]), its points from first[b]: free ones at k * step,
    k = 0 .. while k * step <= r - short, then the occupied end point at r. Writes each point's cell
    (flat index, -1 off the grid), label (1 occupied) and distance from the sensor (m)."""
    for b in range(ranges.shape[0]):
        t = scan[b]
        a = poses[t, 2] + angles[beam[b]]
        c = math.cos(a)
        s = math.sin(a)
        r = ranges[b]
        j = first[b]
        n_free = first[b + 1] - j - 1
        for k in range(n_free + 1):
            if k < n_free:
                d = k * step
                label[j] = False
            else:
                d = r
                label[j] = True
            fx = math.floor((poses[t, 0] + d * c - ox) / res)
            fy = math.floor((poses[t, 1] + d * s - oy) / res)
            if fx >= 0 and fx < nx and fy >= 0 and fy < ny:
                cell[j] = np.int64(fy) * nx + np.int64(fx)
            else:
                cell[j] = -1
            dist[j] = d
            j += 1


def beam_points(scans: LaserScans, grid: GridSpec, *, step: float | None = None, short: float = FREE_SHORT
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The labelled points of the protocol for the returning beams of `scans` on `grid`:
    (cell (M,) int64 flat index or -1 off the grid, occupied (M,) bool, distance from the sensor (M,) m,
    beam (M,) int64 the flat (scan * beams + beam) index of the beam each point lies on).
    Points of one beam are consecutive: its free points outward, then its end point."""
    step = float(grid.resolution if step is None else step)
    if not step > 0 or not short >= 0:
        raise ValueError(f"step must be positive and short non-negative, got {step}, {short}")
    returning = scans.hit
    t_idx, k_idx = np.nonzero(returning)
    r = scans.ranges[returning].astype(np.float64)
    # free points at k * step <= r - short; 1e-9 m keeps a point that lands exactly there despite round-off
    n_free = np.where(r >= short, np.floor((r - short) / step + 1e-9).astype(np.int64) + 1, 0)
    first = np.zeros(r.size + 1, np.int64)
    np.cumsum(n_free + 1, out=first[1:])
    m = int(first[-1])
    cell = np.empty(m, np.int64)
    label = np.empty(m, np.bool_)
    dist = np.empty(m, np.float64)
    _beam_points(scans.poses, scans.angles, t_idx.astype(np.int64), k_idx.astype(np.int64), r, first, step,
                 float(short), grid.origin[0], grid.origin[1], grid.resolution, grid.nx, grid.ny, cell, label, dist)
    flat_beam = np.repeat(t_idx.astype(np.int64) * scans.n_beams + k_idx, n_free + 1)
    return cell, label, dist, flat_beam


def point_scores(cell: np.ndarray, probabilities: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """P(occupied) of each point's cell; 0.5 off the grid (cell -1) and in cells never observed."""
    p = np.asarray(probabilities, np.float32).reshape(-1)
    seen = np.asarray(observed, bool).reshape(-1)
    if p.shape != seen.shape:
        raise ValueError(f"{p.size} probabilities for {seen.size} cells")
    inside = cell >= 0
    at = np.where(inside, cell, 0)
    return np.where(inside & seen[at], p[at], np.float32(UNKNOWN_SCORE)).astype(np.float32)


def held_out_auc(held: LaserScans, grid: GridSpec, probabilities: np.ndarray, observed: np.ndarray, *,
                 step: float | None = None, short: float = FREE_SHORT) -> dict[str, float | int]:
    """auc of the map's P(occupied) on the held-out scans (see the module), with n_auc_occupied and
    n_auc_free, the points of each class."""
    probabilities = np.asarray(probabilities, np.float32).reshape(-1)
    if probabilities.shape[0] != grid.n_cells:
        raise ValueError(f"probabilities have {probabilities.shape[0]} cells, the grid {grid.n_cells}")
    if not np.all(np.isfinite(probabilities)):
        raise UserError("the map's probabilities hold non-finite values")
    cell, occupied, _, _ = beam_points(held, grid, step=step, short=short)
    n_occ = int(np.count_nonzero(occupied))
    if n_occ == 0:
        raise UserError(f"{held.name or 'the held-out scans'}: no returning beam to score")
    scores = point_scores(cell, probabilities, observed)
    return {"auc": roc_auc(scores, occupied), "n_auc_occupied": n_occ, "n_auc_free": int(occupied.size - n_occ)}
