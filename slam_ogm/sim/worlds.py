"""Simulated worlds: obstacle bitmaps with a physical size, loaded from images or built in.

World frame: the bitmap's bottom-left corner is the origin, x to the right, y up,
in metres. The bitmap itself is stored as in an image file (row 0 = top), so a
pixel (row r, column c) covers x in [c*mx, (c+1)*mx) and y in [(H-1-r)*my, (H-r)*my).

Like a Stage `floorplan` with `boundary 1` (set for every floorplan in the paper's worlds),
a bitmap loaded from a file gets a wall around its edge: its outermost ring of pixels is
made occupied, so the wall lies inside the bitmap, where the truth rasterises it and where
Stage's recordings see it. Everything outside the bitmap also counts as occupied unless
`outside_occupied` is False.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from numba import njit

from ..core import limits
from ..core.errors import UserError
from ..io.locate import find_data

BUILTIN_WORLDS = ("cave", "office")
STAGE_WORLDS = ("cave", "hospital_section")
# Stage scales these bitmaps to the world size of its .world files, not to a fixed pixel size.
STAGE_SIZES_M = {"cave.png": (16.0, 16.0), "hospital_section.png": (45.25, 18.45)}
DEFAULT_PIXEL_M = 0.05


# ----------------------------------------------------------------------------------------------
# numba kernels shared with the simulator
# ----------------------------------------------------------------------------------------------

@njit(cache=True)
def clear_at(occ_up: np.ndarray, mx: float, my: float, outside_occupied: bool,
             x: float, y: float, radius: float) -> bool:
    """True if no occupied pixel (nor the outside, if solid) is closer than `radius` to (x, y).

    `occ_up` is the bitmap with row index increasing with y. Distances are to the pixel
    rectangles, not their centres, so a disc of `radius` at (x, y) touches no obstacle.
    """
    h, w = occ_up.shape
    if outside_occupied and (x < radius or y < radius or x > w * mx - radius or y > h * my - radius):
        return False
    j0 = max(int(math.floor((x - radius) / mx)), 0)
    j1 = min(int(math.floor((x + radius) / mx)), w - 1)
    i0 = max(int(math.floor((y - radius) / my)), 0)
    i1 = min(int(math.floor((y + radius) / my)), h - 1)
    r2 = radius * radius
    for i in range(i0, i1 + 1):
        ddy = max(i * my - y, 0.0, y - (i + 1) * my)
        if ddy * ddy >= r2:
            continue
        for j in range(j0, j1 + 1):
            if occ_up[i, j]:
                ddx = max(j * mx - x, 0.0, x - (j + 1) * mx)
                if ddx * ddx + ddy * ddy < r2:
                    return False
    return True


@njit(cache=True)
def _clearance_mask(occ_up: np.ndarray, mx: float, my: float, outside_occupied: bool,
                    radius: float) -> np.ndarray:
    h, w = occ_up.shape
    out = np.zeros((h, w), dtype=np.bool_)
    for i in range(h):
        for j in range(w):
            out[i, j] = clear_at(occ_up, mx, my, outside_occupied, (j + 0.5) * mx, (i + 0.5) * my, radius)
    return out


@njit(cache=True)
def label_regions(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-connected components of True pixels: (labels (H, W) int32, -1 outside; sizes per label)."""
    h, w = mask.shape
    labels = np.full((h, w), -1, dtype=np.int32)
    queue = np.empty(h * w, dtype=np.int64)
    sizes = np.zeros(h * w, dtype=np.int64)
    n = 0
    for start in range(h * w):
        si, sj = start // w, start % w
        if not mask[si, sj] or labels[si, sj] >= 0:
            continue
        labels[si, sj] = n
        head, tail = 0, 1
        queue[0] = start
        while head < tail:
            p = queue[head]
            head += 1
            i, j = p // w, p % w
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                ni, nj = i + di, j + dj
                if 0 <= ni < h and 0 <= nj < w and mask[ni, nj] and labels[ni, nj] < 0:
                    labels[ni, nj] = n
                    queue[tail] = ni * w + nj
                    tail += 1
        sizes[n] = tail
        n += 1
    return labels, sizes[:n].copy()


