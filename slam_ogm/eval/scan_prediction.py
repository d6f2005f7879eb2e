"""Held-out scan prediction: how well a map predicts scans it was not built from.

For logs without ground truth. Scans are left out of the map in one of two ways:

  every K-th     (`map --hold-out K`): scans K-1, 2K-1, ... (0-based), 1/K of the log;
  blocks of B    (`map --hold-out-blocks B`): of every 10 B consecutive scans (0..10B-1, 10B..20B-1, ...)
                 the last B, i.e. scan i is held out when i mod 10B >= 9B: 10 % of the log in contiguous
                 blocks, as in the Hilbert-maps protocol (Ramos & Ott, RSS 2015; B = 40: scans 360-399,
                 760-799, ...). A trailing part of fewer than 9B + 1 scans holds none out.

Each held-out returning beam is then marched through the map from the scan's pose to
the first occupied cell, and the range the map predicts (the distance to the middle of the
beam's chord in that cell, as the ray graph measures distances) is compared with the one
measured. Unknown cells count as free: a map that saw nothing there predicts nothing there.
A beam that meets no occupied cell before leaving the grid (or the sensor's reach) predicts
"no return": its error is infinite, never within any tolerance.

The march reuses the ray graph's traversal (`tracing.plan_segments`, `tracing._walk`), beam by
beam into one scratch buffer, so no CSR of the whole held-out set is built.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..core.errors import UserError
from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..graph.raygraph import DIST_UNITS
from ..graph.tracing import _walk, plan_segments

WITHIN_CELLS = (1, 2)


BLOCKS_PER_PERIOD = 10  # --hold-out-blocks B holds out one block of B scans in every 10 B


def held_out_index(n_scans: int, every: int) -> np.ndarray:
    """Indices of the held-out scans: the K-th, 2K-th, ... (0-based K-1, 2K-1, ...)."""
    check_hold_out(every, n_scans)
    return np.arange(every - 1, n_scans, every)


def held_out_block_index(n_scans: int, block: int) -> np.ndarray:
    """Indices of the scans `--hold-out-blocks B` holds out: the log cut into n = max(1, round(T / 10B)) equal
    parts (T scans), the last B scans of each part: blocks of B consecutive scans, about 10 % of the log
    (exactly the last B of every 10B when T is a multiple of 10B; one block, the last B scans, in a log of
    fewer than 15B)."""
    check_hold_out_blocks(block, n_scans)
    n_parts = max(1, round(n_scans / (BLOCKS_PER_PERIOD * block)))
    ends = np.linspace(0, n_scans, n_parts + 1).round().astype(np.int64)[1:]
    return np.concatenate([np.arange(end - block, end) for end in ends])


def check_hold_out_blocks(block, n_scans: int | None = None) -> None:
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
        raise UserError(f"--hold-out-blocks must be a whole number >= 1 (scans a block), got {block}")
    if n_scans is not None and n_scans <= 2 * block:
        raise UserError(f"--hold-out-blocks {block} would leave too little of a log with {n_scans} scans to map "
                        f"(it needs more than {2 * block} scans)")


def check_hold_out(every, n_scans: int | None = None) -> None:
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 2:
        raise UserError(f"--hold-out must be a whole number >= 2 (every K-th scan is held out), got {every}")
    if n_scans is not None and every > n_scans:
        raise UserError(f"--hold-out {every} holds out no scan of a log with {n_scans} scans")


def split_hold_out(scans: LaserScans, every: int | None = None, *, blocks: int | None = None
                   ) -> tuple[LaserScans, LaserScans]:
    """(training scans, held-out scans) of `scans` with every `every`-th scan held out, or (blocks=B) blocks
    of B consecutive scans (`held_out_block_index`)."""
    if (every is None) == (blocks is None):
        raise ValueError("split_hold_out takes one of every and blocks")
    held = held_out_index(scans.n_scans, every) if blocks is None else held_out_block_index(scans.n_scans, blocks)
    keep = np.ones(scans.n_scans, bool)
    keep[held] = False
    return scans.subset(keep), scans.subset(held)


@njit(cache=True)
def _first_occupied_ranges(seg, counts, nx, ny, inv_scale, occupied, cells, dist, chord, out):
    """out[f] = distance (m) to the middle of ray f's first occupied cell; inf when there is none."""
    for f in range(seg.shape[0]):
        out[f] = np.inf
        n = counts[f]
        if n == 0:
            continue
        _walk(seg[f, 0], seg[f, 1], seg[f, 2], seg[f, 3], seg[f, 4], seg[f, 5], nx, ny, inv_scale, 0.0, 0.0, -1, cells,
              dist, chord, 0)
        for j in range(n):
            if occupied[cells[j]]:
                out[f] = dist[j] / inv_scale
                break


