"""SE(2) pose algebra on rows (x, y, theta): the one copy every module uses."""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def se2_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊕ b: pose b expressed in frame a, brought to a's parent frame. Broadcasts over rows."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def se2_inverse(a: np.ndarray) -> np.ndarray:
    """The pose that undoes `a`."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -(c * a[..., 0] + s * a[..., 1])
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def se2_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a⁻¹ ⊕ b: pose b seen from frame a."""
    return se2_compose(se2_inverse(a), b)


def relative_motions(poses: np.ndarray) -> np.ndarray:
    """(T-1, 3) motion from each pose to the next, in the earlier pose's frame."""
    poses = np.asarray(poses, dtype=np.float64)
    return se2_between(poses[:-1], poses[1:])


def integrate_motions(start: np.ndarray, motions: np.ndarray) -> np.ndarray:
    """(T, 3) poses from a start pose and T-1 successive relative motions.

    SE(2) composition unrolls into cumulative sums: headings first, then the steps
    rotated by the heading they were taken at.
    """
    start = np.asarray(start, dtype=np.float64)
    motions = np.asarray(motions, dtype=np.float64).reshape(-1, 3)
    th = start[2] + np.concatenate([[0.0], np.cumsum(motions[:, 2])])
    c, s = np.cos(th[:-1]), np.sin(th[:-1])
    steps = np.stack([c * motions[:, 0] - s * motions[:, 1], s * motions[:, 0] + c * motions[:, 1]], axis=1)
    xy = start[:2] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return np.column_stack([xy, wrap_angle(th)])


def robot_poses(laser_poses: np.ndarray, mount) -> np.ndarray:
    """Poses of the robot carrying lasers at `laser_poses`, the laser mounted at `mount` (x, y, yaw) on it.

    A zero mount returns the poses unchanged (headings not re-wrapped).
    """
    laser_poses = np.asarray(laser_poses, dtype=np.float64)
    mount = np.asarray(mount, dtype=np.float64)
    if not np.any(mount):
        return laser_poses.copy()
    return se2_compose(laser_poses, se2_inverse(mount))