def largest_region(mask: np.ndarray) -> np.ndarray:
    """The biggest 4-connected component of `mask` (all False if `mask` is empty)."""
    labels, sizes = label_regions(np.ascontiguousarray(mask, dtype=np.bool_))
    if sizes.size == 0:
        return np.zeros_like(mask, dtype=bool)
    return labels == int(np.argmax(sizes))


# ----------------------------------------------------------------------------------------------
# World
# ----------------------------------------------------------------------------------------------

@dataclass
class World:
    """An obstacle bitmap with a physical size.

    occupied: (H, W) bool, row 0 = top of the image.
    size:     (width_m, height_m) of the whole bitmap.
    outside_occupied: the space beyond the bitmap is a wall (Stage's floorplan boundary).
    """

    occupied: np.ndarray
    size: tuple[float, float]
    name: str = ""
    outside_occupied: bool = True
    occ_up: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        occ = np.asarray(self.occupied)
        if occ.ndim != 2 or occ.shape[0] == 0 or occ.shape[1] == 0:
            raise UserError(f"world {self.name or '?'}: bitmap must be a non-empty 2-D array, got shape {occ.shape}")
        self.occupied = np.ascontiguousarray(occ, dtype=bool)
        self.size = _check_size(self.size, self.name or "world")
        # Row index increasing with y is what the kernels and the grid use.
        self.occ_up = np.ascontiguousarray(self.occupied[::-1])

    @property
    def shape(self) -> tuple[int, int]:
        """Bitmap (H, W) in pixels."""
        return self.occupied.shape

    @property
    def pixel_size(self) -> tuple[float, float]:
        """(mx, my) metres per pixel along x and y (may differ)."""
        h, w = self.occupied.shape
        return self.size[0] / w, self.size[1] / h

    def is_occupied(self, x, y) -> np.ndarray:
        """Occupancy at world points (vectorised; the outside follows `outside_occupied`)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        mx, my = self.pixel_size
        h, w = self.occupied.shape
        with np.errstate(invalid="ignore"):
            j = np.floor(x / mx)
            i = np.floor(y / my)
        inside = (j >= 0) & (j < w) & (i >= 0) & (i < h)
        ji = np.where(inside, j, 0).astype(np.int64)
        ii = np.where(inside, i, 0).astype(np.int64)
        return np.where(inside, self.occ_up[ii, ji], self.outside_occupied)

    def pixel_centres(self, mask: np.ndarray) -> np.ndarray:
        """(N, 2) world coordinates of the centres of the pixels set in an (H, W) image-ordered mask."""
        mx, my = self.pixel_size
        h = self.occupied.shape[0]
        r, c = np.nonzero(mask)
        return np.stack([(c + 0.5) * mx, (h - 1 - r + 0.5) * my], axis=1)

    def clearance_mask(self, radius: float) -> np.ndarray:
        """(H, W) image-ordered bool: pixel centres where a disc of `radius` touches no obstacle."""
        mx, my = self.pixel_size
        up = _clearance_mask(self.occ_up, mx, my, self.outside_occupied, float(radius))
        return up[::-1]

    def is_clear(self, x, y, radius: float) -> np.ndarray:
        """Vectorised `clear_at`: True where a disc of `radius` at (x, y) touches no obstacle."""
        x = np.atleast_1d(np.asarray(x, dtype=np.float64))
        y = np.atleast_1d(np.asarray(y, dtype=np.float64))
        mx, my = self.pixel_size
        return _clear_many(self.occ_up, mx, my, self.outside_occupied, x.ravel(), y.ravel(),
                           float(radius)).reshape(np.broadcast(x, y).shape)

    def rasterise(self, grid) -> np.ndarray:
        """Ground-truth (ny, nx) occupancy on `grid` (a GridSpec: origin, resolution, shape).

        A cell is occupied if any bitmap pixel overlapping it (with positive area) is
        occupied, or if it reaches outside the bitmap and the outside is solid.
        """
        x0, y0 = (float(v) for v in grid.origin)
        res = float(grid.resolution)
        ny, nx = (int(v) for v in grid.shape)
        mx, my = self.pixel_size
        h, w = self.occupied.shape
        j0, j1, some_x, out_x = _overlapping_pixels(x0 + res * np.arange(nx), res, mx, w)
        i0, i1, some_y, out_y = _overlapping_pixels(y0 + res * np.arange(ny), res, my, h)
        # Summed-area table: the occupied count of any pixel rectangle in four lookups.
        sat = np.zeros((h + 1, w + 1), dtype=np.int64)
        sat[1:, 1:] = np.cumsum(np.cumsum(self.occ_up, axis=0, dtype=np.int64), axis=1)
        i0c, i1c = i0[:, None], i1[:, None] + 1
        j0c, j1c = j0[None, :], j1[None, :] + 1
        count = sat[i1c, j1c] - sat[i0c, j1c] - sat[i1c, j0c] + sat[i0c, j0c]
        occ = some_y[:, None] & some_x[None, :] & (count > 0)
        if self.outside_occupied:
            occ |= out_y[:, None] | out_x[None, :]
        return occ


@njit(cache=True)
def _clear_many(occ_up, mx, my, outside_occupied, xs, ys, radius):
    out = np.empty(xs.shape[0], dtype=np.bool_)
    for k in range(xs.shape[0]):
        out[k] = clear_at(occ_up, mx, my, outside_occupied, xs[k], ys[k], radius)
    return out


def _overlapping_pixels(starts: np.ndarray, res: float, pix: float, n: int):
    """Per cell [start, start+res) along one axis: first and last overlapping pixel (clipped),
    whether any pixel overlaps at all, and whether the cell reaches outside [0, n*pix)."""
    # The tolerance keeps a cell edge that coincides with a pixel edge from picking up its neighbour.
    eps = 1e-9
    first = np.floor(starts / pix + eps).astype(np.int64)
    last = np.ceil((starts + res) / pix - eps).astype(np.int64) - 1
    outside = (first < 0) | (last >= n)
    some = (first <= last) & (first < n) & (last >= 0)
    return np.clip(first, 0, n - 1), np.clip(last, 0, n - 1), some, outside


def _check_size(size, where: str) -> tuple[float, float]:
    try:
        w, h = (float(v) for v in size)
    except (TypeError, ValueError):
        raise UserError(f"{where}: world size must be two numbers (width_m height_m), got {size!r}") from None
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise UserError(f"{where}: world size must be positive (width_m height_m), got {w:g} x {h:g}")
    for side in (w, h):
        limits.WORLD_SIZE.check(side, f"{where}: world size")
    return w, h


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------

def stage_world_path(name: str) -> Path | None:
    """stage/<name>.png under the data root, if present (cave, hospital_section)."""
    if name not in STAGE_WORLDS:
        return None
    path = find_data("stage", f"{name}.png")
    return path if path is not None and path.is_file() else None


def with_boundary(occ: np.ndarray) -> np.ndarray:
    """The bitmap with its outermost ring of pixels occupied (Stage's `boundary 1`)."""
    occ = np.array(occ, dtype=bool, copy=True)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return occ


def load_world(path_or_name: str | Path, size: tuple[float, float] | None = None, *, boundary: bool = True) -> World:
    """A built-in world by name ('cave', 'office') or a black/white bitmap file.

    size: (width_m, height_m). Default for a file: Stage's sizes for cave.png (16 x 16)
    and hospital_section.png (45.25 x 18.45, the paper's world files), else 0.05 m per pixel. For a built-in world it
    stretches the generated bitmap.
    boundary: give a bitmap file Stage's boundary wall (its outermost pixels occupied); the
    built-in worlds have walls of their own.
    """
    if isinstance(path_or_name, str) and path_or_name in BUILTIN_WORLDS:
        world = _builtin(path_or_name)
        if size is None:
            return world
        return World(world.occupied.copy(), _check_size(size, path_or_name), world.name)
    path = Path(path_or_name)
    occ = _read_bitmap(path)
    if boundary:
        occ = with_boundary(occ)
    if size is None:
        h, w = occ.shape
        size = STAGE_SIZES_M.get(path.name.lower(), (w * DEFAULT_PIXEL_M, h * DEFAULT_PIXEL_M))
    return World(occ, _check_size(size, str(path)), path.stem)


def _read_bitmap(path: Path) -> np.ndarray:
    """Occupied = darker than 50% grey and not transparent."""
    from PIL import Image, UnidentifiedImageError
    if not path.is_file():
        raise UserError(f"world bitmap not found: {path}")
    try:
        with Image.open(path) as im:
            im.load()
            grey, alpha = _grey_and_alpha(im)
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise UserError(f"{path}: not a readable image ({exc.__class__.__name__}: {exc})".splitlines()[0]) from None
    return (grey < 0.5) & (alpha >= 0.5)


def _grey_and_alpha(im) -> tuple[np.ndarray, np.ndarray]:
    """Luminance and opacity of any Pillow image, both scaled to [0, 1]."""
    if im.mode in ("I;16", "I;16L", "I;16B", "I;16N", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        top = 65535.0 if im.mode.startswith("I;16") else max(float(a.max()), 1.0)
        if im.mode == "F" and a.max() <= 1.0:
            top = 1.0
        return a / top, np.ones_like(a)
    if im.mode == "P" or im.mode == "PA":
        im = im.convert("RGBA")
    elif im.mode not in ("LA", "RGBA"):
        im = im.convert("RGBA") if "transparency" in im.info else im.convert("L")
    if im.mode == "RGBA":
        im = im.convert("LA")
    a = np.asarray(im, dtype=np.float64) / 255.0
    if a.ndim == 2:
        return a, np.ones_like(a)
    return a[..., 0], a[..., 1]


# ----------------------------------------------------------------------------------------------
# Built-in worlds (deterministic, numpy + the labelling kernel only)
# ----------------------------------------------------------------------------------------------

@lru_cache(maxsize=None)
def _builtin_cached(name: str) -> World:
    return {"cave": make_cave, "office": make_office}[name]()


def _builtin(name: str) -> World:
    world = _builtin_cached(name)
    # Callers may modify their world; the cache must not see that.
    return World(world.occupied.copy(), world.size, world.name, world.outside_occupied)


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """White noise blurred by a Gaussian (in the Fourier domain: no SciPy), unit variance."""
    noise = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0])[:, None]
    fx = np.fft.rfftfreq(shape[1])[None, :]
    kernel = np.exp(-2.0 * np.pi ** 2 * sigma_px ** 2 * (fx ** 2 + fy ** 2))
    field_ = np.fft.irfft2(np.fft.rfft2(noise) * kernel, s=shape)
    return field_ / field_.std()


