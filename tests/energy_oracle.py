"""The sensor models' ray energies written out from the paper's equations, apart from the package.

Independent of the code under test: nothing here imports `slam_ogm.model.factors` or the model
kernels; only the plain float fields of `SensorModel` (its constants) and the ray graph's
arrays (cells, return flag, range, cell distances) are read. Each model is a function of a
ray's WHOLE labelling x (sensor first), as the equations state it - not the first-hit tables
the package builds - so a slip in those tables (or in the parameter vector the kernels read)
shows up as a difference.

PCSM (eq. 26), ray with a return: 1 if x = [0 ... 0 1] ("all free but last", R1),
900 if x = [0 ... 0] ("all free", R2), 1000 otherwise; a ray without a return (the paper's
extension here): e_miss_free if all free, 1000 otherwise. The constants are the model's fields.

GSM (eq. 25): -log p(z | x) = (zbar(x) - z)^2 / (2 sigma^2) + log(sqrt(2 pi) sigma), zbar(x)
the distance from the sensor to the first occupied cell (eq. 31's delta(m)); a hit ray with
no occupied cell costs `gsm_free_energy` (eq. 27's "otherwise", a constant the paper leaves
open); a no-return ray is read as z = its traced length, so all free is a perfect match.

BEAM (Thrun's beam mixture, `beam_energy`): -log p(z | first occupied cell at zbar(x)) with a
hit (normal, sigma(r) = sigma0 + sigma1 r with a cell term in quadrature), short, max-range and
random component, plus a constant (log of an upper bound on p) that keeps energies >= 0.

`pcsm_scans_energy` (end of file) goes further: it traces a log's beams itself (exact segment / grid-line
intersection) and reads nothing of the package at all, for eq. 26 over whole scans.

Adding a model: write `def my_model(model, x, hit, z, dist) -> float` and add it to RAY_ENERGY.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def pcsm_ray_energy(model, x: np.ndarray, hit: bool, z: float, dist: np.ndarray) -> float:
    """Eq. 26 with the model's constants (paper: 1 / 900 / 1000)."""
    occupied = [i for i, v in enumerate(x) if v]
    if hit:
        if occupied == [len(x) - 1]:
            return model.e_hit_last   # R1: all free but the last
        if not occupied:
            return model.e_hit_free   # R2: all free
        return model.e_other          # otherwise
    return model.e_miss_free if not occupied else model.e_other


def gsm_ray_energy(model, x: np.ndarray, hit: bool, z: float, dist: np.ndarray) -> float:
    """Eq. 25 as an energy: the negative log of the Gaussian density of z around zbar(x)."""
    sigma = model.sigma
    log_norm = math.log(math.sqrt(2.0 * math.pi) * sigma)
    occupied = [i for i, v in enumerate(x) if v]
    if not occupied:
        return model.gsm_free_energy if hit else log_norm
    zbar = dist[occupied[0]]
    return (zbar - z) ** 2 / (2.0 * sigma ** 2) + log_norm


def beam_energy(hit: bool, z: float, d: float | None, *, w_hit, w_short, w_max, w_rand, sigma0, sigma1, lambda_short,
           z_max, cell_sigma, hit_scale=1.0, resolution=1.0, hit_shape="normal", chord=0.0) -> float:
    """-log p(z | first occupied cell at d, its chord `chord` metres long) + the offset, from the beam
    model's equations (model/sensor.py's docstring)."""
    total = w_hit + w_short + w_max + w_rand
    w_hit, w_short, w_max, w_rand = (w / total for w in (w_hit, w_short, w_max, w_rand))
    cell = cell_sigma * resolution

    def sigma(r):
        return math.sqrt((hit_scale * (sigma0 + sigma1 * r)) ** 2 + cell ** 2)

    def normal(x, s):
        return math.exp(-x * x / (2 * s * s)) / (math.sqrt(2 * math.pi) * s)

    def phi_cdf(x):
        return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))

    s_min = sigma(0.0) or sigma(0.1)
    hit_top = 1 / (math.sqrt(2 * math.pi) * s_min) if hit_shape == "normal" else 1 / (0.25 * resolution)
    top = w_hit * hit_top + w_short * lambda_short + w_rand / z_max + w_max / (math.sqrt(2 * math.pi) * sigma(z_max))
    offset = max(math.log(top), 0.0)
    if hit:
        if d is None:
            p = w_short * lambda_short * math.exp(-lambda_short * z) + w_rand / z_max + w_max * normal(z - z_max,
                                                                                                      sigma(z_max))
        elif hit_shape == "normal":
            p = w_hit * normal(z - d, sigma(z)) + w_rand / z_max
            if z < d:
                p += w_short * lambda_short * math.exp(-lambda_short * z)
        else:  # the chord [a, b] of the first occupied cell, a uniform blurred by the sensor's noise
            a, b = d - chord / 2, d + chord / 2
            s = math.sqrt((hit_scale * (sigma0 + sigma1 * z)) ** 2 + (0.05 * resolution) ** 2)
            p = w_hit * (phi_cdf((z - a) / s) - phi_cdf((z - b) / s)) / max(b - a, 0.25 * resolution) + w_rand / z_max
            if z < a:
                p += w_short * lambda_short * math.exp(-lambda_short * z)
    else:
        if d is None:
            p = w_hit + w_max
        else:
            p = w_max + w_hit * 0.5 * math.erfc((z_max - d) / (sigma(d) * math.sqrt(2)))
    return offset - math.log(p)


