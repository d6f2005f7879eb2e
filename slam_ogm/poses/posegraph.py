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

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..core.se2 import relative_motions, se2_between, se2_compose
from .config import PoseGraphConfig
from .icp2d import scan_points_2d
from .loop_closure import LoopClosure, LoopFinder
from .odometry import OdometryResult


@dataclass
class PoseGraphResult:
    """values: Pose2 X(i) for every scan; keyframes: the scans that were graph nodes; chain: every factor but the
    closures, over key scans X(k) (what a joint graph of several sessions is built from)."""

    values: gtsam.Values
    keyframes: np.ndarray
    closures: list[LoopClosure] = field(default_factory=list)
    chain: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)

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
        return solve_and_prune(self.chain, self.closures, array_to_values(self.estimate), self.config)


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
                           keyframes=keys, closures=closures, chain=graph.chain)


def solve_and_prune(chain: gtsam.NonlinearFactorGraph, closures: list[LoopClosure], initial: gtsam.Values,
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
