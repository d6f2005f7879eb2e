"""A gtsam pose graph over key scans: laser and wheel odometry edges plus ICP loop closures.

Nodes are `Pose2` sensor poses keyed `X(k)` (`gtsam.symbol_shorthand.X`), one per key scan:
the first scan and every scan after the robot moved `keyframe_travel` or turned
`keyframe_turn`. Scan-to-map odometry jitters by millimetres from scan to scan without
drifting; chaining every scan of a 12.5 Hz log as independent edges would turn that jitter
into a large fake random walk. Other scans ride on the key scan before them.

Edges:
* laser odometry between consecutive key scans, its translation noise stretched along any
  direction the matched walls leave free (corridors), so there wheel odometry decides;
* wheel odometry between the same key scans, when the log has it;
* loop closures (`loop_closure.LoopFinder`: ICP against a submap of an earlier visit, gated
  by the drift that can have built up), with the same corridor stretching and a robust
  (Cauchy or Huber) kernel.

`KeyScanGraph` is the per-key-scan loop: it grows the graph in iSAM2 one key scan at a
time, so each closure search uses the poses corrected by the closures before it. The batch
`optimize_pose_graph` feeds it every key scan of a log and ends with a Levenberg-Marquardt
solve, dropping closures the solution still disagrees with (beyond `prune_chi` sigmas)
and solving again; the online front end (`online_frontend`) feeds it scan by scan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from tqdm import tqdm

from ..errors import UserError
from ..scans import LaserScans
from ..se2 import relative_motions, se2_between, se2_compose
from .icp2d import scan_points_2d
from .loop_closure import LoopClosure, LoopFinder
from .odometry import OdometryResult

ROBUST_KERNELS = ("huber", "cauchy")


@dataclass(frozen=True)
class PoseGraphConfig:
    """Key scans, noise models and loop-closure search of the pose graph.

    keyframe_travel, keyframe_turn: a new key scan after this much travel (m) or turning (rad).
    odometry_sigmas:  (translation m, heading rad) sigmas of a laser-odometry edge for no motion...
    odometry_rates:   ...growing by (m per m travelled, rad per m travelled, rad per rad turned);
                      all grow as 1/fitness (the edge's worst, floored at `min_fitness_scale`).
                      Along a direction the matched walls do not pin down (a corridor), the
                      translation sigma grows by sqrt(0.5 / information), information floored at
                      `min_information`, so wheel odometry decides the motion along corridors.
    wheel_sigmas:     wheel-odometry edges (added when the scans carry odometry), as random walks:
                      (translation sigma after 1 m, heading sigma after 1 m, heading sigma
                      after 1 rad of turning), growing with the square root of the motion,
                      plus `wheel_floor` (m, rad). None: no wheel edges. The default is twice
                      the simulator's noise: trusting wheels as much as their nominal noise
                      drags a 12.5 Hz laser odometry (10x more precise) off.
    loop_radius:      earlier key scans whose estimated position is this close (m) are candidates...
    loop_min_travel:  ...provided the robot travelled at least this far (m) in between.
    loop_candidates:  closures tried per key scan, each from a different earlier visit, nearest
                      first, until `closures_per_key` of them are accepted.
    submap_travel:    the target submap holds the key scans within this travel (m) of the
                      candidate, at most `submap_scans` of them.
    inlier_distance:  a point is an inlier if the submap has a point this close (m).
    min_fitness:      fraction of inliers a closure needs.
    min_observability: reject a closure whose matched walls pin the translation less than this
                      in their weakest direction (`translation_observability`: 0.5 = walls in all
                      directions, 0 = a straight corridor, where a match can be off by metres
                      along the corridor). Above it, the closure's translation sigma along each
                      direction grows by sqrt(0.5 / information), information floored at
                      `loop_min_information`: a corridor closure still fixes the heading and the
                      position across the corridor, but hardly the position along it.
    correction_gate:  (m, m per m): how far the ICP may move the scan from where the estimate
                      puts it for the closure to count on its own: base + rate * the travel
                      over which drift built up between the two scans (the shortest path
                      through odometry edges, counting each accepted closure as
                      `closure_drift` metres), capped at `max_correction`. The ICP's first
                      correspondence distance is 1.5 times the gate, halving down to
                      `inlier_distance`.
    rotation_gate:    (rad, rad per m): the same for the heading.
    group_gate, group_rotation_gate: wider gates (same form and cap) for a closure that only
                      counts once `group_size` closures from the last `group_travel` metres
                      agree on the correction: after a long stretch without closures, a single
                      large jump is as likely an alias as the true drift, but several scans
                      agreeing on it is not.
    group_tolerance:  (m, rad): two closures agree if they close a cycle with the odometry
                      between their scans to within this.
    loop_sigmas:      (translation m, heading rad) sigmas of a closure edge where walls pin it in
                      every direction, under the `robust` kernel (`robust_k`).
    closure_drift:    travel (m) an accepted closure counts as in the drift distances.
    prune_chi:        after solving, drop closures whose whitened error exceeds this and solve
                      again (up to `prune_rounds` times). 0 disables pruning.
    prior_sigmas, wheel_floor, min_points (a scan or submap needs this many hits for a
                      closure): rarely changed.
    final_iterations: Levenberg-Marquardt iterations of each final solve.
    refresh_correction, refresh_every: after a closure that moves its scan more than this (m)
                      from the estimate, every key pose the later searches use is read back from
                      iSAM2 (O(key scans)); a smaller one (the loop already agrees: most of them,
                      in a place driven round and round) refreshes only the newest pose, and the
                      rest waits for the next large one or at most `refresh_every` key scans.
    """

    keyframe_travel: float = 0.3
    keyframe_turn: float = 0.3
    odometry_sigmas: tuple[float, float] = (0.005, 0.002)
    odometry_rates: tuple[float, float, float] = (0.02, 0.01, 0.02)
    min_fitness_scale: float = 0.3
    min_information: float = 0.005
    wheel_sigmas: tuple[float, float, float] | None = (0.1, math.radians(4.0), 0.04)
    wheel_floor: tuple[float, float] = (0.001, math.radians(0.05))
    prior_sigmas: tuple[float, float, float] = (1e-4, 1e-4, 1e-5)
    loop_radius: float = 2.5
    loop_min_travel: float = 5.0
    loop_candidates: int = 2
    closures_per_key: int = 1
    submap_travel: float = 2.0
    submap_scans: int = 15
    inlier_distance: float = 0.1
    min_fitness: float = 0.6
    min_observability: float = 0.002
    loop_min_information: float = 0.001
    correction_gate: tuple[float, float] = (0.2, 0.02)
    rotation_gate: tuple[float, float] = (0.05, 0.002)
    group_gate: tuple[float, float] = (0.5, 0.05)
    group_rotation_gate: tuple[float, float] = (0.1, 0.005)
    max_correction: float = 3.0
    closure_drift: float = 0.5
    group_size: int = 3
    group_travel: float = 5.0
    group_tolerance: tuple[float, float] = (0.1, 0.03)
    min_points: int = 20
    loop_sigmas: tuple[float, float] = (0.05, 0.02)
    robust: str = "cauchy"
    robust_k: float = 1.0
    prune_chi: float = 3.0
    prune_rounds: int = 3
    final_iterations: int = 100
    refresh_correction: float = 0.02
    refresh_every: int = 25

    def __post_init__(self) -> None:
        for name, n in (("odometry_sigmas", 2), ("odometry_rates", 3), ("prior_sigmas", 3), ("loop_sigmas", 2),
                        ("wheel_floor", 2)):
            _check_positive_tuple(name, getattr(self, name), n)
        if self.wheel_sigmas is not None:
            _check_positive_tuple("wheel_sigmas", self.wheel_sigmas, 3)
        for name in ("keyframe_travel", "keyframe_turn", "loop_radius", "submap_travel", "inlier_distance",
                     "max_correction", "robust_k"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise UserError(f"pose graph {name} must be a positive number, got {v}")
        for name in ("loop_min_travel", "prune_chi", "min_observability", "closure_drift"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise UserError(f"pose graph {name} must be a number >= 0, got {v}")
        for name in ("min_fitness", "min_fitness_scale", "min_information", "loop_min_information"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v <= 1):
                raise UserError(f"pose graph {name} must be in (0, 1], got {v}")
        if not (isinstance(self.refresh_correction, (int, float)) and self.refresh_correction >= 0):
            raise UserError(f"pose graph refresh_correction must be a number >= 0, got {self.refresh_correction}")
        if int(self.closures_per_key) != self.closures_per_key or self.closures_per_key < 1:
            raise UserError(f"pose graph closures_per_key must be an integer >= 1, got {self.closures_per_key}")
        for name in ("loop_candidates", "submap_scans", "min_points", "prune_rounds", "final_iterations",
                     "refresh_every"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise UserError(f"pose graph {name} must be an integer >= 0, got {v}")
        _check_positive_tuple("group_tolerance", self.group_tolerance, 2)
        if not (isinstance(self.group_travel, (int, float)) and self.group_travel > 0):
            raise UserError(f"pose graph group_travel must be a positive number, got {self.group_travel}")
        if int(self.group_size) != self.group_size or self.group_size < 2:
            raise UserError(f"pose graph group_size must be an integer >= 2, got {self.group_size}")
        for name in ("correction_gate", "rotation_gate", "group_gate", "group_rotation_gate"):
            v = getattr(self, name)
            if len(v) != 2 or not all(math.isfinite(x) and x >= 0 for x in v) or v[0] <= 0:
                raise UserError(f"pose graph {name} must be (base > 0, rate >= 0), got {v}")
        if self.robust not in ROBUST_KERNELS:
            raise UserError(f"pose graph robust kernel must be one of {', '.join(ROBUST_KERNELS)}, got '{self.robust}'")


def _check_positive_tuple(name: str, value, n: int) -> None:
    ok = len(value) == n and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in value)
    if not ok:
        raise UserError(f"pose graph {name} must be {n} positive numbers, got {value}")


@dataclass
class PoseGraphResult:
    """values: Pose2 X(i) for every scan; keyframes: the scans that were graph nodes."""

    values: gtsam.Values
    keyframes: np.ndarray
    closures: list[LoopClosure] = field(default_factory=list)

    @property
    def n_accepted(self) -> int:
        return sum(c.accepted for c in self.closures)

    @property
    def n_rejected(self) -> int:
        return len(self.closures) - self.n_accepted


# ----------------------------------------------------------------------------------------------
# gtsam.Values <-> arrays
# ----------------------------------------------------------------------------------------------

def values_to_array(values: gtsam.Values, n: int) -> np.ndarray:
    """(n, 3) poses of scans 0..n-1 from a Values of Pose2.

    Keys are gtsam.symbol('x', i), or plain integers i when the Values has key 0 but no
    x0. UserError if a scan has no Pose2, or the Values holds a pose for scan n (it was made
    for a longer log).
    """
    keys = set(values.keys())
    symbols = X(0) in keys or 0 not in keys
    key, name = (X, "x{}") if symbols else (int, "{}")
    out = np.empty((n, 3))
    for i in range(n):
        if key(i) not in keys:
            raise UserError(f"pose values have no pose for scan {i} (key {name.format(i)}); "
                            f"{n} scans need one each")
        try:
            p = values.atPose2(key(i))
        except RuntimeError:
            raise UserError(f"pose values: key {name.format(i)} holds no Pose2") from None
        out[i] = (p.x(), p.y(), p.theta())
    if key(n) in keys:
        raise UserError(f"pose values hold a pose for scan {n} (key {name.format(n)}) but there are only {n} scans")
    return out


def array_to_values(poses: np.ndarray, keys=None) -> gtsam.Values:
    """A Values holding Pose2 X(k) for every row (x, y, theta); k = keys[row] or the row number."""
    poses = np.asarray(poses, dtype=np.float64)
    keys = range(len(poses)) if keys is None else keys
    values = gtsam.Values()
    for k, p in zip(keys, poses):
        values.insert(X(k), _pose2(p))
    return values


def _pose2(p) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


# ----------------------------------------------------------------------------------------------
# Key scans and their odometry edges
# ----------------------------------------------------------------------------------------------

class KeyScanSelector:
    """Picks key scans on the fly: the first scan, then each scan once the travel or turning
    since the last key scan reaches `travel` (m) or `turn` (rad)."""

    def __init__(self, travel: float, turn: float) -> None:
        self.travel, self.turn = travel, turn
        self.dist = self.rot = 0.0
        self.started = False

    def step(self, motion) -> bool:
        """Whether the scan reached by `motion` (from the previous scan; None for the first) is a key scan."""
        if not self.started:
            self.started = True
            return True
        self.dist += math.hypot(motion[0], motion[1])
        self.rot += abs(motion[2])
        if self.dist >= self.travel or self.rot >= self.turn:
            self.dist = self.rot = 0.0
            return True
        return False


def select_keyframes(relative: np.ndarray, travel: float, turn: float) -> np.ndarray:
    """Indices of key scans: 0, then each scan once travel or turning since the last one is reached."""
    pick = KeyScanSelector(travel, turn)
    pick.step(None)
    return np.asarray([0] + [i for i, m in enumerate(relative, start=1) if pick.step(m)], dtype=np.int64)


@dataclass(frozen=True)
class OdometryEdge:
    """What the odometry says about the motion from one key scan (a) to the next (b).

    laser:       (3,) laser-odometry motion a -> b, in a's frame.
    distance, turn: travel (m) and |turning| (rad) summed over the scans in between.
    fitness:     the worst registration fitness over scans a+1..b.
    information: (2, 2) the weakest translation information over scans a+1..b, in b's frame.
    wheel:       (3,) wheel-odometry motion a -> b, or None; wheel_distance, wheel_turn its totals.
    """

    laser: np.ndarray
    distance: float
    turn: float
    fitness: float
    information: np.ndarray
    wheel: np.ndarray | None = None
    wheel_distance: float = 0.0
    wheel_turn: float = 0.0


def odometry_edge(laser_poses: np.ndarray, fitness: np.ndarray, information: np.ndarray,
                  wheel_poses: np.ndarray | None = None) -> OdometryEdge:
    """The edge between key scans a and b from the per-scan odometry of scans a..b.

    laser_poses: (m+1, 3) laser-odometry poses of scans a..b; fitness (m,) and information
    (m, 2, 2) of scans a+1..b; wheel_poses: (m+1, 3) wheel-odometry poses of a..b, or None.
    """
    dist, turn = _motion_totals(relative_motions(laser_poses))
    weakest = int(np.argmin(np.linalg.eigvalsh(information)[:, 0]))
    th = float(se2_between(laser_poses[-1], laser_poses[1 + weakest])[2])
    c, s = math.cos(th), math.sin(th)
    rot = np.array([[c, -s], [s, c]])  # weakest scan's axes -> scan b's axes
    edge = dict(laser=se2_between(laser_poses[0], laser_poses[-1]), distance=dist, turn=turn,
                fitness=float(np.min(fitness)), information=rot @ information[weakest] @ rot.T)
    if wheel_poses is not None:
        wdist, wturn = _motion_totals(relative_motions(wheel_poses))
        edge.update(wheel=se2_between(wheel_poses[0], wheel_poses[-1]), wheel_distance=wdist, wheel_turn=wturn)
    return OdometryEdge(**edge)


def _motion_totals(relative: np.ndarray) -> tuple[float, float]:
    """(distance, |turning|) summed over relative motions."""
    return float(np.sum(np.hypot(relative[:, 0], relative[:, 1]))), float(np.sum(np.abs(relative[:, 2])))


def _shaped_covariance(sigma_t: float, sigma_r: float, information: np.ndarray, floor: float) -> np.ndarray:
    """3x3 (x, y, theta) covariance whose translation part is loose where `information` is weak."""
    lam, vec = np.linalg.eigh(information)
    cov = np.zeros((3, 3))
    cov[:2, :2] = sigma_t ** 2 * (vec * (0.5 / np.maximum(lam, floor))) @ vec.T
    cov[2, 2] = sigma_r ** 2
    return cov


def _odometry_noise(config: PoseGraphConfig, dist: float, turn: float, fitness: float, information: np.ndarray):
    """Laser-edge noise; `information` is the edge's translation information in the later scan's
    frame, the frame of a BetweenFactorPose2 error."""
    scale = 1.0 / max(fitness, config.min_fitness_scale)
    st = (config.odometry_sigmas[0] + config.odometry_rates[0] * dist) * scale
    sr = (config.odometry_sigmas[1] + config.odometry_rates[1] * dist + config.odometry_rates[2] * turn) * scale
    return gtsam.noiseModel.Gaussian.Covariance(_shaped_covariance(st, sr, information, config.min_information))


def _loop_covariance(config: PoseGraphConfig, lc: LoopClosure) -> np.ndarray:
    return _shaped_covariance(config.loop_sigmas[0], config.loop_sigmas[1], lc.information,
                              config.loop_min_information)


def _loop_factor(config: PoseGraphConfig, lc: LoopClosure) -> gtsam.BetweenFactorPose2:
    noise = _robust(config, gtsam.noiseModel.Gaussian.Covariance(_loop_covariance(config, lc)))
    return gtsam.BetweenFactorPose2(X(lc.j), X(lc.i), _pose2(lc.relative), noise)


def _wheel_noise(config: PoseGraphConfig, dist: float, turn: float):
    # Random-walk variances add over the steps, so the totals give the sigma directly.
    trans, rot_per_m, rot_per_rad = config.wheel_sigmas
    st = trans * math.sqrt(dist) + config.wheel_floor[0]
    sr = math.sqrt(rot_per_m ** 2 * dist + rot_per_rad ** 2 * turn) + config.wheel_floor[1]
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([st, st, sr]))


def _robust(config: PoseGraphConfig, base):
    kernel = (gtsam.noiseModel.mEstimator.Huber if config.robust == "huber"
              else gtsam.noiseModel.mEstimator.Cauchy).Create(config.robust_k)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def _closure_chi(values: gtsam.Values, lc: LoopClosure, covariance: np.ndarray) -> float:
    """Mahalanobis size of the disagreement between a closure and the solution."""
    pj, pi = values.atPose2(X(lc.j)), values.atPose2(X(lc.i))
    solved = se2_between(np.array([pj.x(), pj.y(), pj.theta()]), np.array([pi.x(), pi.y(), pi.theta()]))
    e = se2_between(lc.relative, solved)
    return float(math.sqrt(e @ np.linalg.solve(covariance, e)))


# ----------------------------------------------------------------------------------------------
# The per-key-scan loop
# ----------------------------------------------------------------------------------------------

class KeyScanGraph:
    """The pose graph grown one key scan at a time in iSAM2, loop closures searched as it grows.

    `add(points, travel, edge)` adds key scan k = 0, 1, ... (its hit points in its own frame,
    its travel since the first scan, the `OdometryEdge` from key scan k-1; None for k = 0,
    which is pinned at `start`) and returns the loop closures confirmed at this step.
    `estimate` holds the (k+1, 3) key poses the searches use, `values()` iSAM2's current
    estimate, `closures` every closure tried (key-scan numbering), `solve()` the final
    Levenberg-Marquardt solve with pruning.
    """

    def __init__(self, config: PoseGraphConfig, start) -> None:
        self.config = config
        self.start = np.asarray(start, dtype=np.float64).reshape(3)
        self.chain = gtsam.NonlinearFactorGraph()   # every factor but the closures (for solve())
        self.isam = gtsam.ISAM2(gtsam.ISAM2Params())
        self.finder = LoopFinder(config)
        self.closures: list[LoopClosure] = []
        self._est = np.zeros((64, 3))
        self.n = 0
        self._stale = 0   # key scans with closures since every estimate was last read back

    @property
    def estimate(self) -> np.ndarray:
        return self._est[: self.n]

    def add(self, points: np.ndarray, travel: float, edge: OdometryEdge | None) -> list[LoopClosure]:
        cfg = self.config
        k = self.n
        if (k == 0) != (edge is None):
            raise ValueError("the first key scan has no odometry edge; every later one has one")
        if k == len(self._est):
            self._est = np.concatenate([self._est, np.zeros_like(self._est)])
        new = gtsam.NonlinearFactorGraph()
        if k == 0:
            self._est[0] = self.start
            new.add(gtsam.PriorFactorPose2(X(0), _pose2(self.start),
                                           gtsam.noiseModel.Diagonal.Sigmas(np.asarray(cfg.prior_sigmas))))
        else:
            noise = _odometry_noise(cfg, edge.distance, edge.turn, edge.fitness, edge.information)
            new.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), _pose2(edge.laser), noise))
            if edge.wheel is not None and cfg.wheel_sigmas is not None:
                new.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), _pose2(edge.wheel),
                                                 _wheel_noise(cfg, edge.wheel_distance, edge.wheel_turn)))
            self._est[k] = se2_compose(self._est[k - 1], edge.laser)
        self.n = k + 1
        self.chain.push_back(new)
        values = gtsam.Values()
        values.insert(X(k), _pose2(self._est[k]))

        self.finder.add_key_scan(points, travel)
        tried, confirmed = self.finder.close(k, self.estimate)
        self.closures += tried
        for c in confirmed:
            new.add(_loop_factor(cfg, c))

        try:
            self.isam.update(new, values)
        except RuntimeError as e:   # gtsam's IndeterminateLinearSystemException
            raise UserError(f"pose graph: iSAM2 cannot solve at key scan {k} ({str(e).strip().splitlines()[0]}): "
                            f"the laser odometry has lost track (motion {edge.distance if edge else 0:.1f} m "
                            f"since the last key scan)") from None
        if confirmed:
            self._stale += 1
        if any(c.correction > cfg.refresh_correction for c in confirmed) or (
                confirmed and self._stale >= cfg.refresh_every):
            # A closure moves the whole loop: refresh every estimate the next search will use.
            self.isam.update()
            self._est[: k + 1] = gtsam.utilities.extractPose2(self.isam.calculateEstimate())
            self._stale = 0
        else:
            latest = self.isam.calculateEstimatePose2(X(k))
            self._est[k] = (latest.x(), latest.y(), latest.theta())
        return confirmed

    def values(self) -> gtsam.Values:
        """iSAM2's current estimate: Pose2 X(k) for key scans 0..n-1."""
        return self.isam.calculateEstimate()

    def solve(self) -> gtsam.Values:
        """Levenberg-Marquardt over every factor from the current estimate, dropping the closures
        the solution disagrees with; closures still pending are not used."""
        self.finder.finish()
        return _solve_and_prune(self.chain, self.closures, array_to_values(self.estimate), self.config)


# ----------------------------------------------------------------------------------------------
# The batch graph
# ----------------------------------------------------------------------------------------------

def optimize_pose_graph(scans: LaserScans, odometry: OdometryResult, config: PoseGraphConfig = PoseGraphConfig(),
                        *, max_range: float, min_range: float = 0.0, progress: bool = True) -> PoseGraphResult:
    """Build and solve the pose graph; the prior pins scan 0 at odometry.poses[0].

    max_range / min_range: the hits used for loop-closure registration (as in the odometry).
    Returns a Pose2 for every scan, key scan or not.
    """
    keys = select_keyframes(odometry.relative, config.keyframe_travel, config.keyframe_turn)
    step = np.hypot(odometry.relative[:, 0], odometry.relative[:, 1])
    travel = np.concatenate([[0.0], np.cumsum(step)])[keys]
    wheel = scans.odometry if config.wheel_sigmas is not None else None
    graph = KeyScanGraph(config, odometry.poses[keys[0]])
    for k in tqdm(range(len(keys)), desc="pose graph", unit="key scan", disable=not progress, leave=False):
        b = int(keys[k])
        edge = None
        if k:
            a = int(keys[k - 1])
            edge = odometry_edge(odometry.poses[a:b + 1], odometry.fitness[a + 1:b + 1],
                                 odometry.information[a + 1:b + 1], None if wheel is None else wheel[a:b + 1])
        graph.add(scan_points_2d(scans, b, max_range, min_range), float(travel[k]), edge)
    key_poses = gtsam.utilities.extractPose2(graph.solve())
    closures = graph.closures
    for lc in closures:  # report scan indices, not key-scan numbers
        lc.j, lc.i = int(keys[lc.j]), int(keys[lc.i])
    return PoseGraphResult(values=array_to_values(all_scan_poses(key_poses, keys, odometry.poses)),
                           keyframes=keys, closures=closures)


def _solve_and_prune(chain: gtsam.NonlinearFactorGraph, closures: list[LoopClosure], initial: gtsam.Values,
                     config: PoseGraphConfig) -> gtsam.Values:
    """Levenberg-Marquardt over chain + accepted closures, dropping the inconsistent ones."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max(int(config.final_iterations), 1))
    values = initial
    for round_ in range(config.prune_rounds + 1):
        graph = gtsam.NonlinearFactorGraph(chain)
        kept = [lc for lc in closures if lc.accepted]
        for lc in kept:
            graph.add(_loop_factor(config, lc))
        if config.final_iterations:
            values = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        if not config.prune_chi or round_ == config.prune_rounds:
            break
        worst = [lc for lc in kept if _closure_chi(values, lc, _loop_covariance(config, lc)) > config.prune_chi]
        if not worst:
            break
        for lc in worst:
            lc.rejected = "pruned"
    return values


def all_scan_poses(key_poses: np.ndarray, keys: np.ndarray, laser: np.ndarray) -> np.ndarray:
    """Every scan placed on the key scan before it, by the laser odometry between them."""
    owner = np.searchsorted(keys, np.arange(len(laser)), side="right") - 1
    return se2_compose(key_poses[owner], se2_between(laser[keys[owner]], laser))
