"""Trajectory error metrics (ATE after rigid alignment, RPE); the SE(2) algebra is slam_ogm.core.se2.

Poses are rows (x, y, theta). Everything here is plain numpy so that the metrics
can score any trajectory, however it was produced.
"""

from __future__ import annotations

import numpy as np

from ..core.errors import UserError
from ..core.se2 import se2_between, se2_compose, wrap_angle  # noqa: F401  (part of this module's API)

# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------

def _check_pair(estimate: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    estimate = np.asarray(estimate, dtype=np.float64)
    reference = np.asarray(reference, dtype=np.float64)
    if estimate.ndim != 2 or estimate.shape[1] != 3 or estimate.shape != reference.shape:
        raise UserError(f"trajectories must both be (T, 3) x, y, theta arrays of one length, "
                        f"got {estimate.shape} and {reference.shape}")
    if len(estimate) == 0:
        raise UserError("trajectories are empty")
    if not (np.all(np.isfinite(estimate)) and np.all(np.isfinite(reference))):
        raise UserError("trajectories contain NaN or inf")
    return estimate, reference


def align_se2(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """The rigid motion (x, y, theta) that best maps estimated positions onto the reference.

    Closed-form least squares over positions (Horn/Umeyama in 2-D, no scale): the
    angle comes from the centred cross-covariance, the shift from the centroids.
    """
    estimate, reference = _check_pair(estimate, reference)
    pe, pr = estimate[:, :2], reference[:, :2]
    ce, cr = pe.mean(axis=0), pr.mean(axis=0)
    de, dr = pe - ce, pr - cr
    angle = np.arctan2(np.sum(de[:, 0] * dr[:, 1] - de[:, 1] * dr[:, 0]),
                       np.sum(de[:, 0] * dr[:, 0] + de[:, 1] * dr[:, 1]))
    c, s = np.cos(angle), np.sin(angle)
    shift = cr - np.array([c * ce[0] - s * ce[1], s * ce[0] + c * ce[1]])
    return np.array([shift[0], shift[1], angle])


def apply_se2(transform: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses moved by a rigid transform of the world frame."""
    return se2_compose(np.asarray(transform, dtype=np.float64)[None, :], poses)


def ate_rmse(estimate: np.ndarray, reference: np.ndarray, align: bool = True) -> float:
    """Absolute trajectory error: RMS position error (m), after SE(2) alignment unless align=False."""
    estimate, reference = _check_pair(estimate, reference)
    if align:
        estimate = apply_se2(align_se2(estimate, reference), estimate)
    return float(np.sqrt(np.mean(np.sum((estimate[:, :2] - reference[:, :2]) ** 2, axis=1))))


def rpe(estimate: np.ndarray, reference: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """Relative pose error over `delta` frames: (translation RMSE in m, rotation RMSE in rad).

    Compares each estimated motion i -> i+delta with the reference motion, in the
    frame of pose i, so it measures local drift independently of the world frame.
    """
    estimate, reference = _check_pair(estimate, reference)
    if not (isinstance(delta, (int, np.integer)) and 1 <= delta < len(estimate)):
        raise UserError(f"RPE delta must be an integer in [1, {len(estimate) - 1}], got {delta}")
    rel_est = se2_between(estimate[:-delta], estimate[delta:])
    rel_ref = se2_between(reference[:-delta], reference[delta:])
    err = se2_between(rel_ref, rel_est)
    trans = float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))))
    rot = float(np.sqrt(np.mean(wrap_angle(err[:, 2]) ** 2)))
    return trans, rot