def predicted_ranges(scans: LaserScans, grid: GridSpec, occupied: np.ndarray, *,
                     reach: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(measured, predicted) range of every returning beam of `scans` on the map `occupied` (N,) bool.

    Beams are marched up to `reach` metres (default the sensor's max range), clipped to the grid.
    """
    occupied = np.ascontiguousarray(occupied, dtype=np.bool_).reshape(-1)
    if occupied.shape[0] != grid.n_cells:
        raise ValueError(f"occupied has {occupied.shape[0]} cells, the grid {grid.n_cells}")
    reach = float(scans.max_range if reach is None else reach)
    returning = scans.hit
    measured = scans.ranges[returning].astype(np.float64)
    # Every returning beam planned as a "no return" of length `reach`: the march goes past the
    # measured end, to wherever the map puts the first wall.
    ranges = np.full(scans.ranges.shape, scans.max_range, dtype=np.float32)
    seg, counts, _, _, _ = plan_segments(scans, grid, reach, ranges=ranges, valid=returning)
    n = measured.shape[0]
    longest = int(counts.max()) if n else 0
    cells = np.empty(max(longest, 1), dtype=np.int32)
    dist = np.empty(max(longest, 1), dtype=np.uint16)
    chord = np.empty(max(longest, 1), dtype=np.uint8)  # the walk writes chords; the march needs none
    predicted = np.empty(n, dtype=np.float64)
    inv_scale = DIST_UNITS / max(reach, 1e-6)
    _first_occupied_ranges(seg, counts, grid.nx, grid.ny, inv_scale, occupied, cells, dist, chord, predicted)
    return measured, predicted


def prediction_scores(measured: np.ndarray, predicted: np.ndarray, resolution: float) -> dict[str, float | int]:
    """within1 / within2: share of beams whose predicted range is within 1 / 2 cells of the measured one;
    median_err (m) of |predicted - measured| (inf when most beams meet no wall); n_beams."""
    err = np.abs(np.asarray(predicted, np.float64) - np.asarray(measured, np.float64))
    n = int(err.size)
    out: dict[str, float | int] = {}
    for k in WITHIN_CELLS:  # 1e-9 m: an error of exactly k cells is within, whatever the round-off
        out[f"within{k}"] = float(np.count_nonzero(err <= k * resolution + 1e-9)) / n if n else math.nan
    out["median_err"] = float(np.median(err)) if n else math.nan
    out["n_beams"] = n
    out["n_no_wall"] = int(np.count_nonzero(~np.isfinite(predicted)))
    return out


def held_out_prediction(held: LaserScans, grid: GridSpec, labels: np.ndarray, observed: np.ndarray, *,
                        reach: float | None = None) -> dict[str, float | int]:
    """`prediction_scores` of the map (labels, observed; unknown = free) on the held-out scans."""
    occupied = (np.asarray(labels).reshape(-1) == 1) & np.asarray(observed, bool).reshape(-1)
    measured, predicted = predicted_ranges(held, grid, occupied, reach=reach)
    if measured.size == 0:
        raise UserError(f"{held.name or 'the held-out scans'}: no returning beam to predict")
    return prediction_scores(measured, predicted, grid.resolution)
