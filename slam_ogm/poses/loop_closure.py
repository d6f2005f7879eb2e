"""Loop closures: which earlier visits to try, ICP against a submap of them, and the checks
a registration must pass before it becomes a pose-graph edge.

A key scan is registered (planar ICP, `icp2d.icp_2d`) against a submap of key scans around
an earlier visit near its estimated position. A closure must match enough points, must pin
the position in every direction (`icp2d.translation_observability`: not a straight
corridor), and must not move the scan farther from its predicted place than the drift that
can have built up between the two scans (`DriftDistances`: the travel along the shortest
path through the graph so far). A larger move is how an alias in a look-alike corridor
shows, but also how true drift shows after a long stretch without closures: such a closure
waits ("pending") until `group_size` closures agree on it.

`LoopFinder.close(k, estimate)` does all of it for one new key scan and returns the
closures tried and the ones confirmed; the batch pose graph and the online front end both
call it, so both verify closures alike.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from ..core.se2 import se2_between, se2_compose, wrap_angle
from .config import PoseGraphConfig
from .icp2d import (
    PointGrid,
    build_grid,
    icp_2d,
    icp_schedule,
    transform_points,
    translation_information,
    translation_observability,
)

# A closure's coarse ICP stages (radii up to 4.5 m) stop at 1 % of their radius: a third of the
# closure search's time on a long run, and the finest stage still converges to `tolerance`.
_COARSE_TOLERANCE = 0.01


@dataclass
class LoopClosure:
    """One loop-closure registration: scan `i` seen from scan `j` (scan indices).

    rejected: why it was not used ("" if it was): "fitness", "correction", "rotation"
    (beyond the gates), "corridor" (translation not pinned down), "unconfirmed" (a large
    correction no other closure agreed with), "pruned" (inconsistent with the solved graph);
    "pending" while it waits for agreeing closures.
    """

    j: int
    i: int
    relative: np.ndarray
    fitness: float
    correction: float
    information: np.ndarray   # (2, 2) translation information in scan i's frame
    rejected: str = ""

    @property
    def accepted(self) -> bool:
        return not self.rejected


class LoopFinder:
    """Searches earlier visits near each new key scan, registers the scan against them and
    verifies the result.

    Works in key-scan numbering: `add_key_scan(points, travel)` appends key scan k's hit
    points (its own frame) and its travel since the first scan (m); `close(k, est)` then
    looks for closures of key scan k given the current (>= k+1, 3) estimate of the key poses.
    """

    def __init__(self, config: PoseGraphConfig) -> None:
        self.config = config
        self.points: list[np.ndarray] = []
        self._travel = np.zeros(64)
        self.drift = DriftDistances(config.closure_drift)
        self.pending: list[LoopClosure] = []
        # Past this travel both gates are at max_correction: no need to search farther.
        self.cutoff = max((config.max_correction - g[0]) / g[1] if g[1] > 0 else 0.0
                          for g in (config.correction_gate, config.group_gate)) + 1e-9

    @property
    def travel(self) -> np.ndarray:
        return self._travel[: len(self.points)]

    def add_key_scan(self, points: np.ndarray, travel: float) -> None:
        n = len(self.points)
        if n == len(self._travel):
            self._travel = np.concatenate([self._travel, np.zeros(n)])
        self._travel[n] = travel
        self.points.append(points)
        self.drift.add_key(None if n == 0 else float(travel - self._travel[n - 1]))

    def close(self, k: int, est: np.ndarray) -> tuple[list[LoopClosure], list[LoopClosure]]:
        """(closures tried for key scan k, closures confirmed now): the confirmed ones may include
        pending closures of earlier key scans that this one agreed with."""
        cfg = self.config
        tried: list[LoopClosure] = []
        confirmed_all: list[LoopClosure] = []
        candidates = self.candidates(k, est) if cfg.loop_candidates else []
        near = self.drift.from_key(k, self.cutoff, candidates) if candidates else {}
        for j in candidates:
            if sum(c.i == k for c in confirmed_all) >= cfg.closures_per_key:
                break   # enough for this key scan: in a place driven round and round, every key has two
            lc = self.register(j, k, est, near.get(j, self.cutoff))
            if lc is None:
                continue
            tried.append(lc)
            confirmed = [lc] if lc.accepted else []
            if lc.rejected == "pending":
                partners = [p for p in self.pending if _agree(p, lc, est, cfg.group_tolerance)]
                if len(partners) + 1 >= cfg.group_size:
                    confirmed = partners + [lc]
                    self.pending = [p for p in self.pending if p not in partners]
                else:
                    self.pending.append(lc)
            for c in confirmed:
                c.rejected = ""
                self.drift.add_closure(c.j, c.i)
            confirmed_all += confirmed
        travel = self.travel
        stale = [p for p in self.pending if travel[k] - travel[p.i] > cfg.group_travel]
        for p in stale:
            p.rejected = "unconfirmed"
        self.pending = [p for p in self.pending if p not in stale]
        return tried, confirmed_all

    def finish(self) -> None:
        """Closures still waiting for partners at the end are not used."""
        for lc in self.pending:
            lc.rejected = "unconfirmed"
        self.pending = []

    def candidates(self, i: int, est: np.ndarray) -> list[int]:
        """Earlier key scans near key scan i, nearest first, at most one per visit."""
        cfg = self.config
        last = int(np.searchsorted(self.travel, self.travel[i] - cfg.loop_min_travel, side="right"))
        if last == 0:
            return []
        d = np.hypot(est[:last, 0] - est[i, 0], est[:last, 1] - est[i, 1])
        near = np.flatnonzero(d <= cfg.loop_radius)
        picked: list[int] = []
        for j in near[np.argsort(d[near], kind="stable")]:
            if len(picked) == cfg.loop_candidates:
                break
            if all(abs(self.travel[j] - self.travel[k]) > cfg.submap_travel for k in picked):
                picked.append(int(j))
        return picked

    def submap(self, j: int, est: np.ndarray) -> np.ndarray:
        """Points of the key scans around j (by travel), in key scan j's frame."""
        cfg = self.config
        lo = int(np.searchsorted(self.travel, self.travel[j] - cfg.submap_travel, side="left"))
        hi = int(np.searchsorted(self.travel, self.travel[j] + cfg.submap_travel, side="right"))
        idx = np.arange(lo, hi)
        if len(idx) > cfg.submap_scans:
            spread = np.linspace(0, len(idx) - 1, cfg.submap_scans).round().astype(int)
            idx = np.unique(np.append(idx[spread], j))
        rel = se2_between(est[j][None, :], est[idx])
        return np.concatenate([transform_points(r, self.points[k]) for r, k in zip(rel, idx)])

    def register(self, j: int, i: int, est: np.ndarray, drift_travel: float) -> LoopClosure | None:
        """Register key scan i against the submap around j; None if either has too few points."""
        cfg = self.config
        source = self.points[i]
        if len(source) < cfg.min_points:
            return None
        target = self.submap(j, est)
        if len(target) < cfg.min_points:
            return None
        grid = build_grid(target, 2.5 * cfg.inlier_distance)
        guess = se2_between(est[j], est[i])
        alone = min(_gate(cfg.correction_gate, drift_travel), cfg.max_correction)
        lc = self._match(source, grid, guess, alone, _gate(cfg.rotation_gate, drift_travel), j, i)
        wide = min(_gate(cfg.group_gate, drift_travel), cfg.max_correction)
        if lc.rejected in ("fitness", "correction", "rotation") and wide > alone:
            # Maybe true drift beyond the gate: a wider ICP, kept only if others agree later.
            wider = self._match(source, grid, guess, wide, _gate(cfg.group_rotation_gate, drift_travel), j, i)
            if not wider.rejected:
                wider.rejected = "pending"
                lc = wider
        return lc

    def _match(self, source: np.ndarray, grid: PointGrid, guess: np.ndarray, gate: float, rot_gate: float,
               j: int, i: int) -> LoopClosure:
        cfg = self.config
        radii = icp_schedule(1.5 * gate, cfg.inlier_distance)
        reg = icp_2d(source, grid, guess, radii, cfg.inlier_distance, coarse_tolerance=_COARSE_TOLERANCE)
        correction = math.hypot(reg.pose[0] - guess[0], reg.pose[1] - guess[1])
        turn = abs(float(wrap_angle(reg.pose[2] - guess[2])))
        information = translation_information(source, reg.pose, grid, cfg.inlier_distance,
                                              2.5 * cfg.inlier_distance)
        lc = LoopClosure(j=j, i=i, relative=reg.pose, fitness=reg.fitness, correction=correction,
                         information=information)
        if reg.fitness < cfg.min_fitness:
            lc.rejected = "fitness"
        elif correction > gate:
            lc.rejected = "correction"
        elif turn > rot_gate:
            lc.rejected = "rotation"
        elif translation_observability(information) < cfg.min_observability:
            lc.rejected = "corridor"
        return lc


