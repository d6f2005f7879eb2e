"""Grid geometry: where the cells are, and how big a grid we are willing to build."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import limits
from .errors import UserError

DEFAULT_MAX_CELLS = 50_000_000
# Share of the hit end points left out on each side of each axis when sizing a grid to fit scans.
EXTENT_TRIM = 0.0005


@dataclass(frozen=True)
class GridSpec:
    """A regular 2-D grid in the world frame.

    origin:     (x0, y0), world coordinates of the lower-left corner of cell (0, 0).
    resolution: cell side in metres.
    shape:      (ny, nx). Cell (iy, ix) covers [x0 + ix*res, x0 + (ix+1)*res) x [y0 + iy*res, ...);
                row iy grows with y. Flat cell index = iy * nx + ix.
    """

    origin: tuple[float, float]
    resolution: float
    shape: tuple[int, int]

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", (float(self.origin[0]), float(self.origin[1])))
        object.__setattr__(self, "resolution", float(self.resolution))
        object.__setattr__(self, "shape", (int(self.shape[0]), int(self.shape[1])))
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise UserError(f"grid resolution must be a positive number of metres, got {self.resolution}")
        if self.shape[0] <= 0 or self.shape[1] <= 0:
            raise UserError(f"grid shape must be positive, got {self.shape}")
        if not all(np.isfinite(self.origin)):
            raise UserError(f"grid origin must be finite, got {self.origin}")

    @property
    def ny(self) -> int:
        return self.shape[0]

    @property
    def nx(self) -> int:
        return self.shape[1]

    @property
    def n_cells(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax), e.g. for matplotlib's imshow(origin="lower")."""
        x0, y0 = self.origin
        return (x0, x0 + self.nx * self.resolution, y0, y0 + self.ny * self.resolution)

    def world_to_cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(iy, ix) integer cell indices of world points (M, 2); may lie outside the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        ix = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        iy = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return iy, ix

    def contains(self, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
        return (iy >= 0) & (iy < self.ny) & (ix >= 0) & (ix < self.nx)

    def flat_index(self, iy: np.ndarray, ix: np.ndarray) -> np.ndarray:
        return np.asarray(iy) * self.nx + np.asarray(ix)

    @classmethod
    def from_bounds(cls, xmin: float, ymin: float, xmax: float, ymax: float, resolution: float,
                    *, max_cells: int = DEFAULT_MAX_CELLS) -> "GridSpec":
        """The smallest grid of `resolution` covering the box, refusing one above `max_cells`.

        Sizes are worked out in Python floats and checked before they become integers, so a
        box of 1e300 m is refused with the cell budget's message, not an OverflowError.
        """
        limits.RESOLUTION.check(resolution, "grid resolution")
        xmin, ymin, xmax, ymax, resolution = (float(v) for v in (xmin, ymin, xmax, ymax, resolution))
        if not all(map(math.isfinite, (xmin, ymin, xmax, ymax))) or xmax < xmin or ymax < ymin:
            raise UserError(f"grid bounds are not a valid box: x [{xmin:g}, {xmax:g}], y [{ymin:g}, {ymax:g}]")
        sides = [(hi - lo) / resolution - 1e-9 for lo, hi in ((xmin, xmax), (ymin, ymax))]
        if not all(math.isfinite(v) and v < max_cells for v in sides):  # also keeps ceil() from overflowing
            check_cell_budget(*(math.inf if not math.isfinite(v) else max(1, math.ceil(v)) for v in sides),
                              resolution, max_cells)
        nx, ny = (max(1, math.ceil(v)) for v in sides)
        check_cell_budget(nx, ny, resolution, max_cells)
        return cls(origin=(xmin, ymin), resolution=resolution, shape=(ny, nx))

    @classmethod
    def from_scans(cls, scans, resolution: float, *, margin: float = 1.0, usable_range: float | None = None,
                   max_cells: int = DEFAULT_MAX_CELLS) -> "GridSpec":
        """A grid covering every sensor pose and the hits of `scans`, plus `margin` metres.

        Only hits within `usable_range` (default: scans.default_usable_range()) count, and of
        those the outermost EXTENT_TRIM share on each side of each axis is left out, so a few stray
        long hits (through a window, a mirror) cannot stretch the grid: their beams are clipped at
        its edge like no-return beams. No-return beams never stretch it. The origin is snapped to
        a multiple of the resolution so that grids built from overlapping data line up cell for cell.
        """
        limits.RESOLUTION.check(resolution, "grid resolution")
        limits.MARGIN.check(margin, "grid margin")
        if usable_range is not None:
            limits.RANGE.check(usable_range, "usable range")
        reach = scans.default_usable_range() if usable_range is None else usable_range
        ends = scans.endpoints(reach, hits_only=True)[scans.ranges[scans.hit] <= reach]
        if ends.shape[0] == 0:
            ends = scans.endpoints(reach)
        pts_lo = np.quantile(ends, EXTENT_TRIM, axis=0) if ends.shape[0] else scans.poses[0, :2]
        pts_hi = np.quantile(ends, 1.0 - EXTENT_TRIM, axis=0) if ends.shape[0] else scans.poses[0, :2]
        lo = np.minimum(pts_lo, scans.poses[:, :2].min(axis=0))
        hi = np.maximum(pts_hi, scans.poses[:, :2].max(axis=0))
        if not (np.all(np.abs(lo) <= limits.COORDINATE.hi) and np.all(np.abs(hi) <= limits.COORDINATE.hi)):
            raise UserError(f"the scans reach x [{lo[0]:g}, {hi[0]:g}], y [{lo[1]:g}, {hi[1]:g}]: coordinates must "
                            f"be {limits.COORDINATE.describe()}")
        lo = np.floor((lo - margin) / resolution) * resolution
        hi = hi + margin
        return cls.from_bounds(lo[0], lo[1], hi[0], hi[1], resolution, max_cells=max_cells)


def _count(n: float | int) -> str:
    """A cell count in millions, for any size (a huge int cannot become a float)."""
    if n == math.inf:
        return "too many"
    return f"{n / 1e6:.1f} M" if n < 1e300 else f"{len(str(n))}-digit"


def fitting_resolution(nx: int | float, ny: int | float, resolution: float, max_cells: int) -> float | None:
    """The finest round resolution (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8 x 10^k m) whose grid of the
    same box has at most `max_cells` cells; None for a box too large to name one."""
    try:
        width, height = float(nx) * resolution, float(ny) * resolution
    except OverflowError:
        return None
    need = math.sqrt(width * height / max(1, max_cells))
    if not (math.isfinite(need) and need > 0):
        return None
    decade = 10.0 ** math.floor(math.log10(need))
    for k in (0, 1):
        for m in (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0):
            r = float(f"{m * decade * 10 ** k:.6g}")
            if r >= need * (1 - 1e-12) and math.ceil(width / r) * math.ceil(height / r) <= max_cells:
                return r
    return float(f"{need * 2:.3g}")


def check_cell_budget(nx: int | float, ny: int | float, resolution: float, max_cells: int) -> None:
    n = nx * ny
    if n > max_cells:
        size = f"{nx} x {ny}" if max(nx, ny) < 1e15 else "more than 1e15 cells a side"
        fit = fitting_resolution(nx, ny, resolution, max_cells)
        hint = f"--resolution {fit:g} would fit" if fit is not None else "use a coarser --resolution"
        raise UserError(
            f"grid of {size} cells ({_count(n)}) at {resolution:g} m exceeds the limit of "
            f"{max_cells / 1e6:.3g} M cells: {hint} (or a shorter --usable-range, or raise --max-cells)")