def beam_ray_energy(model, x: np.ndarray, hit: bool, z: float, dist: np.ndarray, resolution: float = 1.0,
                    chords: np.ndarray | None = None) -> float:
    occupied = [i for i, v in enumerate(x) if v]
    fields = {k: getattr(model, k) for k in ("w_hit", "w_short", "w_max", "w_rand", "sigma0", "sigma1",
                                            "lambda_short", "z_max", "cell_sigma", "hit_scale", "hit_shape")}
    chord = float(chords[occupied[0]]) if (occupied and chords is not None) else 0.0
    return beam_energy(hit, z, dist[occupied[0]] if occupied else None, resolution=resolution, chord=chord, **fields)


RAY_ENERGY = {"pcsm": pcsm_ray_energy, "gsm": gsm_ray_energy, "beam": beam_ray_energy}


def ray_inputs(graph, f: int) -> tuple[np.ndarray, bool, float, np.ndarray]:
    """(cells, hit, z, distances in metres) of ray f, read straight from the graph's arrays."""
    start, end = int(graph.ray_ptr[f]), int(graph.ray_ptr[f + 1])
    dist = graph.ray_dist[start:end].astype(np.float64) * float(graph.dist_scale)
    return graph.ray_cells[start:end], bool(graph.hit[f]), float(graph.ray_range[f]), dist


def ray_chords(graph, f: int) -> np.ndarray:
    """Chord lengths (m) of ray f's cells: 255 units are a cell's diagonal (raytrace's fixed point)."""
    start, end = int(graph.ray_ptr[f]), int(graph.ray_ptr[f + 1])
    return graph.ray_chord[start:end].astype(np.float64) * graph.grid.resolution * math.sqrt(2.0) / 255.0


def ray_energy(graph, model, f: int, x_ray: np.ndarray) -> float:
    """theta_f of ray f for the labelling x_ray of its own cells (sensor first)."""
    _, hit, z, dist = ray_inputs(graph, f)
    if model.kind == "beam":  # its cell term is in cells: the grid's resolution is part of the model
        return beam_ray_energy(model, np.asarray(x_ray), hit, z, dist, float(graph.grid.resolution),
                               ray_chords(graph, f))
    return RAY_ENERGY[model.kind](model, np.asarray(x_ray), hit, z, dist)


def oracle_energy(graph, model, labels: np.ndarray) -> float:
    """sum_f theta_f(x_f) of a labelling (N,) of the grid's cells."""
    labels = np.asarray(labels).reshape(-1)
    total = 0.0
    for f in range(graph.n_rays):
        cells, _, _, _ = ray_inputs(graph, f)
        total += ray_energy(graph, model, f, labels[cells])
    return total


def ray_table(graph, model, f: int, bits: np.ndarray) -> np.ndarray:
    """theta_f of every row of `bits` ((K, n) 0/1 labellings of ray f's cells, sensor first):
    the table `slam_ogm.solvers.gtsam_discrete.ray_graph_to_gtsam` takes as `ray_table`."""
    return np.array([ray_energy(graph, model, f, row) for row in bits])


# ----------------------------------------------------------------------------------------------
# Eq. 26 over a whole log, apart from the package's tracing too
#
# `oracle_energy` above takes each ray's cells from the package's own tracer (graph.ray_cells): it
# checks the factors, not which cells a ray covers. `pcsm_scans_energy` traces the beams itself, by
# the exact intersection of each beam's segment with the grid lines (plain Python floats, no DDA,
# nothing imported from slam_ogm), and applies eq. 26 to the labels of those cells. Its rules:
#   - a valid reading r is a hit when r < max_range and r <= usable_range; a hit is traced r metres,
#     any other beam usable_range metres ("no return", free space to the usable range);
#   - the segment is clipped to the grid [0, nx] x [0, ny] (cell units); a beam wholly outside it has
#     no factor; the ray's cells are those the clipped segment crosses for a positive length, in order
#     from the sensor, the cell that holds the segment's end point last (cells are half-open,
#     [ix, ix + 1); however short its chord: the end cell always belongs to the ray);
#   - a hit whose reading lies beyond the grid's edge: the reflecting cell is not a cell of the map,
#     the cells the map has are all cells the beam passed through. Its eq. 26 energy is the least over
#     the unmapped cells beyond the edge: all mapped cells free -> R1 completed outside the map
#     (e_hit_last), any occupied -> "otherwise" (e_other). It is NOT R2: charging e_hit_free for a
#     labelling that is exactly what the beam saw (free to the edge) treats the grid's edge as the wall.
# ----------------------------------------------------------------------------------------------

