"""Pose trajectories as text files: TUM (`t x y z qx qy qz qw`) or plain `[t] x y theta` rows.

The format is told by the number of columns, so no option is needed when reading:
3 = `x y theta`, 4 = `t x y theta`, 8 = TUM (yaw taken from the quaternion).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from ..core import limits
from ..core.errors import UserError
from .atomic import atomic_output
from .inputs import is_number, read_input

TRAJECTORY_FORMATS = ("tum", "xytheta")
_COLUMNS = {3: "x y theta", 4: "t x y theta", 8: "TUM t x y z qx qy qz qw"}
_QUATERNION = limits.Bounds(-1e6, 1e6)  # normalised here, so any scale is fine short of overflow
_BOUNDS = {"t": limits.TIMESTAMP, "x": limits.COORDINATE, "y": limits.COORDINATE, "z": limits.COORDINATE,
           "theta": limits.HEADING, "qx": _QUATERNION, "qy": _QUATERNION, "qz": _QUATERNION, "qw": _QUATERNION}


def yaw_from_quaternion(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """Rotation about z of unit quaternions (x, y, z, w), in (-pi, pi]."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def read_trajectory(path: str | os.PathLike, n_scans: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Read poses from a TUM or `[t] x y theta` text file.

    Returns (poses (T, 3) float64 as x, y, theta; timestamps (T,) or None when the
    file has no time column). `#` comments and blank lines are skipped. Any bad
    line raises UserError naming the file and line; so does a pose count that
    differs from `n_scans`.
    """
    path = Path(path)
    raw = read_input(path, "trajectory file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None

    rows: list[list[float]] = []
    ncol = 0
    first_line = 0
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        fields = line.split()
        if ncol == 0:
            if len(fields) not in _COLUMNS:
                raise UserError(f"{path}:{lineno}: {len(fields)} columns; expected 3 (x y theta), "
                                f"4 (t x y theta) or 8 (TUM t x y z qx qy qz qw)")
            ncol, first_line = len(fields), lineno
        elif len(fields) != ncol:
            raise UserError(f"{path}:{lineno}: {len(fields)} columns but line {first_line} has {ncol} "
                            f"({_COLUMNS[ncol]})")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not is_number(f))
            raise UserError(f"{path}:{lineno}: '{bad}' is not a number") from None
        if not all(map(math.isfinite, values)):
            raise UserError(f"{path}:{lineno}: NaN or inf in a pose")
        for name, value in zip(_COLUMNS[ncol].split()[-ncol:], values):
            why = _BOUNDS[name].problem(value)
            if why is not None:
                raise UserError(f"{path}:{lineno}: {name} {why}")
        if ncol == 8 and math.hypot(*values[4:8]) < 1e-9:
            raise UserError(f"{path}:{lineno}: quaternion is zero")
        rows.append(values)

    if not rows:
        raise UserError(f"{path}: no poses in the file")
    data = np.array(rows, dtype=np.float64)
    if ncol == 3:
        poses, stamps = data, None
    elif ncol == 4:
        poses, stamps = data[:, 1:4], data[:, 0]
    else:
        q = data[:, 4:8] / np.linalg.norm(data[:, 4:8], axis=1, keepdims=True)
        yaw = yaw_from_quaternion(q[:, 0], q[:, 1], q[:, 2], q[:, 3])
        poses, stamps = np.column_stack([data[:, 1], data[:, 2], yaw]), data[:, 0]
    if n_scans is not None and len(poses) != n_scans:
        raise UserError(f"{path}: {len(poses)} poses in the trajectory but the scans have {n_scans}")
    return np.ascontiguousarray(poses), None if stamps is None else np.ascontiguousarray(stamps)




def write_trajectory(path: str | os.PathLike, poses: np.ndarray, timestamps: np.ndarray | None = None,
                     fmt: str = "tum") -> None:
    """Write (T, 3) poses atomically as TUM or as `[t] x y theta` rows.

    TUM needs a time column: without `timestamps` the scan index is written.
    `xytheta` writes `t x y theta` when `timestamps` is given, else `x y theta`.
    """
    if fmt not in TRAJECTORY_FORMATS:
        raise UserError(f"trajectory format must be one of {', '.join(TRAJECTORY_FORMATS)}, got '{fmt}'")
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) == 0:
        raise UserError(f"{path}: poses must have shape (T, 3) with T > 0, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise UserError(f"{path}: poses contain NaN or inf")
    if timestamps is not None:
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if timestamps.shape != (len(poses),):
            raise UserError(f"{path}: {timestamps.shape[0]} timestamps for {len(poses)} poses")
        if not np.all(np.isfinite(timestamps)):
            raise UserError(f"{path}: timestamps contain NaN or inf")

    if fmt == "tum":
        stamps = np.arange(len(poses), dtype=np.float64) if timestamps is None else timestamps
        half = 0.5 * poses[:, 2]
        zeros = np.zeros(len(poses))
        table = np.column_stack([stamps, poses[:, 0], poses[:, 1], zeros, zeros, zeros, np.sin(half), np.cos(half)])
        header = "# timestamp x y z qx qy qz qw\n"
        row = "%.6f %.6f %.6f %.1f %.1f %.1f %.12f %.12f\n"
    elif timestamps is None:
        table, header, row = poses, "# x y theta\n", "%.6f %.6f %.10f\n"
    else:
        table = np.column_stack([timestamps, poses])
        header, row = "# t x y theta\n", "%.6f %.6f %.6f %.10f\n"
    text = header + "".join(row % tuple(r) for r in table.tolist())
    with atomic_output(path, "wb") as fh:
        fh.write(text.encode("utf-8"))