def make_cave(size_m: float = 16.0, n_px: int = 500, seed: int = 2014, n_chambers: int = 11,
              clearance_m: float = 0.3) -> World:
    """A cave: chambers joined by winding tunnels (a spanning tree plus a few loops), rough walls.

    The walls are the zero level of a distance field to the tunnels and chambers, roughened
    by smooth noise and bent by a smooth domain warp. A core around every tunnel axis stays
    free, and opening the free space by `clearance_m` (erode, keep the largest region,
    dilate back) removes pockets too tight for a robot, so the result is one connected
    region with at least that clearance.
    """
    rng = np.random.default_rng(seed)
    px = size_m / n_px
    centres = _spread_points(rng, n_chambers, 2.2, size_m - 2.2, min_gap=3.2)
    edges = _tree_and_loops(centres, n_loops=3)
    xs = (np.arange(n_px) + 0.5) * px
    x, y = np.meshgrid(xs, xs[::-1])
    x = x + 0.4 * _smooth_noise(rng, x.shape, 1.2 / px)
    y = y + 0.4 * _smooth_noise(rng, x.shape, 1.2 / px)
    wall = np.full(x.shape, np.inf)     # > 0 inside rock
    axis = np.full(x.shape, np.inf)     # distance to the nearest tunnel axis
    for i, j in edges:
        d = _segment_distance(x, y, centres[i], centres[j])
        axis = np.minimum(axis, d)
        wall = np.minimum(wall, d - rng.uniform(0.5, 0.8))
    for cx, cy in centres:
        wall = np.minimum(wall, np.hypot(x - cx, y - cy) - rng.uniform(1.1, 2.0))
    wall += 0.25 * _smooth_noise(rng, x.shape, 0.35 / px) + 0.06 * _smooth_noise(rng, x.shape, 0.08 / px)
    wall = np.minimum(wall, axis - (clearance_m + 0.25))
    occ = _close_border(wall > 0, max(int(round(0.25 / px)), 1))
    # Opening after closing the border, so no passage gets pinched against it.
    occ = _close_border(_open_free_space(occ, px, clearance_m), max(int(round(0.25 / px)), 1))
    return World(occ, (size_m, size_m), "cave")