def crossed_cells(u0: float, v0: float, u1: float, v1: float, nx: int, ny: int):
    """Flat cells (iy * nx + ix) the segment (u0, v0)-(u1, v1) (cell units) crosses inside [0, nx] x [0, ny],
    sensor first, with their chords (cells); and t_out, the fraction of the segment inside (1: its end
    point is in the grid). (None, None, 0.0) for a segment that misses the grid."""
    du, dv = u1 - u0, v1 - v0
    t_in, t_out = 0.0, 1.0
    for p, q in ((-du, u0), (du, nx - u0), (-dv, v0), (dv, ny - v0)):
        if p == 0.0:
            if q < 0.0:
                return None, None, 0.0
        elif p < 0.0:
            t_in = max(t_in, q / p)
        else:
            t_out = min(t_out, q / p)
    if t_in > t_out:
        return None, None, 0.0
    ts = {t_in, t_out}
    for d, s in ((du, u0), (dv, v0)):  # every grid line the segment meets, as a fraction of it
        if d != 0.0:
            lo, hi = sorted((s + t_in * d, s + t_out * d))
            ts.update(t for t in ((k - s) / d for k in range(math.ceil(lo), math.floor(hi) + 1)) if t_in < t < t_out)
    ts = sorted(ts)
    length = math.hypot(du, dv)

    def cell_at(t):
        ix = min(max(math.floor(u0 + t * du), 0), nx - 1)
        iy = min(max(math.floor(v0 + t * dv), 0), ny - 1)
        return iy * nx + ix

    cells, chords = [], []
    for ta, tb in itertools.pairwise(ts):
        if tb > ta:
            c = cell_at(0.5 * (ta + tb))
            if cells and cells[-1] == c:
                chords[-1] += (tb - ta) * length
            else:
                cells.append(c)
                chords.append((tb - ta) * length)
    end = cell_at(t_out)  # the end point's own cell, even when it lies on a cell's near side
    if not cells or cells[-1] != end:
        cells.append(end)
        chords.append(0.0)
    return cells, chords, t_out


def pcsm_scans_rays(poses, angles, ranges, valid, max_range: float, usable_range: float, origin, resolution: float,
                    shape) -> list[tuple[int, int, list[int], bool, bool]]:
    """(scan, beam, cells, hit, reading_in_grid) of every beam with a factor, in scan order."""
    ny, nx = shape
    ox, oy = origin
    rays = []
    for t in range(len(poses)):
        px, py, heading = (float(v) for v in poses[t])
        u0, v0 = (px - ox) / resolution, (py - oy) / resolution
        for k in range(len(angles)):
            if not valid[t][k]:
                continue
            r = float(ranges[t][k])
            hit = r < max_range and r <= usable_range
            length = r if hit else float(usable_range)
            a = heading + float(angles[k])
            cells, _, t_out = crossed_cells(u0, v0, u0 + length * math.cos(a) / resolution,
                                            v0 + length * math.sin(a) / resolution, nx, ny)
            if cells:
                rays.append((t, k, cells, hit, t_out >= 1.0))
    return rays


def pcsm_scans_energy(model, poses, angles, ranges, valid, max_range: float, usable_range: float, origin,
                      resolution: float, shape, labels) -> tuple[float, list[float]]:
    """Eq. 26's sum over the beams of a log on a grid, and each ray's term (see the rules above)."""
    labels = np.asarray(labels).reshape(-1)
    per_ray = []
    for _, _, cells, hit, inside in pcsm_scans_rays(poses, angles, ranges, valid, max_range, usable_range, origin,
                                                    resolution, shape):
        x = labels[cells]
        if hit and not inside:  # the reflecting cell lies beyond the map: R1 completed outside, or otherwise
            per_ray.append(model.e_hit_last if not x.any() else model.e_other)
        else:
            per_ray.append(pcsm_ray_energy(model, x, hit, 0.0, np.zeros(len(cells))))
    return float(sum(per_ray)), per_ray
