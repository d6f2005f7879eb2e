"""2-D point-set registration: planar ICP over a grid-hash nearest-neighbour index (numba).

Scan hits become (M, 2) points; `build_grid` buckets a target set so that radius-limited
nearest-neighbour queries cost a few cells; `icp_2d` registers a source set onto it
(coarse-to-fine point-to-point, then point-to-line); `inlier_fitness` and
`translation_information` score a registration (how many points matched, how well the
matched walls pin the position). Used by the laser odometry's pre-alignment, its scoring,
and the loop closures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from ..core.scans import LaserScans

# A dense cell table larger than this would waste memory on empty space: use coarser cells.
_MAX_GRID_CELLS = 4_000_000
# A neighbourhood is a line if its spread across is below this fraction of its spread along.
_MAX_FLATNESS = 0.1
# Point-to-point stages whose radius spans more cells than this each way use a coarser index.
_COARSE_REACH = 4


# ----------------------------------------------------------------------------------------------
# Scan points
# ----------------------------------------------------------------------------------------------

def scan_points_2d(scans: LaserScans, index: int, max_range: float, min_range: float = 0.0) -> np.ndarray:
    """(M, 2) hit end points of one scan in its sensor frame, ranges in [min_range, max_range)."""
    r = scans.ranges[index].astype(np.float64)
    keep = scans.valid[index] & (r < scans.max_range) & (r >= min_range) & (r < max_range)  # hit, in range
    r, a = r[keep], scans.angles[keep]
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def transform_points(pose, points: np.ndarray) -> np.ndarray:
    """(M, 2) points moved from the frame of `pose` to its parent frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    x, y = points[:, 0], points[:, 1]
    return np.column_stack([pose[0] + c * x - s * y, pose[1] + s * x + c * y])


# ----------------------------------------------------------------------------------------------
# Grid-hash nearest neighbours and 2-D ICP (numba)
# ----------------------------------------------------------------------------------------------

class PointGrid(NamedTuple):
    """Points bucketed in a dense grid over their bounding box (CSR: cell -> point indices)."""

    points: np.ndarray   # (N, 2) float64
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int
    start: np.ndarray    # (nx*ny + 1,) int64
    order: np.ndarray    # (N,) int64, point indices grouped by cell


