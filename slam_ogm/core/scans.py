"""The laser scan container every dataset produces and every later stage consumes."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import UserError

log = logging.getLogger(__name__)

USABLE_QUANTILE = 0.999  # see LaserScans.default_usable_range
USABLE_FACTOR = 1.25
# Noisy no-returns (see LaserScans.no_return_spread): hits within this many of their spreads below max_range
# count as no-returns, so that 2.3 % of the no-returns that noise reads short are left as hits
NO_RETURN_MARGIN = 2.0
NOISY_NO_RETURN_SHARE = 0.005  # of the valid readings: fewer beyond max_range are no sign of noisy no-returns
NO_RETURN_CODE_SHARE = 0.01  # a value this share of the readings beyond max_range hold is a code, not noise


@dataclass
class LaserScans:
    """T scans of K beams each, with the sensor pose of every scan.

    poses:      (T, 3) float64, sensor pose (x, y, theta) in the world frame.
    ranges:     (T, K) float32, metres. Readings >= max_range mean "no return".
    angles:     (K,) float64, beam angles in the sensor frame (radians, CCW).
    max_range:  readings at or beyond this are no-return beams.
    min_range:  readings below this are invalid and dropped.
    timestamps: optional (T,) float64 seconds.
    odometry:   optional (T, 3) float64 wheel-odometry poses of the sensor (a motion prior).
    truth:      optional (T, 3) float64 ground-truth sensor poses (simulation, reference).

    Invalid readings (NaN, inf, negative, below min_range) are never kept as
    measurements: they are marked False in `valid`, counted in `n_dropped` and
    reported once in the log.
    """

    poses: np.ndarray
    ranges: np.ndarray
    angles: np.ndarray
    max_range: float
    min_range: float = 0.0
    timestamps: np.ndarray | None = None
    odometry: np.ndarray | None = None
    truth: np.ndarray | None = None
    name: str = ""
    _derived: bool = field(default=False, repr=False)  # a copy of checked scans: already reported
    valid: np.ndarray = field(init=False, repr=False)
    n_dropped: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.poses = np.ascontiguousarray(self.poses, dtype=np.float64)
        self.ranges = np.array(self.ranges, dtype=np.float32, copy=True)
        self.angles = np.ascontiguousarray(self.angles, dtype=np.float64).reshape(-1)
        if self.ranges.ndim != 2 or self.ranges.shape[0] == 0 or self.ranges.shape[1] == 0:
            raise UserError(f"scans are empty: ranges must be (T, K) with T, K > 0, got shape {self.ranges.shape}")
        t, k = self.ranges.shape
        if self.poses.shape != (t, 3):
            raise UserError(f"poses must have shape ({t}, 3) to match {t} scans, got {self.poses.shape}")
        if self.angles.shape != (k,):
            raise UserError(f"angles must have {k} entries to match {k} beams per scan, got {self.angles.shape[0]}")
        if not np.all(np.isfinite(self.poses)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(self.poses), axis=1))[0])
            raise UserError(f"pose of scan {bad} is not finite: {self.poses[bad].tolist()}")
        if not np.all(np.isfinite(self.angles)):
            raise UserError("beam angles contain NaN or inf")
        if not (np.isfinite(self.max_range) and self.max_range > 0):
            raise UserError(f"max_range must be a positive number, got {self.max_range}")
        if not (0 <= self.min_range < self.max_range):
            raise UserError(f"min_range must be in [0, max_range), got {self.min_range}")
        for name in ("timestamps",):
            arr = getattr(self, name)
            if arr is not None:
                arr = np.ascontiguousarray(arr, dtype=np.float64).reshape(-1)
                if arr.shape != (t,):
                    raise UserError(f"{name} must have {t} entries, got {arr.shape[0]}")
                setattr(self, name, arr)
        for name in ("odometry", "truth"):
            arr = getattr(self, name)
            if arr is not None:
                arr = np.ascontiguousarray(arr, dtype=np.float64)
                if arr.shape != (t, 3):
                    raise UserError(f"{name} must have shape ({t}, 3), got {arr.shape}")
                setattr(self, name, arr)
        with np.errstate(invalid="ignore"):
            self.valid = np.isfinite(self.ranges) & (self.ranges >= self.min_range)
        self.n_dropped = int(self.valid.size - np.count_nonzero(self.valid))
        # Keep dropped readings out of every later computation, even one that forgets the mask.
        self.ranges[~self.valid] = 0.0
        if self.n_dropped and not self._derived:
            log.warning("%s: dropped %d of %d readings (NaN, inf, negative or below min_range %.3g m)",
                        self.name or "scans", self.n_dropped, self.valid.size, self.min_range)

    @property
    def n_scans(self) -> int:
        return self.ranges.shape[0]

    @property
    def n_beams(self) -> int:
        return self.ranges.shape[1]

    @property
    def n_rays(self) -> int:
        """Number of valid measurements (rays that become factors)."""
        return int(np.count_nonzero(self.valid))

    @property
    def has_independent_odometry(self) -> bool:
        """True when `odometry` is a motion prior of its own, not a copy of `poses`.

        Radish corrected logs repeat their corrected poses in the odometry fields: using
        those as a prior would hand the estimator the answer.
        """
        return self.odometry is not None and not np.allclose(self.odometry, self.poses, atol=1e-6)

    @property
    def hit(self) -> np.ndarray:
        """(T, K) bool: valid readings with a return (below max_range)."""
        return self.valid & (self.ranges < self.max_range)

    def default_usable_range(self) -> float:
        """How far free space is traced by default: the sensor's reach as the log shows it.

        USABLE_FACTOR times the range within which USABLE_QUANTILE of the hits lie (rounded up to
        0.1 m), never beyond max_range. A short-range sensor (Stage's 8 m SICK) gets its max range;
        an 80 m SICK indoors, whose hits mostly end within 20 m, does not sweep free space 80 m out
        along every no-return beam, and its few stray long hits count as no-returns. With no hits
        at all: max_range.

        Where noise scatters the no-returns about max_range (`no_return_spread`), a reading just below it
        is as likely a no-return as a wall: never beyond max_range - NO_RETURN_MARGIN spreads. Otherwise,
        at the edge of what a log covers, the short half of the no-returns draws walls in open space.
        """
        hits = self.ranges[self.hit]
        if hits.size == 0:
            return float(self.max_range)
        reach = math.ceil(USABLE_FACTOR * float(np.quantile(hits, USABLE_QUANTILE)) * 10.0) / 10.0
        trusted = float(self.max_range) - NO_RETURN_MARGIN * self.no_return_spread()
        # (half of max_range at the least: a spread that large is no sensor's noise, and not trusted)
        return float(min(self.max_range, reach, max(trusted, 0.5 * float(self.max_range))))

    def no_return_spread(self) -> float:
        """How far noise scatters the no-returns about max_range (metres; 0 when they read it exactly).

        Stage's `lasernoise` multiplies every reading, no-returns included, by N(1, s): half of them read
        beyond max_range, a continuum, and half below it, as false hits. The continuum beyond max_range
        is the upper half of a normal about it, so its median excess is 0.6745 of the spread. A real
        sensor reads its no-returns at max_range or at a code beyond it (81.91 m on a SICK): values held by
        NO_RETURN_CODE_SHARE of the readings beyond max_range are codes and are left out, and fewer than
        NOISY_NO_RETURN_SHARE of the readings beyond max_range mean no noisy no-returns.
        """
        beyond = self.ranges[self.valid & (self.ranges > self.max_range)]
        if beyond.size < NOISY_NO_RETURN_SHARE * max(self.n_rays, 1):
            return 0.0
        values, counts = np.unique(beyond, return_counts=True)
        noise = np.repeat(values, np.where(counts >= NO_RETURN_CODE_SHARE * beyond.size, 0, counts))
        if noise.size < NOISY_NO_RETURN_SHARE * self.n_rays:
            return 0.0
        return float(np.median(noise.astype(np.float64) - float(self.max_range))) / 0.6745

    def endpoints(self, usable_range: float | None = None, *, hits_only: bool = False,
                  overshoot: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """(M, 2) world coordinates of the end of every valid beam (or of every hit).

        Hits end at their range (plus overshoot[0] + overshoot[1] * range, as graph.tracing traces them past
        their reading); no-return beams at `usable_range` (default max_range).
        """
        reach = self.max_range if usable_range is None else usable_range
        mask = self.hit if hits_only else self.valid
        hit = self.hit & (self.ranges <= reach)
        r = np.where(hit, self.ranges + overshoot[0] + overshoot[1] * self.ranges, reach)[mask]
        t_idx, k_idx = np.nonzero(mask)
        a = self.poses[t_idx, 2] + self.angles[k_idx]
        x = self.poses[t_idx, 0] + r * np.cos(a)
        y = self.poses[t_idx, 1] + r * np.sin(a)
        return np.stack([x, y], axis=1)

    def subset(self, index) -> "LaserScans":
        """A new LaserScans holding the scans selected by `index` (slice, mask or indices)."""
        idx = np.arange(self.n_scans)[index]
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        out = LaserScans(poses=self.poses[idx], ranges=np.where(self.valid[idx], self.ranges[idx], np.nan),
                         angles=self.angles, max_range=self.max_range, min_range=self.min_range,
                         timestamps=pick(self.timestamps), odometry=pick(self.odometry),
                         truth=pick(self.truth), name=self.name, _derived=True)
        return out

    def with_poses(self, poses: np.ndarray) -> "LaserScans":
        """The same readings seen from other sensor poses (e.g. estimated ones)."""
        return LaserScans(poses=poses, ranges=np.where(self.valid, self.ranges, np.nan), angles=self.angles,
                          max_range=self.max_range, min_range=self.min_range, timestamps=self.timestamps,
                          odometry=self.odometry, truth=self.truth, name=self.name, _derived=True)