def _close_border(occ: np.ndarray, width: int) -> np.ndarray:
    occ = occ.copy()
    occ[:width, :] = occ[-width:, :] = occ[:, :width] = occ[:, -width:] = True
    return occ


def _spread_points(rng: np.random.Generator, n: int, lo: float, hi: float, min_gap: float) -> np.ndarray:
    """n random points in [lo, hi]^2 at least `min_gap` apart (dart throwing, bounded tries)."""
    pts: list[np.ndarray] = []
    for _ in range(100 * n):
        p = rng.uniform(lo, hi, 2)
        if all(np.hypot(*(p - q)) >= min_gap for q in pts):
            pts.append(p)
            if len(pts) == n:
                break
    return np.array(pts)


def _tree_and_loops(pts: np.ndarray, n_loops: int) -> list[tuple[int, int]]:
    """Edges of the minimum spanning tree of `pts` plus the `n_loops` shortest other edges."""
    n = len(pts)
    dist = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    in_tree = np.zeros(n, dtype=bool)
    in_tree[0] = True
    edges: list[tuple[int, int]] = []
    while not in_tree.all():
        d = np.where(in_tree[:, None] & ~in_tree[None, :], dist, np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        edges.append((int(i), int(j)))
        in_tree[j] = True
    used = {frozenset(e) for e in edges}
    others = sorted((dist[i, j], i, j) for i in range(n) for j in range(i + 1, n) if frozenset((i, j)) not in used)
    return edges + [(i, j) for _, i, j in others[:n_loops]]


def _segment_distance(x: np.ndarray, y: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((x - a[0]) * d[0] + (y - a[1]) * d[1]) / float(d @ d), 0.0, 1.0)
    return np.hypot(x - a[0] - t * d[0], y - a[1] - t * d[1])


def _open_free_space(occ: np.ndarray, px: float, radius: float) -> np.ndarray:
    """Keep only free space reachable by a disc of `radius` from the largest such region."""
    up = np.ascontiguousarray(occ[::-1])
    reachable = largest_region(_clearance_mask(up, px, px, True, radius))
    # Free = everything a disc of `radius` centred in the reachable region covers.
    free = ~_clearance_mask(np.ascontiguousarray(reachable), px, px, False, radius)
    return np.ascontiguousarray(~free[::-1])


class _Canvas:
    """Draw axis-aligned rectangles in world metres (y up) into an image-ordered bitmap."""

    def __init__(self, width_m: float, height_m: float, px: float):
        self.px = px
        self.occ = np.zeros((int(round(height_m / px)), int(round(width_m / px))), dtype=bool)

    def _cols(self, a: float, b: float) -> slice:
        return slice(int(round(a / self.px)), int(round(b / self.px)))

    def _rows(self, a: float, b: float) -> slice:
        h = self.occ.shape[0]
        return slice(h - int(round(b / self.px)), h - int(round(a / self.px)))

    def box(self, x0: float, y0: float, x1: float, y1: float, value: bool = True) -> None:
        self.occ[self._rows(y0, y1), self._cols(x0, x1)] = value


def make_office(width_m: float = 20.0, height_m: float = 15.0, px: float = 0.05, seed: int = 7) -> World:
    """An office floor: a main corridor, a side corridor, rooms with doorways, desks and pillars."""
    rng = np.random.default_rng(seed)
    c = _Canvas(width_m, height_m, px)
    t = 0.15                      # wall thickness
    door = 1.0
    cy0, cy1 = 6.5, 8.5           # main corridor (horizontal)
    sx0, sx1 = 12.0, 14.0         # side corridor (down from the main one)
    c.box(0, 0, width_m, t)
    c.box(0, height_m - t, width_m, height_m)
    c.box(0, 0, t, height_m)
    c.box(width_m - t, 0, width_m, height_m)
    c.box(0, cy1, width_m, cy1 + t)          # north corridor wall
    c.box(0, cy0 - t, sx0, cy0)              # south corridor wall, west part
    c.box(sx1, cy0 - t, width_m, cy0)        # south corridor wall, east part
    c.box(sx0 - t, 0, sx0, cy0)              # side corridor walls
    c.box(sx1, 0, sx1 + t, cy0)

    def rooms(x_start: float, x_end: float, y0: float, y1: float, door_y0: float, door_y1: float,
              min_w: float, max_w: float) -> list[tuple[float, float]]:
        """Split [x_start, x_end] into rooms; each gets a doorway in its corridor-facing wall."""
        edges = [x_start]
        while x_end - edges[-1] > max_w:
            edges.append(edges[-1] + rng.uniform(min_w, max_w))
        if x_end - edges[-1] < min_w and len(edges) > 1:
            edges.pop()
        edges.append(x_end)
        for a in edges[1:-1]:
            c.box(a, y0, a + t, y1)
        spans = list(zip(edges[:-1], edges[1:]))
        for a, b in spans:
            d0 = rng.uniform(a + 0.4, b - door - 0.4)
            c.box(d0, door_y0, d0 + door, door_y1, value=False)
        return spans

    north = rooms(0.0, width_m, cy1 + t, height_m, cy1, cy1 + t, 3.0, 5.0)
    rooms(0.0, sx0, 0.0, cy0 - t, cy0 - t, cy0, 3.0, 4.5)
    # East of the side corridor: two rooms stacked, doors into the side corridor.
    c.box(sx1, 3.2, width_m, 3.2 + t)
    for y_door in (1.2, 4.4):
        c.box(sx1, y_door, sx1 + t, y_door + door, value=False)
    # A door between neighbouring north rooms makes loops, as in real buildings.
    a = north[0][1]
    c.box(a, 12.0, a + t, 12.0 + door, value=False)
    # Furniture: a desk block in each north room, clear of walls and doors by >= 0.8 m.
    for a, b in north:
        if b - a >= 3.5:
            xm = 0.5 * (a + b) + rng.uniform(-0.3, 0.3)
            c.box(xm - 0.6, 11.6, xm + 0.6, 12.4)
    for x in (4.0, 8.0, 16.0):               # pillars in the main corridor
        c.box(x, 7.35, x + 0.3, 7.65)
    c.box(15.5, 0.8, 17.5, 1.6)              # a table in the south-east room
    return World(c.occ, (width_m, height_m), "office")
