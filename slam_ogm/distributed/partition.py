"""Tiles of the grid balanced by edge count, each ray owned by the tile of its end cell.

A tile is a strip of grid rows [row_lo, row_hi): a ray belongs to the tile holding the row of the last cell
it is traced to (the cell it ends in is always kept, whatever --min-chord drops, so every ray has one owner).
The strips are cut where the planned edges (each ray's |dix| + |diy| + 1 cells, before --min-chord drops
corner clips) of the rays they own add up to equal shares: a strip's work is its rays' edges, not its area.

The plan of each ray is made by the workers (`planned_edges_by_row`, one share of the scans each); the client
only adds up a count per grid row and cuts it (`cut_strips`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..graph.tracing import dist_scale_for, longest_traced, plan_segments
from ..mapping.config import MappingConfig


@dataclass(frozen=True)
class TraceSettings:
    """How every tile traces its rays: what `mapping.pipeline.build_graph` passes to `trace_rays`, and the
    dist_scale of the whole graph (each tile must quantise distances as the whole graph would)."""

    usable_range: float
    min_chord: float
    overshoot: tuple[float, float]

    @classmethod
    def of(cls, scans: LaserScans, config: MappingConfig) -> TraceSettings:
        return cls(usable_range=config.usable_range_for(scans), min_chord=config.min_chord,
                   overshoot=tuple(float(v) for v in config.model.overshoot()))


@dataclass(frozen=True)
class Tiling:
    """Strips of rows: tile t owns the rays ending in rows [row_bounds[t], row_bounds[t + 1])."""

    row_bounds: tuple[int, ...]
    planned_edges: tuple[int, ...]  # per tile, before --min-chord drops any
    dist_scale: float               # metres per unit of ray_dist, the whole graph's

    @property
    def n_tiles(self) -> int:
        return len(self.row_bounds) - 1

    def rows(self, tile: int) -> tuple[int, int]:
        return self.row_bounds[tile], self.row_bounds[tile + 1]

    def to_dict(self) -> dict:
        """What a map's record says of its tiling."""
        return {"kind": "row strips by end cell", "row_bounds": list(self.row_bounds),
                "planned_edges": list(self.planned_edges)}


def end_rows(seg: np.ndarray, ny: int) -> np.ndarray:
    """(F,) int64 grid row of each planned ray's last cell (`seg` of `plan_segments`: its end v at column 3,
    in cell units), clamped into the grid as the walk clamps it."""
    return np.clip(np.floor(seg[:, 3]), 0, ny - 1).astype(np.int64)


def scan_share(n_scans: int, share: int, n_shares: int) -> tuple[int, int]:
    """Scans [lo, hi) of share `share` of n_shares."""
    return n_scans * share // n_shares, n_scans * (share + 1) // n_shares


def planned_edges_by_row(scans: LaserScans, grid: GridSpec, settings: TraceSettings, scan_range: tuple[int, int]):
    """((ny,) int64 planned edges of the rays of scans [lo, hi) by the row they end in, metres of the longest
    of those rays as traced): one worker's share of the partition's count."""
    valid = scans.valid.copy()
    valid[:scan_range[0]] = False
    valid[scan_range[1]:] = False
    seg, counts, _, ray_range, _ = plan_segments(scans, grid, settings.usable_range, valid=valid,
                                                 overshoot=settings.overshoot)
    traced = counts > 0  # a ray wholly outside the grid is not traced
    per_row = np.bincount(end_rows(seg[traced], grid.ny), weights=counts[traced], minlength=grid.ny)
    longest = longest_traced(ray_range[traced], settings.overshoot) if traced.any() else 0.0
    return per_row.astype(np.int64), longest


def cut_strips(per_row: np.ndarray, n_tiles: int, longest: float) -> Tiling:
    """At most n_tiles strips of rows holding about equal planned edges (fewer when a few rows hold most of
    them: no tile is empty); `longest`: metres of the longest traced ray, whose dist_scale every tile uses."""
    per_row = np.asarray(per_row, dtype=np.int64)
    before = np.concatenate(([0], np.cumsum(per_row)))  # before[r]: planned edges of the rows above row r
    total = int(before[-1])
    targets = total * np.arange(1, n_tiles, dtype=np.int64) // max(1, n_tiles)
    inner = np.searchsorted(before, targets, side="left")  # a strip ends after the row that reaches its share
    inner = inner[(before[inner] > 0) & (before[inner] < total)]  # no strip without edges
    inner = inner[np.unique(before[inner], return_index=True)[1]]
    bounds = np.concatenate(([0], np.sort(inner), [per_row.size]))
    return Tiling(row_bounds=tuple(int(b) for b in bounds), planned_edges=tuple(int(e) for e in np.diff(before[bounds])),
                  dist_scale=dist_scale_for(longest if longest > 0 else 1.0))