def _gate(gate: tuple[float, float], drift_travel: float) -> float:
    return gate[0] + gate[1] * drift_travel


def _agree(a: LoopClosure, b: LoopClosure, est: np.ndarray, tolerance: tuple[float, float]) -> bool:
    """Whether two closures and the odometry between their scans close a cycle."""
    recent = se2_between(est[a.i], est[b.i])
    earlier = se2_between(est[a.j], est[b.j])
    e = se2_between(se2_compose(earlier, b.relative), se2_compose(a.relative, recent))
    return math.hypot(e[0], e[1]) <= tolerance[0] and abs(float(wrap_angle(e[2]))) <= tolerance[1]


class DriftDistances:
    """Travel over which drift can build up between two key scans: the shortest path through
    the graph where an odometry edge costs its travel and an accepted closure `closure_cost`.

    Once a loop is closed, its two ends are near in this sense however far apart they are
    along the path; a stretch of corridor driven once and revisited is far.
    """

    def __init__(self, closure_cost: float) -> None:
        self.edges: list[list[tuple[int, float]]] = []
        self.closure_cost = closure_cost

    def add_key(self, travel_from_previous: float | None) -> None:
        self.edges.append([])
        k = len(self.edges) - 1
        if travel_from_previous is not None:
            self._link(k - 1, k, travel_from_previous)

    def add_closure(self, j: int, i: int) -> None:
        self._link(j, i, self.closure_cost)

    def _link(self, a: int, b: int, cost: float) -> None:
        self.edges[a].append((b, cost))
        self.edges[b].append((a, cost))

    def from_key(self, source: int, cutoff: float, targets=None) -> dict[int, float]:
        """Distances (below cutoff) from one key scan to the others (Dijkstra); with `targets`,
        only theirs are sure to be there: the search stops once they are all settled (a
        closed loop makes the whole graph near, and searching all of it costs O(keys))."""
        dist = {source: 0.0}
        heap = [(0.0, source)]
        left = None if targets is None else set(targets) - {source}
        while heap:
            d, a = heapq.heappop(heap)
            if d > dist.get(a, math.inf):
                continue
            if left is not None:
                left.discard(a)
                if not left:
                    break
            for b, cost in self.edges[a]:
                nd = d + cost
                if nd < cutoff and nd < dist.get(b, math.inf):
                    dist[b] = nd
                    heapq.heappush(heap, (nd, b))
        return dist
