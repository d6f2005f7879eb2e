"""Maps and trajectories as a ROS bag, for Foxglove, RViz (`ros2 bag play`) and other ROS tools.

Topics:

    /map          nav_msgs/OccupancyGrid, one per map update (a single map: one message). Cells are
                  0-100 = P(occupied) in percent where the update carries probabilities, else 0 (free)
                  or 100 (occupied), as map_server publishes a trinary map; -1 where no ray went.
                  `map --values trinary` (its default) hands over no probabilities, so its bag holds the
                  labels; `--values probability` the marginals; `run` passes the marginals where the
                  method has them.
    /trajectory   nav_msgs/Path in `map`: per update, the poses it mapped (an online run's update carries the
                  estimate it followed, so a Path before a loop closure is not the final one), else the
                  trajectory's poses up to its stamp.
    /scan, /tf, /tf_static   the scans placed by the mapping poses (map -> base_link -> laser), when given.

Row-major from the grid's lower-left cell, rows growing with y: the same layout as GridSpec's flat index.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..core.errors import UserError
from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..core.se2 import robot_poses
from ..io.ros.common import OCCUPANCY_GRID, PATH, POSE_STAMPED, BagOutput, stamps_to_ns
from ..io.ros.writer import mount_messages, scan_messages, scan_stamps_ns, tf_messages

MAP_TOPIC = "/map"
TRAJECTORY_TOPIC = "/trajectory"
MAP_FRAME = "map"


@dataclass
class MapUpdate:
    """One map to publish: at `stamp` (seconds), labels (1 = occupied) on `grid`.

    probabilities: P(occupied) per cell, or None (labels give 0 / 100).
    observed:      cells any ray touched; None = cells whose label is 0 or 1 (negative labels: unknown).
    n_scans:       the map holds the first n_scans scans: its Path has their poses, and without a
                   `stamp` it is stamped at the last one's (without either: at the trajectory's end).
    occupancy:     the OccupancyGrid values already worked out (see `snapshot`); labels are then unused.
    poses:         (n, 3) laser poses of the scans this map holds, as the update placed them: its Path (in
                   place of the trajectory's), stamped as the trajectory's scans `scan_index` (n,), and the
                   update at the last of them without a `stamp`.
    """

    stamp: float | None
    grid: GridSpec
    labels: np.ndarray | None
    probabilities: np.ndarray | None = None
    observed: np.ndarray | None = None
    n_scans: int | None = None
    occupancy: np.ndarray | None = None
    poses: np.ndarray | None = None
    scan_index: np.ndarray | None = None


def snapshot(grid: GridSpec, labels: np.ndarray, probabilities: np.ndarray | None, observed: np.ndarray | None, *,
             stamp: float | None = None, n_scans: int | None = None, poses: np.ndarray | None = None,
             scan_index: np.ndarray | None = None) -> MapUpdate:
    """A MapUpdate that keeps one byte per cell (the OccupancyGrid values), for runs that publish many maps;
    `poses` and `scan_index`: the update's own Path (see MapUpdate)."""
    labels = np.asarray(labels).reshape(-1)
    if labels.size != grid.n_cells:
        raise UserError(f"map update: {labels.size} labels for a grid of {grid.n_cells} cells")
    if (poses is None) != (scan_index is None) or (poses is not None and (
            np.shape(poses) != (len(scan_index), 3))):
        raise UserError("map update: its poses need their scans' indices, one (x, y, theta) a scan")
    return MapUpdate(stamp, grid, None, n_scans=n_scans, occupancy=occupancy_values(labels, observed, probabilities),
                     poses=None if poses is None else np.array(poses, dtype=np.float64),
                     scan_index=None if scan_index is None else np.array(scan_index, dtype=np.int64))


def occupancy_values(labels: np.ndarray, observed: np.ndarray | None = None,
                     probabilities: np.ndarray | None = None) -> np.ndarray:
    """(N,) int8 OccupancyGrid data: 0-100 from the probabilities (or 0 / 100 from the labels), -1 unknown."""
    labels = np.asarray(labels).reshape(-1)
    known = labels >= 0 if observed is None else np.asarray(observed, dtype=bool).reshape(-1)
    if probabilities is not None:
        # float32 first, as the map's NPZ stores them, so both give the same percentages
        p = np.asarray(probabilities, dtype=np.float32).astype(np.float64).reshape(-1)
        if p.shape != labels.shape:
            raise UserError(f"probabilities have {p.size} cells, labels {labels.size}")
        value = np.rint(100.0 * np.clip(np.nan_to_num(p, nan=0.5), 0.0, 1.0))
    else:
        value = np.where(labels == 1, 100, 0)
    return np.where(known, value, -1).astype(np.int8)


def write_map_bag(path: str | os.PathLike, updates: Sequence[MapUpdate | tuple], *,
                  trajectory: np.ndarray | None = None, trajectory_stamps: np.ndarray | None = None,
                  scans: LaserScans | None = None, mount=(0.0, 0.0, 0.0)) -> dict:
    """Write map updates (MapUpdate or (stamp, grid, labels, probabilities[, observed]) tuples) as a bag. Atomic.

    For `run --online`: one update per map (`snapshot` keeps each small), in any order.

    trajectory: (T, 3) laser poses in the map frame with their stamps (s); each update gets the
                Path of the poses up to its stamp (all of them without stamps), or its own (MapUpdate.poses).
    scans:      the scans mapped, placed by `trajectory` (default their own poses).
    mount:      the laser's (x, y, yaw) on the robot: Path and /tf hold robot poses.
    Returns {topic: message count}.
    """
    updates = [u if isinstance(u, MapUpdate) else MapUpdate(*u) for u in updates]
    if not updates:
        raise UserError(f"{path}: no map to write")
    if scans is not None and trajectory is None:
        trajectory = scans.poses
    robot = traj_ns = None
    scan_ns = scan_stamps_ns(scans)[0] if scans is not None else None
    if trajectory is not None:
        robot = robot_poses(trajectory, mount)
        if trajectory_stamps is not None:
            traj_ns = stamps_to_ns(trajectory_stamps)
        elif scans is not None:
            traj_ns = scan_ns
    def stamp_ns(u: MapUpdate) -> int:
        if u.stamp is not None:
            return int(stamps_to_ns(u.stamp))
        if traj_ns is None:
            return 0
        if u.scan_index is not None and len(u.scan_index):
            return int(traj_ns[u.scan_index[-1]])
        return int(traj_ns[-1 if u.n_scans is None else min(max(u.n_scans, 1), len(traj_ns)) - 1])

    for u in updates:  # an update's own poses are stamped as the trajectory's scans they are of
        index = None if u.scan_index is None else np.asarray(u.scan_index)
        if traj_ns is not None and index is not None and index.size and not (
                0 <= index.min() and index.max() < len(traj_ns)):
            raise UserError(f"{path}: a map update's poses are of scans beyond the trajectory's {len(traj_ns)}")

    stamped = sorted((stamp_ns(u), i) for i, u in enumerate(updates))
    with BagOutput(path) as bag:
        streams = [_map_messages(bag, [(ns, updates[i]) for ns, i in stamped], robot, traj_ns, mount)]
        if scans is not None:
            streams += [mount_messages(bag, scan_ns[0], mount), scan_messages(bag, scans, scan_ns),
                        tf_messages(bag, scan_ns, robot, MAP_FRAME)]
        return bag.write_in_time_order(*streams)


def _map_messages(bag: BagOutput, updates, robot: np.ndarray | None, traj_ns: np.ndarray | None, mount):
    """Per update: the OccupancyGrid, then its Path: its own poses, else the trajectory's up to its stamp."""
    for ns, u in updates:
        yield ns, MAP_TOPIC, OCCUPANCY_GRID, _grid_message(bag, u, ns)
        if u.poses is not None:
            stamps = None if traj_ns is None else traj_ns[u.scan_index]
            yield ns, TRAJECTORY_TOPIC, PATH, _path_message(bag, robot_poses(u.poses, mount), stamps, ns)
        elif robot is not None:
            if u.n_scans is not None:
                upto = min(u.n_scans, len(robot))
            else:
                upto = len(robot) if traj_ns is None else int(np.searchsorted(traj_ns, ns, side="right"))
            yield ns, TRAJECTORY_TOPIC, PATH, _path_message(bag, robot[:upto],
                                                            None if traj_ns is None else traj_ns[:upto], ns)


def _grid_message(bag: BagOutput, u: MapUpdate, ns: int):
    t = bag.types
    grid = u.grid
    if u.occupancy is not None:
        data = np.asarray(u.occupancy, dtype=np.int8).reshape(-1)
    else:
        labels = np.asarray(u.labels).reshape(-1)
        if labels.size != grid.n_cells:
            raise UserError(f"map update at {u.stamp}: {labels.size} labels for a grid of {grid.n_cells} cells")
        data = occupancy_values(labels, u.observed, u.probabilities)
    if data.size != grid.n_cells:
        raise UserError(f"map update at {u.stamp}: {data.size} values for a grid of {grid.n_cells} cells")
    info = t["nav_msgs/msg/MapMetaData"](map_load_time=bag.time(ns), resolution=float(grid.resolution),
                                         width=grid.nx, height=grid.ny,
                                         origin=bag.pose(grid.origin[0], grid.origin[1], 0.0))
    return t[OCCUPANCY_GRID](header=bag.header(ns, MAP_FRAME), info=info, data=data)


def _path_message(bag: BagOutput, robot: np.ndarray, stamps: np.ndarray | None, ns: int):
    t = bag.types
    poses = [t[POSE_STAMPED](header=bag.header(int(stamps[i]) if stamps is not None else ns, MAP_FRAME),
                             pose=bag.pose(x, y, yaw)) for i, (x, y, yaw) in enumerate(robot.tolist())]
    return t[PATH](header=bag.header(ns, MAP_FRAME), poses=poses)
