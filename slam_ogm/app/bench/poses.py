"""The bench's pose sections: pose estimation on the cave (kiss-icp + gtsam) and the pose graph's cost as the log grows."""

from __future__ import annotations

import statistics
import time

import numpy as np

from ...core.se2 import relative_motions
from ...eval.map_metrics import map_metrics
from ...io.carmen.reader import read_carmen
from ...mapping.config import DEFAULT_RESOLUTION, MappingConfig
from ...mapping.pipeline import build_graph
from ...mapping.solve import run_solver
from ...model.sensor import SensorModel
from ...poses.config import PoseGraphConfig
from ...poses.estimate import evaluate_on_log
from ...poses.metrics import ate_rmse
from ...poses.odometry import OdometryResult
from ...poses.posegraph import optimize_pose_graph, select_keyframes, values_to_array
from ...sim.simulator import WanderConfig, simulate, simulate_odometry
from .common import cave_world, shared_data


def bench_poses(cave_scans, quick: bool) -> dict:
    """ATE of kiss-icp + gtsam against the truth, and what the estimated poses do to the map.

    Simulated cave (its drifting simulated odometry as prior) and, when the data is there,
    intel-corrected with seeded synthetic odometry noise (its corrected poses are the reference).
    """

    out = {}
    ev = evaluate_on_log(cave_scans, 0)
    config = MappingConfig(resolution=DEFAULT_RESOLUTION, method="bp-max", model=SensorModel(kind="pcsm"),
                           max_iters=20)  # the paper's model: the figure compares poses, not models
    grid = build_graph(cave_scans, config).grid
    world = cave_world()
    truth = world.rasterise(grid)
    f1 = {}
    for name, poses in (("true_poses", cave_scans.truth), ("estimated_poses", ev.estimate.poses)):
        graph = build_graph(cave_scans.with_poses(poses), config, grid)
        f1[name] = map_metrics(run_solver(graph, config).labels, truth, graph.observed)["f1"]
    out["cave"] = {"ate_rmse_odometry_m": ev.ate_odometry, "ate_rmse_estimate_m": ev.ate_estimate,
                   "loop_closures": ev.n_loop_closures, "seconds": ev.timings["total"],
                   "map_f1_true_poses_bp_max": f1["true_poses"], "map_f1_estimated_poses_bp_max": f1["estimated_poses"]}
    intel = shared_data() / "radish" / "intel-corrected.log.gz"
    if quick:
        out["intel"] = {"skipped": "--quick"}
    elif intel.exists():
        ev = evaluate_on_log(read_carmen(intel, progress=False).scans, 0)
        out["intel"] = {"ate_rmse_odometry_m": ev.ate_odometry, "ate_rmse_estimate_m": ev.ate_estimate,
                        "loop_closures": ev.n_loop_closures, "seconds": ev.timings["total"]}
    else:
        out["intel"] = {"skipped": f"{intel} not found"}
    return out


def bench_pose_graph_scale(quick: bool, repeats: int) -> dict:
    """The per-key-scan loop of the pose graph on 5,000 key scans.

    A brisk 2 m/s wander of the cave world, cut after its 5,000th key scan (key scans come
    every 0.3 m or 0.3 rad: about 21 minutes, 16,000 scans; --quick: 500 key scans). To time the pose graph alone, its laser-odometry input is the truth
    with KISS-ICP-sized drift (0.5 % of distance, 0.2 deg per m) instead of a KISS-ICP run;
    the wheel odometry is the simulator's (5 %, 2 deg per m); loop closures register the real
    scans. CPU seconds are the process's own (the machine is shared).
    """

    n_keys = 500 if quick else 5000
    seconds = 150.0 if quick else 1500.0
    scans = simulate(cave_world(), seconds=seconds, seed=0, wander=WanderConfig(cruise_speed=2.0), progress=False)
    laser = simulate_odometry(scans.truth, 1, trans_noise=0.005, rot_noise_deg_per_m=0.2, rot_noise_frac=0.002)
    keys = select_keyframes(relative_motions(laser), PoseGraphConfig().keyframe_travel, PoseGraphConfig().keyframe_turn)
    n = int(keys[n_keys]) if len(keys) > n_keys else scans.n_scans
    scans, laser = scans.subset(slice(0, n)), laser[:n]
    odometry = OdometryResult(poses=laser, relative=relative_motions(laser), fitness=np.ones(n),
                              n_points=np.full(n, scans.n_beams), residual=np.zeros(n),
                              information=np.tile(0.5 * np.eye(2), (n, 1, 1)), prior="wheel odometry")
    cpu, wall = [], []
    for _ in range(1 if quick else max(1, min(repeats, 3))):
        t, c = time.perf_counter(), time.process_time()
        result = optimize_pose_graph(scans, odometry, PoseGraphConfig(), max_range=30.0, min_range=0.1,
                                     progress=False)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - t)
    return {"sim_seconds": float(scans.timestamps[-1]), "scans": n, "key_scans": int(len(result.keyframes)),
            "loop_closures": result.n_accepted, "loop_rejected": result.n_rejected,
            "cpu_seconds": statistics.median(cpu), "wall_seconds": statistics.median(wall), "runs": len(cpu),
            "ate_rmse_laser_odometry_m": ate_rmse(laser, scans.truth),
            "ate_rmse_estimate_m": ate_rmse(values_to_array(result.values, n), scans.truth)}
