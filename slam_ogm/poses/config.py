"""Settings of pose estimation, in one place: laser odometry (KISS-ICP), the gtsam pose graph, and the two together."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..core.errors import UserError
from ..core.scans import LaserScans


def _check_positive_tuple(name: str, value, n: int) -> None:
    ok = len(value) == n and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in value)
    if not ok:
        raise UserError(f"pose graph {name} must be {n} positive numbers, got {value}")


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


@dataclass(frozen=True)
class OdometryConfig:
    """KISS-ICP settings for 2-D indoor scans.

    max_range:          hits farther than this are not registered (default: the scans' max_range,
                        capped at `usable_range`).
    usable_range:       cap on the default max_range; far indoor returns are sparse and grazing.
    min_range:          closer hits are dropped (robot body, dust).
    voxel_size:         local-map voxel (m); scans are downsampled to 0.5 and 1.5 times it.
    max_points_per_voxel: local-map points kept per voxel.
    initial_threshold:  correspondence scale (m) before the adaptive threshold has data.
    min_motion_th:      motions below this (m) do not update the adaptive threshold.
    threshold_range:    lever arm (m) that turns a rotation error into a distance in the
                        adaptive threshold (KISS-ICP uses max_range, tuned for 100 m lidars;
                        indoors most points are a few metres away). None: use max_range.
    fixed_threshold:    a fixed correspondence scale (m) instead of the adaptive one.
    use_wheel_odometry: predict each scan from the log's odometry increment when present.
    fitness_distance:   a registered point is an inlier if a map point is this close (m).
    prealign_radii:     coarse-to-fine correspondence distances (m) of the planar ICP that refines
                        the prediction before KISS-ICP; () skips it.
    max_iterations, convergence: KISS-ICP's stopping rules.
    threads:            KISS-ICP threads; 0 lets it decide (scans of a few hundred points gain
                        nothing from more than one).
    """

    max_range: float | None = None
    usable_range: float = 30.0
    min_range: float = 0.1
    voxel_size: float = 0.1
    max_points_per_voxel: int = 20
    initial_threshold: float = 0.5
    min_motion_th: float = 0.01
    threshold_range: float | None = 5.0
    fixed_threshold: float | None = None
    use_wheel_odometry: bool = True
    fitness_distance: float = 0.1
    prealign_radii: tuple[float, ...] = (0.5, 0.25, 0.1)
    max_iterations: int = 500
    convergence: float = 1e-4
    threads: int = 1

    def __post_init__(self) -> None:
        for name in ("usable_range", "voxel_size", "initial_threshold", "fitness_distance", "convergence"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise UserError(f"odometry {name} must be a positive number, got {v}")
        for name in ("max_range", "threshold_range", "fixed_threshold"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise UserError(f"odometry {name} must be a positive number or None, got {v}")
        if not (math.isfinite(self.min_range) and self.min_range >= 0):
            raise UserError(f"odometry min_range must be >= 0, got {self.min_range}")
        if not (math.isfinite(self.min_motion_th) and self.min_motion_th >= 0):
            raise UserError(f"odometry min_motion_th must be >= 0, got {self.min_motion_th}")
        for name in ("max_points_per_voxel", "max_iterations"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise UserError(f"odometry {name} must be a positive integer, got {v}")
        if any(not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0) for r in self.prealign_radii):
            raise UserError(f"odometry prealign_radii must be positive distances, got {self.prealign_radii}")
        if int(self.threads) != self.threads or self.threads < 0:
            raise UserError(f"odometry threads must be an integer >= 0, got {self.threads}")

    def range_limit(self, scans: LaserScans) -> float:
        """The farthest hit registered for these scans."""
        return float(self.max_range) if self.max_range is not None else min(scans.max_range, self.usable_range)


@dataclass(frozen=True)
class PoseEstimationConfig:
    """Settings of the two stages: laser odometry and pose graph."""

    odometry: OdometryConfig = OdometryConfig()
    graph: PoseGraphConfig = PoseGraphConfig()
