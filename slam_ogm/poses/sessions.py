"""Several sessions (logs) in one pose graph: each later one placed against the map so far, then joined to it in gtsam.

`join_sessions(sessions, initial)` takes each session's own estimate (`estimate.estimate_poses`, in the session's
own frame) and an initial guess of where that frame lies in the map's (the first session's) frame. A later
session is placed in three steps:

1. **the whole session against the map so far**: the hit points of its key scans, at their own poses moved by
   the guess, registered (planar ICP, coarse to fine from `guess_radii`) onto the hit points of the sessions
   placed before it at their joint poses; a guess off by 0.3 m and 5 degrees moves a point 20 m away by 2 m,
   which only the whole session's shape, not one scan, pulls back in;
2. **local checks**: every `anchor_travel` metres of the session, its key scans within `local_travel` of that
   place registered onto the map from where step 1 put them. The session counts as placed when at least
   `min_agree` of these fit the map and agree with step 1 (and they are most of those that fit): a session
   of another building, or one whose guess is too far off, fits nowhere, or fits in places that disagree;
3. **the joint graph**: every session's own pose graph (its odometry edges and its verified loop closures, over
   its key scans) in one gtsam graph, joined by a BetweenFactor from the best local check (its key scan seen
   from the nearest key scan of an earlier session) and by inter-session loop closures (each key scan of the
   session registered against the submap of the nearest earlier visit of another session, checked as a
   closure within a session is: `loop_closure.LoopFinder.register`), solved by Levenberg-Marquardt with the
   inconsistent closures pruned (`posegraph.solve_and_prune`).

A session that cannot be placed is left out with its reason (`Placement.reason`); the sessions after it are
still placed, and a left-out one is tried again once the map has grown. The joint solve runs after every
session placed, so each later one is placed against the corrected map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..core.se2 import se2_between, se2_compose, se2_inverse, wrap_angle
from .config import PoseEstimationConfig
from .estimate import PoseEstimate, estimate_poses
from .icp2d import (
    build_grid,
    icp_2d,
    scan_points_2d,
    transform_points,
    translation_information,
    translation_observability,
)
from .loop_closure import LoopClosure, LoopFinder
from .metrics import align_se2
from .posegraph import all_scan_poses, array_to_values, solve_and_prune


@dataclass(frozen=True)
class SessionConfig:
    """How a later session is placed against the map so far and joined to it.

    guess_radii:   correspondence distances (m) of the whole-session ICP from the initial guess, coarse to
                   fine: the first must reach as far as the guess's error moves the session's points.
    voxel:         the session's and the map's points are thinned to one a cell of this size (m) for it.
    anchor_travel: a local check every this much travel (m) of the session (at least 2 min_agree of them)...
    local_travel:  ...registering its key scans within this travel (m) of the place onto the map,
    local_radii:   from where the whole-session match put them, with these correspondence distances (m).
    min_fitness:   a local check fits when this share of its points lies within the pose graph's
                   inlier_distance of the map, and its walls pin the position (the pose graph's min_observability).
    agree:         (m, rad) it agrees with the whole-session match when it moves its key scan less than this.
    min_agree:     a session is placed when at least this many local checks fit and agree...
    min_agree_share: ...and they are at least this share of the checks that fit.
    closure_rounds: inter-session closures are searched, and the joint graph solved, up to this many times: each
                   round from the poses the last one solved, for the key scans not yet closed to another session
                   (a session bent by its own drift comes within the gates bit by bit).
    anchor_sigmas: (m, rad) a weak prior on each later session's first key scan at its placement, so that a
                   session whose closures are all pruned still has a determinate pose.
    """

    guess_radii: tuple[float, ...] = (3.0, 2.0, 1.0, 0.5, 0.25, 0.1)
    voxel: float = 0.05
    anchor_travel: float = 2.0
    local_travel: float = 3.0
    local_radii: tuple[float, ...] = (0.4, 0.2, 0.1)
    min_fitness: float = 0.6
    agree: tuple[float, float] = (0.15, math.radians(2.0))
    min_agree: int = 3
    min_agree_share: float = 0.5
    anchor_sigmas: tuple[float, float] = (1.0, 0.5)
    closure_rounds: int = 3

    def __post_init__(self) -> None:
        for name in ("guess_radii", "local_radii"):
            v = getattr(self, name)
            if not v or not all(isinstance(r, (int, float)) and math.isfinite(r) and r > 0 for r in v):
                raise UserError(f"sessions {name} must be positive distances, got {v}")
        for name in ("voxel", "anchor_travel", "local_travel"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise UserError(f"sessions {name} must be a positive number, got {v}")
        for name in ("agree", "anchor_sigmas"):
            v = getattr(self, name)
            if len(v) != 2 or not all(isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in v) \
                    or v[0] <= 0:
                raise UserError(f"sessions {name} must be (a positive number, a number >= 0), got {v}")
        if not (0 < self.min_fitness <= 1 and 0 <= self.min_agree_share <= 1):
            raise UserError(f"sessions min_fitness must be in (0, 1] and min_agree_share in [0, 1], got "
                            f"{self.min_fitness}, {self.min_agree_share}")
        for name in ("min_agree", "closure_rounds"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise UserError(f"sessions {name} must be an integer >= 1, got {v}")


@dataclass
class Placement:
    """Where one session went.

    placed:     whether it is in the joint graph; reason: why not ("" when placed).
    initial:    the guess (x, y, theta) of its own frame in the map's frame (the first session's: zeros).
    transform:  its own frame in the map's frame after the joint solve: the rigid motion that best maps its own
                key-scan positions onto their joint ones (None when not placed).
    fitness:    share of its points within the inlier distance of the map after the whole-session match.
    checks, fits, agree: local checks tried, that fit the map, that fit and agree with the whole-session match.
    closures:   inter-session closures (and the placement's own factor) kept by the joint solve.
    """

    name: str
    placed: bool
    initial: np.ndarray
    reason: str = ""
    transform: np.ndarray | None = None
    fitness: float = 0.0
    checks: int = 0
    fits: int = 0
    agree: int = 0
    closures: int = 0

    def describe(self) -> str:
        if not self.placed:
            return f"{self.name}: not placed: {self.reason}"
        x, y, th = self.transform
        return (f"{self.name}: placed at ({x:.3f} m, {y:.3f} m, {math.degrees(th):.2f} deg); {self.agree} of "
                f"{self.fits} fitting local checks agree ({self.checks} tried), fitness {self.fitness:.2f}, "
                f"{self.closures} inter-session closures")


@dataclass
class JointPoses:
    """poses: each session's (T_s, 3) sensor poses in the map's frame (None for a session not placed);
    placements: one a session; estimates: each session's own estimate; values: the joint graph's key poses,
    X(offset of the session + key scan) (`offsets`)."""

    poses: list[np.ndarray | None]
    placements: list[Placement]
    estimates: list[PoseEstimate]
    values: gtsam.Values = field(default_factory=gtsam.Values)
    offsets: list[int] = field(default_factory=list)

    @property
    def placed(self) -> list[int]:
        return [s for s, p in enumerate(self.placements) if p.placed]


@dataclass
class _Session:
    """A session's key scans as the joint graph sees them."""

    keys: np.ndarray         # scan index of each key scan
    own: np.ndarray          # (K, 3) key poses in the session's own frame
    points: list[np.ndarray]  # hit points of each key scan, its own frame
    travel: np.ndarray       # (K,) travel since the session's first scan (m)
    offset: int = 0          # joint key of its first key scan


def join_sessions(sessions: Sequence[LaserScans], initial: Sequence | None = None, *,
                  estimates: Sequence[PoseEstimate] | None = None, config: SessionConfig = SessionConfig(),
                  pose_config: PoseEstimationConfig = PoseEstimationConfig(), names: Sequence[str] | None = None,
                  progress: bool = False) -> JointPoses:
    """Every session's poses in the first session's frame, from one gtsam graph over all of them.

    sessions: the scans of each session, as an estimator sees them (its poses are read only for its own
    estimate's anchor, the first one); initial: for each session after the first, (x, y, theta) of its own frame
    in the first one's (None: the same frame); estimates: each session's `estimate_poses` when already made.
    A session that cannot be placed gets poses None and a Placement saying why."""
    n = len(sessions)
    if n == 0:
        raise UserError("no sessions to join")
    names = [s.name or f"session {k + 1}" for k, s in enumerate(sessions)] if names is None else list(names)
    guesses = _guesses(initial, n)
    if estimates is None:
        estimates = [estimate_poses(s, config=pose_config, progress=progress) for s in sessions]
    if len(estimates) != n:
        raise UserError(f"{len(estimates)} estimates for {n} sessions: give one for each")
    for name, est in zip(names, estimates):
        if len(est.keyframes) > 1 and est.chain.size() == 0:
            raise UserError(f"{name}: its estimate holds no pose graph (PoseEstimate.chain) to join: make it with "
                            "estimate_poses")
    graph_cfg = pose_config.graph
    parts = [_session_of(s, e, pose_config) for s, e in zip(sessions, estimates)]
    offset = 0
    for part in parts:
        part.offset, offset = offset, offset + len(part.keys)
    placements = [Placement(name=names[s], placed=s == 0, initial=guesses[s]) for s in range(n)]

    # The joint graph grows one session at a time: factors, closures (joint keys), estimate of placed key poses.
    chain = gtsam.NonlinearFactorGraph()
    closures: list[LoopClosure] = []
    joint = np.zeros((offset, 3))
    _add_session(chain, closures, parts[0], estimates[0], graph_cfg, None)
    joint[: len(parts[0].keys)] = parts[0].own
    finder = _finder(parts, graph_cfg)
    placed = [0]
    waiting = list(range(1, n))
    while waiting:
        progressed = False
        for s in list(waiting):
            part, placement = parts[s], placements[s]
            found = _place(part, placement, parts, placed, joint, config, graph_cfg)
            if found is None:
                continue
            transform, link, anchors = found
            waiting.remove(s)
            placed.append(s)
            progressed = True
            placement.placed, placement.reason = True, ""
            rows = slice(part.offset, part.offset + len(part.keys))
            joint[rows] = se2_compose(transform, part.own)
            prior = gtsam.PriorFactorPose2(X(part.offset), gtsam.Pose2(*joint[part.offset]),
                                           gtsam.noiseModel.Diagonal.Sigmas(np.array(
                                               [config.anchor_sigmas[0]] * 2 + [config.anchor_sigmas[1]])))
            _add_session(chain, closures, part, estimates[s], graph_cfg, prior)
            closures.append(link)
            pinned, closed = anchors, np.zeros(0, np.int64)  # where the map pins the session; what is closed
            for _ in range(config.closure_rounds):
                found = _inter_closures(finder, part, parts, placed, joint, pinned, closed, config, graph_cfg)
                closures += found
                values = solve_and_prune(chain, closures, _values_of(joint, parts, placed), graph_cfg)
                joint = _read_values(values, joint, parts, placed)
                closed = np.unique([lc.i - part.offset for lc in closures if lc.accepted
                                    and _session_of_key(lc.i, parts) == s and _session_of_key(lc.j, parts) != s])
                if not found or len(closed) == 0:
                    break
                pinned = closed.astype(np.int64)
        if not progressed:
            break
    values = _values_of(joint, parts, placed)
    poses: list[np.ndarray | None] = [None] * n
    for s in placed:
        part = parts[s]
        key_poses = joint[part.offset: part.offset + len(part.keys)]
        poses[s] = all_scan_poses(key_poses, part.keys, estimates[s].odometry.poses)
        if s:
            mine = [lc for lc in closures if lc.accepted and _session_of_key(lc.i, parts) == s
                    and _session_of_key(lc.j, parts) != s]
            placements[s].closures = len(mine)
        placements[s].transform = _rigid_fit(part.own, key_poses)
    return JointPoses(poses=poses, placements=placements, estimates=list(estimates), values=values,
                      offsets=[p.offset for p in parts])


def in_frame(scans: LaserScans, transform) -> LaserScans:
    """The same session with every pose (poses, odometry, truth) moved by `transform` (x, y, theta): the log of a
    frame whose origin lies at `transform`^-1, as a session started elsewhere would be."""
    transform = np.asarray(transform, dtype=np.float64).reshape(3)
    move = lambda a: None if a is None else se2_compose(transform, a)  # noqa: E731
    return LaserScans(poses=move(scans.poses), ranges=np.where(scans.valid, scans.ranges, np.nan),
                      angles=scans.angles, max_range=scans.max_range, min_range=scans.min_range,
                      timestamps=scans.timestamps, odometry=move(scans.odometry), truth=move(scans.truth),
                      name=scans.name, _derived=True)


def _guesses(initial, n: int) -> list[np.ndarray]:
    if initial is None:
        return [np.zeros(3) for _ in range(n)]
    initial = list(initial)
    if len(initial) != n - 1:
        raise UserError(f"{len(initial)} initial guesses for {n} sessions: give one for each session after the first")
    out = [np.zeros(3)]
    for k, g in enumerate(initial, start=1):
        g = np.zeros(3) if g is None else np.asarray(g, dtype=np.float64).reshape(-1)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            raise UserError(f"initial guess of session {k + 1} must be three finite numbers x, y, theta, got {g}")
        out.append(g)
    return out


def _session_of(scans: LaserScans, est: PoseEstimate, pose_config: PoseEstimationConfig) -> _Session:
    keys = np.asarray(est.keyframes, dtype=np.int64)
    if len(keys) == 0:  # an estimate made without key scans: every scan is one
        keys = np.arange(scans.n_scans)
    max_range = pose_config.odometry.range_limit(scans)
    points = [scan_points_2d(scans, int(b), max_range, pose_config.odometry.min_range) for b in keys]
    rel = est.odometry.relative
    travel = np.concatenate([[0.0], np.cumsum(np.hypot(rel[:, 0], rel[:, 1]))])[keys]
    return _Session(keys=keys, own=est.poses[keys], points=points, travel=travel)


def _finder(parts: list[_Session], graph_cfg) -> LoopFinder:
    """One LoopFinder over every session's key scans (joint numbering), for its registration and checks; the
    sessions' travels are set far apart so that a submap never mixes two sessions."""
    finder = LoopFinder(graph_cfg)
    gap = 10.0 * (graph_cfg.submap_travel + 1.0)
    start = 0.0
    for part in parts:
        for pts, t in zip(part.points, part.travel):
            finder.add_key_scan(pts, start + float(t))
        start += float(part.travel[-1]) + gap
    return finder


def _add_session(chain, closures, part: _Session, est: PoseEstimate, graph_cfg, prior) -> None:
    """A session's own graph into the joint one, its key X(k) becoming X(offset + k); a later session's own
    prior (its first pose in its own frame) replaced by `prior`."""
    for f in (est.chain.at(i) for i in range(est.chain.size())):
        if isinstance(f, gtsam.PriorFactorPose2):
            if prior is None:
                chain.push_back(f.rekey([X(int(gtsam.Symbol(k).index()) + part.offset) for k in f.keys()]))
            continue
        chain.push_back(f.rekey([X(int(gtsam.Symbol(k).index()) + part.offset) for k in f.keys()]))
    if prior is not None:
        chain.push_back(prior)
    key_of = {int(b): k for k, b in enumerate(part.keys)}
    for lc in est.closures:
        if lc.accepted and lc.j in key_of and lc.i in key_of:
            closures.append(replace(lc, j=key_of[lc.j] + part.offset, i=key_of[lc.i] + part.offset))


def _place(part: _Session, placement: Placement, parts, placed, joint, config: SessionConfig, graph_cfg):
    """(transform, the placement's closure, agreeing anchors) of a session against the sessions placed, or None
    with placement.reason set."""
    others = [parts[s] for s in placed]
    target = _thin(np.concatenate([transform_points(joint[p.offset + k], pts) for p in others
                                   for k, pts in enumerate(p.points)] or [np.zeros((0, 2))]), config.voxel)
    source = _thin(np.concatenate([transform_points(pose, pts) for pose, pts in zip(part.own, part.points)]
                                  or [np.zeros((0, 2))]), config.voxel)
    if len(source) < graph_cfg.min_points or len(target) < graph_cfg.min_points:
        placement.reason = "too few hit points to match"
        return None
    grid = build_grid(target, 2.5 * graph_cfg.inlier_distance)
    whole = icp_2d(source, grid, placement.initial, config.guess_radii, graph_cfg.inlier_distance,
                   coarse_tolerance=0.01)
    transform = whole.pose
    placement.fitness = whole.fitness
    anchors = _anchors(part.travel, config.anchor_travel, 2 * config.min_agree)
    checks = []
    for a in anchors:
        near = np.flatnonzero(np.abs(part.travel - part.travel[a]) <= config.local_travel)
        rel = se2_between(part.own[a][None, :], part.own[near])
        local = np.concatenate([transform_points(r, part.points[k]) for r, k in zip(rel, near)])
        if len(local) < graph_cfg.min_points:
            continue
        guess = se2_compose(transform, part.own[a])
        reg = icp_2d(local, grid, guess, config.local_radii, graph_cfg.inlier_distance)
        info = translation_information(local, reg.pose, grid, graph_cfg.inlier_distance,
                                       2.5 * graph_cfg.inlier_distance)
        fits = reg.fitness >= config.min_fitness and translation_observability(info) >= graph_cfg.min_observability
        moved = math.hypot(reg.pose[0] - guess[0], reg.pose[1] - guess[1])
        turned = abs(float(wrap_angle(reg.pose[2] - guess[2])))
        agrees = fits and moved <= config.agree[0] and turned <= config.agree[1]
        checks.append((int(a), reg, info, fits, agrees))
    placement.checks = len(checks)
    placement.fits = sum(c[3] for c in checks)
    placement.agree = sum(c[4] for c in checks)
    if placement.agree < config.min_agree or placement.agree < config.min_agree_share * placement.fits:
        placement.reason = (f"{placement.agree} of {placement.fits} local checks that fit the map agree on a place "
                            f"({placement.checks} tried, {config.min_agree} needed; whole-session fitness "
                            f"{whole.fitness:.2f}): give --initial nearer its place, or it does not overlap the map")
        return None
    agreeing = [c for c in checks if c[4]]
    a, reg, info, _, _ = max(agreeing, key=lambda c: c[1].fitness)
    j = _nearest_key(reg.pose, parts, placed, joint)
    link = LoopClosure(j=j, i=part.offset + a, relative=se2_between(joint[j], reg.pose), fitness=reg.fitness,
                       correction=0.0, information=info)
    return transform, link, np.array([c[0] for c in agreeing], dtype=np.int64)


def _inter_closures(finder: LoopFinder, part: _Session, parts, placed, joint, pinned, closed, config: SessionConfig,
                    graph_cfg) -> list[LoopClosure]:
    """Each key scan of `part` not `closed` to another session yet, registered against the submap of the nearest
    key scans of other placed sessions (at most loop_candidates of them, each of another visit), checked as a
    session's own closures are, with gates growing with its travel from the nearest `pinned` key scan."""
    earlier = np.concatenate([np.arange(parts[s].offset, parts[s].offset + len(parts[s].keys))
                              for s in placed if parts[s] is not part])
    found: list[LoopClosure] = []
    closed = set(np.asarray(closed).tolist())
    for k in range(len(part.keys)):
        if k in closed:
            continue
        i = part.offset + k
        d = np.hypot(joint[earlier, 0] - joint[i, 0], joint[earlier, 1] - joint[i, 1])
        near = earlier[d <= graph_cfg.loop_radius]
        if len(near) == 0:
            continue
        picked: list[int] = []
        for j in near[np.argsort(d[d <= graph_cfg.loop_radius], kind="stable")]:
            if len(picked) == graph_cfg.loop_candidates:
                break
            if all(abs(finder.travel[j] - finder.travel[p]) > graph_cfg.submap_travel for p in picked):
                picked.append(int(j))
        # its gates grow with the travel from the nearest place the checks pinned, as a closure's with drift
        drift = float(np.min(np.abs(part.travel[pinned] - part.travel[k])))
        for j in picked:
            lc = finder.register(j, i, joint, drift)
            if lc is not None and lc.accepted:
                found.append(lc)
                break
    return found


def _anchors(travel: np.ndarray, spacing: float, at_least: int) -> np.ndarray:
    """Key scans every `spacing` metres of travel, or `at_least` of them evenly spread over a shorter session."""
    total = float(travel[-1])
    marks = np.arange(0.0, total + 1e-9, spacing)
    if len(marks) < at_least:
        marks = np.linspace(0.0, total, at_least)
    return np.unique(np.searchsorted(travel, marks).clip(0, len(travel) - 1))


def _nearest_key(pose, parts, placed, joint) -> int:
    keys = np.concatenate([np.arange(parts[s].offset, parts[s].offset + len(parts[s].keys)) for s in placed])
    return int(keys[np.argmin(np.hypot(joint[keys, 0] - pose[0], joint[keys, 1] - pose[1]))])


def _session_of_key(key: int, parts) -> int:
    return int(np.searchsorted([p.offset for p in parts], key, side="right") - 1)


def _values_of(joint, parts, placed) -> gtsam.Values:
    keys = np.concatenate([np.arange(parts[s].offset, parts[s].offset + len(parts[s].keys)) for s in placed])
    return array_to_values(joint[keys], keys)


def _read_values(values: gtsam.Values, joint, parts, placed) -> np.ndarray:
    out = joint.copy()
    for s in placed:
        for k in range(parts[s].offset, parts[s].offset + len(parts[s].keys)):
            p = values.atPose2(X(k))
            out[k] = (p.x(), p.y(), p.theta())
    return out


def _rigid_fit(own: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """The rigid motion taking a session's own key poses to their joint ones (positions by least squares)."""
    if len(own) < 2:
        return se2_compose(joint[0], se2_inverse(own[0])) if len(own) else np.zeros(3)
    return align_se2(own, joint)


def _thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point a voxel (the first), so dense and sparse stretches weigh alike in a registration."""
    if len(points) == 0:
        return points.reshape(0, 2)
    cells = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    return points[np.sort(first)]