@njit(cache=True)
def _bucket(points, x0, y0, cell, nx, ny):
    n = points.shape[0]
    cell_of = np.empty(n, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for i in range(n):
        cx = min(int((points[i, 0] - x0) / cell), nx - 1)
        cy = min(int((points[i, 1] - y0) / cell), ny - 1)
        cell_of[i] = cx * ny + cy
        start[cell_of[i] + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[cell_of[i]]] = i
        fill[cell_of[i]] += 1
    return start, order


def build_grid(points: np.ndarray, cell: float) -> PointGrid:
    """Index (N, 2) points for radius-limited nearest-neighbour queries.

    Any query radius works; a query looks at ceil(radius / cell) cells around it each way.
    """
    points = np.ascontiguousarray(points, dtype=np.float64)
    if len(points) == 0:
        return PointGrid(points.reshape(0, 2), 0.0, 0.0, float(cell), 1, 1, np.zeros(2, np.int64),
                         np.zeros(0, np.int64))
    lo, hi = points.min(axis=0), points.max(axis=0)
    extent = float(np.max(hi - lo))
    cell = max(float(cell), extent / math.sqrt(_MAX_GRID_CELLS))
    nx = int((hi[0] - lo[0]) / cell) + 1
    ny = int((hi[1] - lo[1]) / cell) + 1
    start, order = _bucket(points, lo[0], lo[1], cell, nx, ny)
    return PointGrid(points, float(lo[0]), float(lo[1]), cell, nx, ny, start, order)


@njit(cache=True)
def _nearest_one(qx, qy, points, x0, y0, cell, nx, ny, start, order, radius):
    """Index of the nearest point within `radius` of (qx, qy) and its squared distance (-1 if none).

    Cells are searched in rings around the query's cell, stopping once the next ring is
    farther than the best point so far: the nearest wall point is usually in the first ring,
    however wide the radius.
    """
    reach = int(math.ceil(radius / cell))
    fx = (qx - x0) / cell
    fy = (qy - y0) / cell
    if fx < -reach or fy < -reach or fx >= nx + reach or fy >= ny + reach:
        return -1, 0.0
    cx, cy = int(math.floor(fx)), int(math.floor(fy))
    best, best_d2 = -1, radius * radius
    for ring in range(reach + 1):
        # Points of this ring and beyond are at least (ring - 1) cells away from the query.
        if ring > 1 and best >= 0 and best_d2 <= ((ring - 1) * cell) ** 2:
            break
        for i in range(max(cx - ring, 0), min(cx + ring, nx - 1) + 1):
            edge_row = i == cx - ring or i == cx + ring
            step = 1 if edge_row else 2 * ring
            j = cy - ring
            while j <= cy + ring:
                if 0 <= j < ny:
                    c = i * ny + j
                    for k in range(start[c], start[c + 1]):
                        p = order[k]
                        dx = points[p, 0] - qx
                        dy = points[p, 1] - qy
                        d2 = dx * dx + dy * dy
                        if d2 <= best_d2:
                            best, best_d2 = p, d2
                j += step if step > 0 else 1
    return best, best_d2


@njit(cache=True)
def _inlier_stats(src, pose, points, x0, y0, cell, nx, ny, start, order, radius):
    """(number of src points, moved by pose, with a target point within radius; their RMS distance)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    n_in, sse = 0, 0.0
    for i in range(src.shape[0]):
        qx = pose[0] + c * src[i, 0] - s * src[i, 1]
        qy = pose[1] + s * src[i, 0] + c * src[i, 1]
        k, d2 = _nearest_one(qx, qy, points, x0, y0, cell, nx, ny, start, order, radius)
        if k >= 0:
            n_in += 1
            sse += d2
    return n_in, math.sqrt(sse / n_in) if n_in > 0 else math.inf


@njit(cache=True)
def _icp_point_to_point(src, init, points, x0, y0, cell, nx, ny, start, order, radii, max_iter, tol):
    """Planar point-to-point ICP: closed-form rigid fit to nearest neighbours, coarse to fine radii.

    Each iteration solves the 2-D Procrustes problem from the original source points, so
    the pose never accumulates rounding from incremental updates.
    """
    pose = init.copy()
    n = src.shape[0]
    for stage in range(radii.shape[0]):
        radius = radii[stage]
        for _ in range(max_iter):
            c, s = math.cos(pose[2]), math.sin(pose[2])
            m = 0
            spx = spy = sqx = sqy = 0.0
            sxx = sxy = syx = syy = 0.0
            for i in range(n):
                px, py = src[i, 0], src[i, 1]
                k, _d2 = _nearest_one(pose[0] + c * px - s * py, pose[1] + s * px + c * py,
                                      points, x0, y0, cell, nx, ny, start, order, radius)
                if k < 0:
                    continue
                qx, qy = points[k, 0], points[k, 1]
                m += 1
                spx += px
                spy += py
                sqx += qx
                sqy += qy
                sxx += px * qx
                sxy += px * qy
                syx += py * qx
                syy += py * qy
            if m < 3:
                break
            mpx, mpy, mqx, mqy = spx / m, spy / m, sqx / m, sqy / m
            hxx = sxx - m * mpx * mqx
            hxy = sxy - m * mpx * mqy
            hyx = syx - m * mpy * mqx
            hyy = syy - m * mpy * mqy
            th = math.atan2(hxy - hyx, hxx + hyy)
            ct, st = math.cos(th), math.sin(th)
            tx = mqx - (ct * mpx - st * mpy)
            ty = mqy - (st * mpx + ct * mpy)
            dth = math.atan2(math.sin(th - pose[2]), math.cos(th - pose[2]))
            step = math.hypot(tx - pose[0], ty - pose[1]) + abs(dth) * radius
            pose[0], pose[1], pose[2] = tx, ty, th
            if step < tol:
                break
    return pose


@njit(cache=True)
def _line_normal(points, x0, y0, cell, nx, ny, start, order, p, radius, max_flatness):
    """Unit normal of the local line through point p (PCA of its neighbours within radius).

    ok is False where the neighbourhood is too small or not line-like (smaller/larger
    spread eigenvalue above max_flatness), e.g. at corners and on clutter.
    """
    reach = int(math.ceil(radius / cell))
    r2 = radius * radius
    qx, qy = points[p, 0], points[p, 1]
    cx = min(int((qx - x0) / cell), nx - 1)
    cy = min(int((qy - y0) / cell), ny - 1)
    m = 0
    sx = sy = sxx = sxy = syy = 0.0
    for i in range(max(cx - reach, 0), min(cx + reach, nx - 1) + 1):
        for j in range(max(cy - reach, 0), min(cy + reach, ny - 1) + 1):
            c = i * ny + j
            for k in range(start[c], start[c + 1]):
                o = order[k]
                dx = points[o, 0] - qx
                dy = points[o, 1] - qy
                if dx * dx + dy * dy <= r2:
                    m += 1
                    sx += dx
                    sy += dy
                    sxx += dx * dx
                    sxy += dx * dy
                    syy += dy * dy
    if m < 3:
        return False, 0.0, 0.0
    mx, my = sx / m, sy / m
    a, b, d = sxx / m - mx * mx, sxy / m - mx * my, syy / m - my * my
    half_tr = 0.5 * (a + d)
    disc = math.sqrt(max(half_tr * half_tr - (a * d - b * b), 0.0))
    small, large = half_tr - disc, half_tr + disc
    if large <= 0 or small > max_flatness * large:
        return False, 0.0, 0.0
    # Eigenvector of the small eigenvalue: the direction across the line.
    vx, vy = b, small - a
    if abs(vx) + abs(vy) < 1e-12:
        vx, vy = small - d, b
    norm = math.hypot(vx, vy)
    if norm == 0:
        return False, 0.0, 0.0
    return True, vx / norm, vy / norm


@njit(cache=True)
def _normal_information(src, pose, points, x0, y0, cell, nx, ny, start, order, radius, normal_radius,
                        max_flatness):
    """sum(n n^T) over source points (moved by pose) matched to a target point on a line, and the count."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out = np.zeros(4)
    for i in range(src.shape[0]):
        qx = pose[0] + c * src[i, 0] - s * src[i, 1]
        qy = pose[1] + s * src[i, 0] + c * src[i, 1]
        k, _d2 = _nearest_one(qx, qy, points, x0, y0, cell, nx, ny, start, order, radius)
        if k < 0:
            continue
        ok, n0, n1 = _line_normal(points, x0, y0, cell, nx, ny, start, order, k, normal_radius, max_flatness)
        if ok:
            out[0] += n0 * n0
            out[1] += n0 * n1
            out[2] += n1 * n1
            out[3] += 1.0
    return out


@njit(cache=True)
def _solve3(h, g):
    """x with h x = g for a symmetric positive definite 3x3 h (Cramer's rule; no LAPACK needed)."""
    a, b, c = h[0, 0], h[0, 1], h[0, 2]
    d, e, f = h[1, 1], h[1, 2], h[2, 2]
    co0 = d * f - e * e
    co1 = c * e - b * f
    co2 = b * e - c * d
    det = a * co0 + b * co1 + c * co2
    x = np.empty(3)
    x[0] = (g[0] * co0 + g[1] * co1 + g[2] * co2) / det
    x[1] = (g[0] * co1 + g[1] * (a * f - c * c) + g[2] * (b * c - a * e)) / det
    x[2] = (g[0] * co2 + g[1] * (b * c - a * e) + g[2] * (a * d - b * b)) / det
    return x


@njit(cache=True)
def _icp_point_to_line(src, init, points, x0, y0, cell, nx, ny, start, order, radius, max_iter, tol, huber,
                       line_radius, max_flatness):
    """Planar point-to-line ICP (Gauss-Newton on distances to the target's local lines).

    Point-to-point ICP stalls where evenly spaced wall points pair up one sample off;
    distances to lines have no such false minima and converge in a few steps. A tiny
    damping keeps the step finite along a corridor, where the lines leave it free.
    A target point's line (PCA within line_radius) is worked out the first time a source
    point matches it: submaps hold ten times more points than a scan matches.
    """
    pose = init.copy()
    normals = np.zeros((points.shape[0], 2))
    state = np.zeros(points.shape[0], np.int8)   # 0 not known yet, 1 on a line, 2 no line
    h = np.zeros((3, 3))
    g = np.zeros(3)
    for _ in range(max_iter):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        h[:, :] = 0.0
        g[:] = 0.0
        m = 0
        for i in range(src.shape[0]):
            px, py = src[i, 0], src[i, 1]
            qx = pose[0] + c * px - s * py
            qy = pose[1] + s * px + c * py
            k, _d2 = _nearest_one(qx, qy, points, x0, y0, cell, nx, ny, start, order, radius)
            if k < 0:
                continue
            if state[k] == 0:
                on_line, normals[k, 0], normals[k, 1] = _line_normal(points, x0, y0, cell, nx, ny, start, order, k,
                                                                     line_radius, max_flatness)
                state[k] = 1 if on_line else 2
            if state[k] != 1:
                continue
            n0, n1 = normals[k, 0], normals[k, 1]
            r = n0 * (qx - points[k, 0]) + n1 * (qy - points[k, 1])
            j0, j1, j2 = n0, n1, n0 * (-s * px - c * py) + n1 * (c * px - s * py)
            w = 1.0 if abs(r) <= huber else huber / abs(r)
            h[0, 0] += w * j0 * j0
            h[0, 1] += w * j0 * j1
            h[0, 2] += w * j0 * j2
            h[1, 1] += w * j1 * j1
            h[1, 2] += w * j1 * j2
            h[2, 2] += w * j2 * j2
            g[0] += w * j0 * r
            g[1] += w * j1 * r
            g[2] += w * j2 * r
            m += 1
        if m < 3:
            break
        h[1, 0], h[2, 0], h[2, 1] = h[0, 1], h[0, 2], h[1, 2]
        damping = 1e-6 * (h[0, 0] + h[1, 1] + h[2, 2])
        for a in range(3):
            h[a, a] += damping
        step = _solve3(h, g)
        pose[0] -= step[0]
        pose[1] -= step[1]
        pose[2] -= step[2]
        if math.hypot(step[0], step[1]) + abs(step[2]) * radius < tol:
            break
    return pose


def translation_information(source: np.ndarray, pose, target: PointGrid, distance: float,
                            normal_radius: float = 0.25, max_flatness: float = _MAX_FLATNESS) -> np.ndarray:
    """(2, 2) mean n n^T of the wall normals that the registered source points lie on, in the
    source (sensor) frame: what each matched point tells about the translation.

    Its trace is 1 when any point matched a wall; the eigenvalues are 0.5 each for walls in
    all directions, and (1, 0) in a straight corridor, where sliding along the walls changes
    nothing, so a match says nothing about the position along it. Zero if nothing matched.
    """
    if len(source) == 0 or len(target.points) < 3:
        return np.zeros((2, 2))
    sums = _normal_information(np.ascontiguousarray(source, dtype=np.float64), np.asarray(pose, dtype=np.float64),
                               target.points, target.x0, target.y0, target.cell, target.nx, target.ny,
                               target.start, target.order, float(distance), float(normal_radius),
                               float(max_flatness))
    if sums[3] == 0:
        return np.zeros((2, 2))
    h = np.array([[sums[0], sums[1]], [sums[1], sums[2]]]) / sums[3]
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    return rot.T @ h @ rot


def translation_observability(information: np.ndarray) -> float:
    """Smallest eigenvalue of a translation_information: 0 (corridor) to 0.5 (well pinned)."""
    return float(np.linalg.eigvalsh(information)[0])


@dataclass(frozen=True)
class Registration2D:
    """Result of a 2-D ICP: pose of the source frame in the target frame, and its quality."""

    pose: np.ndarray
    fitness: float      # fraction of source points with a target point within the inlier distance
    rmse: float         # RMS distance of those inliers (m)
    n_points: int


def inlier_fitness(source: np.ndarray, pose, target: PointGrid, distance: float) -> tuple[float, float]:
    """(fraction of source points, moved by pose, within `distance` of the target; inlier RMS)."""
    if len(source) == 0 or len(target.points) == 0:
        return 0.0, math.inf
    n_in, rmse = _inlier_stats(np.ascontiguousarray(source, dtype=np.float64), np.asarray(pose, dtype=np.float64),
                               target.points, target.x0, target.y0, target.cell, target.nx, target.ny,
                               target.start, target.order, float(distance))
    return n_in / len(source), rmse


def icp_2d(source: np.ndarray, target: PointGrid, initial_guess, radii=(1.0, 0.5, 0.25, 0.1),
           inlier_distance: float = 0.1, max_iterations: int = 30, tolerance: float = 1e-4,
           line_radius: float = 0.25, coarse_tolerance: float = 0.0) -> Registration2D:
    """Register (M, 2) source points onto an indexed target, starting from initial_guess (x, y, theta).

    `radii` is the coarse-to-fine schedule of correspondence distances: point-to-point
    stages pull in a rough guess (they need no target structure), then a point-to-line
    stage at the last radius settles the pose exactly. line_radius: neighbourhood (m) that
    defines a target point's line; 0 skips the point-to-line stage. coarse_tolerance: the
    stages before the last stop once a step moves less than this fraction of their radius
    (they only have to bring the pose within reach of the next one); 0: `tolerance` everywhere.
    """
    source = np.ascontiguousarray(source, dtype=np.float64)
    init = np.asarray(initial_guess, dtype=np.float64).copy()
    if len(source) < 3 or len(target.points) < 3:
        return Registration2D(init, 0.0, math.inf, len(source))
    pose = init
    for radius in radii:
        # A query scans (2 ceil(radius / cell) + 1)^2 cells: wide radii search a coarser index.
        t = target if radius <= _COARSE_REACH * target.cell else build_grid(target.points, radius / 2)
        # A coarse stage only has to bring the pose within reach of the next, finer one.
        tol = float(tolerance) if radius == radii[-1] else max(float(tolerance), coarse_tolerance * radius)
        pose = _icp_point_to_point(source, pose, t.points, t.x0, t.y0, t.cell, t.nx, t.ny, t.start, t.order,
                                   np.array([float(radius)]), int(max_iterations), tol)
    if line_radius > 0:
        t = target
        pose = _icp_point_to_line(source, pose, t.points, t.x0, t.y0, t.cell, t.nx, t.ny, t.start, t.order,
                                  float(radii[-1]), int(max_iterations), float(tolerance), float(radii[-1]) / 2,
                                  float(line_radius), _MAX_FLATNESS)
    fitness, rmse = inlier_fitness(source, pose, target, inlier_distance)
    return Registration2D(pose, fitness, rmse, len(source))


def icp_schedule(start: float, finest: float) -> tuple[float, ...]:
    """Correspondence distances halving from `start` down to `finest`."""
    radii = [max(start, finest)]
    while radii[-1] / 2 > finest:
        radii.append(radii[-1] / 2)
    if radii[-1] > finest:
        radii.append(finest)
    return tuple(radii)
