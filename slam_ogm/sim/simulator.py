"""A small Stage-like simulator: a SICK-style laser, a wander controller and wheel odometry.

Ranges are cast exactly on the world's bitmap (Amanatides–Woo traversal of its pixels),
so a range is the distance from the sensor to the boundary of the first occupied pixel.
The laser sits at the robot origin: scan poses are robot poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit
from tqdm import tqdm

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..core.se2 import integrate_motions, relative_motions
from .worlds import World, clear_at, largest_region, load_world

_CHUNK_STEPS = 100  # simulation steps per kernel call, so a progress bar can move


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LaserConfig:
    """Stage's SICK LMS200 model; 12.5 Hz makes 2 minutes ~270,000 readings, as in the paper.

    Range noise: a reading r becomes r + (noise_sigma + noise_frac * r) * N(0, 1), the noise
    sigma(r) = sigma0 + sigma1 r that the beam sensor model assumes. noise_frac alone is
    Stage's `lasernoise` (every reading times N(1, noise_frac)), which also scatters the
    no-returns around max_range: those that land below it read as (false) returns, as in
    the paper's recordings. With noise_frac = 0, hits stay below max_range and no-returns
    read exactly max_range.
    """

    n_beams: int = 181
    fov: float = math.pi
    max_range: float = 8.0
    noise_sigma: float = 0.0
    rate_hz: float = 12.5
    noise_frac: float = 0.0

    def __post_init__(self) -> None:
        if int(self.n_beams) != self.n_beams or self.n_beams < 1:
            raise UserError(f"laser n_beams must be a positive integer, got {self.n_beams}")
        if not (0 < self.fov <= 2 * math.pi):
            raise UserError(f"laser fov must be in (0, 2*pi] radians, got {self.fov}")
        if not (math.isfinite(self.max_range) and self.max_range > 0):
            raise UserError(f"laser max_range must be a positive number, got {self.max_range}")
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise UserError(f"laser noise_sigma must be >= 0, got {self.noise_sigma}")
        if not (math.isfinite(self.noise_frac) and 0 <= self.noise_frac < 1):
            raise UserError(f"laser noise_frac must be in [0, 1), got {self.noise_frac}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise UserError(f"laser rate_hz must be positive, got {self.rate_hz}")

    @property
    def angles(self) -> np.ndarray:
        """(n_beams,) beam angles in the sensor frame, centred on the heading."""
        if self.n_beams == 1:
            return np.zeros(1)
        if self.fov >= 2 * math.pi - 1e-12:
            # A full circle would otherwise cast its first and last beam in the same direction.
            return -math.pi + 2 * math.pi * np.arange(self.n_beams) / self.n_beams
        return np.linspace(-self.fov / 2, self.fov / 2, self.n_beams)


@dataclass(frozen=True)
class WanderConfig:
    """Stage's `wander` controller: cruise, turn away from near obstacles, random turns."""

    cruise_speed: float = 0.4          # m/s
    avoid_speed: float = 0.05          # m/s while turning away
    avoid_turn: float = 0.6            # rad/s
    avoid_distance: float = 0.6        # m, from the sensor, inside the front sector
    front_half_angle: float = math.radians(30.0)
    avoid_hold_s: float = 1.0          # keep turning the chosen way at least this long
    random_turn_max: float = math.radians(20.0)   # rad/s
    random_turn_period_s: float = 4.0
    robot_radius: float = 0.2          # m; no pose is ever closer than this to an obstacle
    start_margin: float = 0.3          # extra clearance of the random start position
    sense_every: int = 5               # the controller looks at every n-th laser beam

    def __post_init__(self) -> None:
        for name in ("cruise_speed", "avoid_turn", "avoid_distance", "front_half_angle", "avoid_hold_s",
                     "random_turn_period_s", "robot_radius"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise UserError(f"wander {name} must be positive, got {v}")
        for name in ("avoid_speed", "random_turn_max", "start_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise UserError(f"wander {name} must be >= 0, got {v}")
        if int(self.sense_every) != self.sense_every or self.sense_every < 1:
            raise UserError(f"wander sense_every must be a positive integer, got {self.sense_every}")


@dataclass(frozen=True)
class OdometryNoise:
    """Wheel-odometry error as random walks: the spread after 1 m of travel / 1 rad of turning.

    trans_noise:         std of the distance error after 1 m, as a fraction (0.05 = 5 cm).
    rot_noise_deg_per_m: std of the heading error after 1 m of travel, degrees.
    rot_noise_frac:      std of the heading error after 1 rad of turning, as a fraction.
    Random walks keep the drift independent of the step rate.
    """

    trans_noise: float = 0.05
    rot_noise_deg_per_m: float = 2.0
    rot_noise_frac: float = 0.02

    def __post_init__(self) -> None:
        for name in ("trans_noise", "rot_noise_deg_per_m", "rot_noise_frac"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise UserError(f"odometry {name} must be >= 0, got {v}")


# ----------------------------------------------------------------------------------------------
# Ray casting
# ----------------------------------------------------------------------------------------------

@njit(cache=True, inline="always")
def _axis_step(i, size, origin, d):
    """Along one axis: (cell step, ray parameter at the next cell edge, parameter per cell) of a ray
    from `origin` in direction component `d`, now in cell i of `size` metres."""
    if d > 0:
        return 1, ((i + 1) * size - origin) / d, size / d
    if d < 0:
        return -1, (i * size - origin) / d, -size / d
    return 0, math.inf, math.inf


@njit(cache=True)
def _cast_ray(occ_up, mx, my, outside_occupied, ox, oy, angle, max_range):
    """Distance to the first occupied pixel along a ray, or max_range if none is nearer."""
    h, w = occ_up.shape
    dx = math.cos(angle)
    dy = math.sin(angle)
    width, height = w * mx, h * my
    t = 0.0
    if not (0.0 <= ox < width and 0.0 <= oy < height):
        if outside_occupied:
            return 0.0
        # Clip the ray to the bitmap's box (slab method) and start where it enters.
        t0, t1 = 0.0, math.inf
        for o, d, hi in ((ox, dx, width), (oy, dy, height)):
            if abs(d) < 1e-300:
                if not (0.0 <= o < hi):
                    return max_range
            else:
                a, b = (0.0 - o) / d, (hi - o) / d
                if a > b:
                    a, b = b, a
                t0, t1 = max(t0, a), min(t1, b)
        if t0 >= t1 or t0 >= max_range:
            return max_range
        t = t0
    px = ox + t * dx
    py = oy + t * dy
    ix = min(max(int(math.floor(px / mx)), 0), w - 1)
    iy = min(max(int(math.floor(py / my)), 0), h - 1)
    # Ray parameters (metres from the origin) at the next pixel edge crossing along x and y.
    step_x, t_max_x, t_dx = _axis_step(ix, mx, ox, dx)
    step_y, t_max_y, t_dy = _axis_step(iy, my, oy, dy)
    while True:
        if occ_up[iy, ix]:
            return t
        if t_max_x < t_max_y:
            t = t_max_x
            ix += step_x
            t_max_x += t_dx
        else:
            t = t_max_y
            iy += step_y
            t_max_y += t_dy
        if t >= max_range:
            return max_range
        if ix < 0 or ix >= w or iy < 0 or iy >= h:
            return t if outside_occupied else max_range


@njit(cache=True)
def _cast_scans(occ_up, mx, my, outside_occupied, poses, angles, max_range, out):
    """Fill out[t, k] with the range of beam k from pose t."""
    for t in range(poses.shape[0]):
        for k in range(angles.shape[0]):
            out[t, k] = _cast_ray(occ_up, mx, my, outside_occupied, poses[t, 0], poses[t, 1],
                                  poses[t, 2] + angles[k], max_range)


def cast_scans(world: World, poses: np.ndarray, laser: LaserConfig = LaserConfig()) -> np.ndarray:
    """Noise-free (T, n_beams) float64 ranges from (T, 3) poses; max_range means no return."""
    poses = np.ascontiguousarray(np.atleast_2d(np.asarray(poses, dtype=np.float64)))
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise UserError(f"poses must have shape (T, 3), got {poses.shape}")
    out = np.empty((poses.shape[0], laser.n_beams))
    mx, my = world.pixel_size
    _cast_scans(world.occ_up, mx, my, world.outside_occupied, poses, laser.angles, float(laser.max_range), out)
    return out


def finish_ranges(ranges: np.ndarray, laser: LaserConfig, rng: np.random.Generator | None = None) -> np.ndarray:
    """float32 readings with the laser's noise (see LaserConfig); hits never go below 0."""
    hit = ranges < laser.max_range
    r = ranges.copy()
    if laser.noise_frac > 0:
        if rng is None:
            raise UserError("a random generator is needed for laser noise")
        # Stage's lasernoise: every reading, no-returns included, scaled; what lands past max_range is a no-return
        sigma = laser.noise_sigma * hit + laser.noise_frac * r
        noisy = r + sigma * rng.standard_normal(r.shape)
        return np.clip(noisy, 0.0, None).astype(np.float32)
    if laser.noise_sigma > 0:
        if rng is None:
            raise UserError("a random generator is needed for laser noise")
        r[hit] += rng.normal(0.0, laser.noise_sigma, int(np.count_nonzero(hit)))
    # Below max_range in float32 too: rounding a hit at 7.99999999 m up would turn it into a no-return.
    below = np.nextafter(np.float32(laser.max_range), np.float32(0.0))
    out = np.where(hit, np.clip(r, 0.0, below), laser.max_range).astype(np.float32)
    return out


def simulate_scan(world: World, pose, laser: LaserConfig = LaserConfig(),
                  rng: np.random.Generator | None = None) -> np.ndarray:
    """(n_beams,) float32 readings of one scan from pose (x, y, theta)."""
    return finish_ranges(cast_scans(world, np.asarray(pose, dtype=np.float64).reshape(1, 3), laser), laser, rng)[0]


# ----------------------------------------------------------------------------------------------
# Wander controller
# ----------------------------------------------------------------------------------------------

# Controller state carried between kernel calls.
_X, _Y, _TH, _W_RAND, _RAND_LEFT, _AVOID_LEFT, _AVOID_DIR = range(7)


@njit(cache=True)
def _wander_steps(occ_up, mx, my, outside_occupied, state, out, k0, k1, draws, sense_angles, max_range,
                  dt, cruise, avoid_speed, avoid_turn, avoid_distance, front_half, radius,
                  random_turn_max, random_period, avoid_hold):
    """Record the pose at steps k0..k1-1 into out, then advance the robot one time step each."""
    for k in range(k0, k1):
        x, y, th = state[_X], state[_Y], state[_TH]
        out[k, 0], out[k, 1], out[k, 2] = x, y, th
        front = math.inf
        left = 0.0
        right = 0.0
        for a in sense_angles:
            r = _cast_ray(occ_up, mx, my, outside_occupied, x, y, th + a, max_range)
            if abs(a) <= front_half:
                front = min(front, r)
            if a > 0:
                left += r
            elif a < 0:
                right += r
        obstructed = front < avoid_distance
        if obstructed or state[_AVOID_LEFT] > 0:
            if state[_AVOID_LEFT] <= 0:
                # Pick the freer side once per avoidance, or the robot dithers in corners.
                state[_AVOID_DIR] = 1.0 if left >= right else -1.0
                state[_AVOID_LEFT] = avoid_hold * (1.0 + draws[k, 1])
            state[_AVOID_LEFT] -= 1.0
            v = avoid_speed
            w = avoid_turn * state[_AVOID_DIR]
        else:
            state[_RAND_LEFT] -= 1.0
            if state[_RAND_LEFT] <= 0:
                state[_W_RAND] = random_turn_max * draws[k, 0]
                state[_RAND_LEFT] = random_period
            v = cruise
            w = state[_W_RAND]
        nx = x + v * dt * math.cos(th)
        ny = y + v * dt * math.sin(th)
        if v > 0 and not clear_at(occ_up, mx, my, outside_occupied, nx, ny, radius):
            # Blocked by something the front sector missed: stay put and turn away.
            nx, ny = x, y
            if state[_AVOID_LEFT] <= 0:
                state[_AVOID_DIR] = 1.0 if left >= right else -1.0
                state[_AVOID_LEFT] = avoid_hold * (1.0 + draws[k, 1])
        nth = th + w * dt
        state[_X], state[_Y] = nx, ny
        state[_TH] = math.atan2(math.sin(nth), math.cos(nth))


def random_start(world: World, radius: float, rng: np.random.Generator) -> np.ndarray:
    """A pose (x, y, theta) at a pixel centre with `radius` clearance, in the largest such region."""
    region = largest_region(world.clearance_mask(radius))
    pts = world.pixel_centres(region)
    if len(pts) == 0:
        raise UserError(f"world {world.name or '?'}: no free space where a robot needs {radius:g} m clearance")
    x, y = pts[rng.integers(len(pts))]
    return np.array([x, y, rng.uniform(-math.pi, math.pi)])


def wander(world: World, seconds: float = 120.0, seed=0, config: WanderConfig = WanderConfig(),
           laser: LaserConfig = LaserConfig(), start=None, progress: tqdm | None = None) -> np.ndarray:
    """(T, 3) robot poses, one per laser period (T = seconds * rate_hz), from a seeded wander run.

    start: optional (x, y, theta); default a random free pose with clearance.
    """
    n = _n_steps(seconds, laser)
    rng = np.random.default_rng(seed)
    if start is None:
        start = random_start(world, config.robot_radius + config.start_margin, rng)
    else:
        start = np.asarray(start, dtype=np.float64).reshape(3)
        if not bool(world.is_clear(start[0], start[1], config.robot_radius)[0]):
            raise UserError(f"wander start {start[:2].tolist()} is closer than {config.robot_radius:g} m to an obstacle")
    draws = np.column_stack([rng.uniform(-1.0, 1.0, n), rng.uniform(0.0, 1.0, n)])
    dt = 1.0 / laser.rate_hz
    state = np.array([start[0], start[1], start[2], 0.0, 0.0, 0.0, 1.0])
    out = np.empty((n, 3))
    sense = np.ascontiguousarray(laser.angles[::config.sense_every])
    mx, my = world.pixel_size
    for k0 in range(0, n, _CHUNK_STEPS):
        k1 = min(k0 + _CHUNK_STEPS, n)
        _wander_steps(world.occ_up, mx, my, world.outside_occupied, state, out, k0, k1, draws, sense,
                      float(laser.max_range), dt, config.cruise_speed, config.avoid_speed, config.avoid_turn,
                      config.avoid_distance, config.front_half_angle, config.robot_radius,
                      config.random_turn_max, config.random_turn_period_s / dt, config.avoid_hold_s / dt)
        if progress is not None:
            progress.update(k1 - k0)
    return out


_wander = wander  # `simulate` takes a parameter named `wander`


def _n_steps(seconds: float, laser: LaserConfig) -> int:
    if not (math.isfinite(seconds) and seconds > 0):
        raise UserError(f"simulation length must be a positive number of seconds, got {seconds}")
    return max(1, int(round(seconds * laser.rate_hz)))


# ----------------------------------------------------------------------------------------------
# Odometry
# ----------------------------------------------------------------------------------------------

def simulate_odometry(truth_poses: np.ndarray, seed=0, trans_noise: float = 0.05,
                      rot_noise_deg_per_m: float = 2.0, rot_noise_frac: float = 0.02) -> np.ndarray:
    """(T, 3) drifting wheel odometry: the true relative motions with noise, composed from the first pose.

    Noise parameters are as in `OdometryNoise` (random-walk spreads per metre / per radian).
    """
    OdometryNoise(trans_noise, rot_noise_deg_per_m, rot_noise_frac)  # validates
    p = np.asarray(truth_poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise UserError(f"truth poses must have shape (T, 3) with T > 0, got {p.shape}")
    rng = np.random.default_rng(seed)
    true_motion = relative_motions(p)
    local, dth = true_motion[:, :2], true_motion[:, 2]
    dist = np.hypot(local[:, 0], local[:, 1])
    scale = 1.0 + trans_noise * rng.standard_normal(len(dist)) / np.sqrt(np.maximum(dist, 1e-12))
    local_noisy = local * np.where(dist > 0, scale, 1.0)[:, None]
    rot_sigma = np.sqrt(math.radians(rot_noise_deg_per_m) ** 2 * dist + rot_noise_frac ** 2 * np.abs(dth))
    dth_noisy = dth + rot_sigma * rng.standard_normal(len(dth))
    return integrate_motions(p[0], np.column_stack([local_noisy, dth_noisy]))


# ----------------------------------------------------------------------------------------------
# Everything together
# ----------------------------------------------------------------------------------------------

def simulate(world: World | str | Path, seconds: float = 120.0, seed: int = 0,
             laser: LaserConfig = LaserConfig(), wander: WanderConfig = WanderConfig(),
             odometry_noise: OdometryNoise = OdometryNoise(), progress: bool = True,
             pose_noise: tuple[float, float] = (0.0, 0.0)) -> LaserScans:
    """A wander run with laser scans: truth = ground truth, odometry = drifting odometry, and
    poses = ground truth, or with pose_noise = (sigma_m, sigma_deg) > 0 the ground truth plus
    independent Gaussian errors per scan (x and y each sigma_m, heading sigma_deg), as the
    output of an imperfect SLAM front end: the scans are still taken from the true poses.

    A progress bar appears on stderr if the run takes longer than a second.
    """
    sigma_m, sigma_deg = (float(v) for v in pose_noise)
    if not (math.isfinite(sigma_m) and math.isfinite(sigma_deg) and sigma_m >= 0 and sigma_deg >= 0):
        raise UserError(f"pose noise must be two numbers >= 0 (metres, degrees), got {pose_noise}")
    if not isinstance(world, World):
        world = load_world(world)
    n = _n_steps(seconds, laser)
    seeds = np.random.SeedSequence(seed).spawn(4)
    with tqdm(total=2 * n, desc=f"simulating {world.name or 'world'}", unit="step", delay=1.0,
              disable=not progress, leave=False) as bar:
        truth = _wander(world, seconds, seeds[0], wander, laser, progress=bar)
        ranges = np.empty((n, laser.n_beams))
        for k0 in range(0, n, _CHUNK_STEPS):
            k1 = min(k0 + _CHUNK_STEPS, n)
            ranges[k0:k1] = cast_scans(world, truth[k0:k1], laser)
            bar.update(k1 - k0)
    readings = finish_ranges(ranges, laser, np.random.default_rng(seeds[1]))
    odometry = simulate_odometry(truth, seeds[2], odometry_noise.trans_noise,
                                 odometry_noise.rot_noise_deg_per_m, odometry_noise.rot_noise_frac)
    poses = truth
    if sigma_m > 0 or sigma_deg > 0:
        err = np.random.default_rng(seeds[3]).standard_normal((n, 3)) * [sigma_m, sigma_m, math.radians(sigma_deg)]
        poses = truth + err
        poses[:, 2] = np.arctan2(np.sin(poses[:, 2]), np.cos(poses[:, 2]))
    return LaserScans(poses=poses, ranges=readings, angles=laser.angles, max_range=laser.max_range,
                      timestamps=np.arange(n) / laser.rate_hz, odometry=odometry, truth=truth.copy(),
                      name=f"sim-{world.name}" if world.name else "sim")
