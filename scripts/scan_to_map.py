#!/usr/bin/env python3
"""End-to-end scan to map: laser odometry (kiss-icp) and a gtsam pose graph, then a forward-model map.

The whole pipeline through the Python API, one stage after the other:

1. scans: a simulated run of the built-in cave (or any CARMEN log / ROS bag, --log);
2. what a robot would know: the readings and the wheel odometry, anchored at the first pose
   (`poses.estimate.blind_log`; the true or logged poses are kept aside to score with);
3. poses: `estimate_poses` runs KISS-ICP scan-to-map odometry on the 2-D scans, puts its key
   scans in a gtsam iSAM2 pose graph with loop closures verified by ICP, and ends with a
   Levenberg-Marquardt solve (`est.values` is the gtsam.Values);
4. map: the beam forward model is calibrated on the scans at the estimated poses, and the
   ray factor graph is solved by BP-max, beside the ISM on the same grid;
5. files: the trajectory (TUM) and each map (map_server PGM + YAML, PNG, NPZ).

    python scripts/scan_to_map.py [--seconds 90] [--out scan_to_map]
    python scripts/scan_to_map.py --log intel-corrected.log.gz --budget 30

`slam-ogm run` is this pipeline as a command, with figures and a report (slam_ogm/app/scan_to_map.py).
"""

import argparse
import dataclasses
from pathlib import Path

from slam_ogm.eval.map_metrics import map_metrics
from slam_ogm.io.recorded import read_recording
from slam_ogm.io.trajectory import write_trajectory
from slam_ogm.mapping.config import DEFAULT_RESOLUTION, MappingConfig
from slam_ogm.mapping.pipeline import calibrate_model, grid_for, map_scans
from slam_ogm.maps.files import save_map
from slam_ogm.model.sensor import SensorModel
from slam_ogm.poses import ate_rmse, estimate_poses
from slam_ogm.poses.estimate import blind_log
from slam_ogm.sim.simulator import simulate
from slam_ogm.sim.worlds import load_world

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--log", type=Path, help="a CARMEN log or ROS bag (default: a simulated run of the cave)")
parser.add_argument("--seconds", type=float, default=90.0, help="length of the simulated run (default 90)")
parser.add_argument("--budget", type=float, default=10.0, help="wall-clock seconds of the BP-max solve (default 10)")
parser.add_argument("--resolution", type=float, default=DEFAULT_RESOLUTION,
                    help=f"cell size in metres (default {DEFAULT_RESOLUTION:g})")
parser.add_argument("--out", type=Path, default=Path("scan_to_map"), help="output folder (default scan_to_map)")
args = parser.parse_args()

# 1. Scans.
if args.log is None:
    world = load_world("cave")
    scans = simulate(world, seconds=args.seconds, seed=0, progress=False)
else:
    world, scans = None, read_recording(args.log, progress=False).scans
print(f"{scans.name}: {scans.n_scans} scans of {scans.ranges.shape[1]} beams")

# 2. What the estimator may see: readings and odometry (a corrected log, whose odometry repeats its
#    poses, gets seeded synthetic odometry instead); the reference only scores the result.
blind, reference = blind_log(scans, seed=0)

# 3. Poses: kiss-icp odometry, then the gtsam pose graph with loop closures.
est = estimate_poses(blind, progress=False)
print(f"poses: ATE wheel odometry {ate_rmse(blind.odometry, reference):.3f} m, laser odometry "
      f"{ate_rmse(est.odometry.poses, reference):.3f} m, pose graph {ate_rmse(est.poses, reference):.3f} m "
      f"({est.n_loop_closures} loop closures, {est.values.size()} gtsam poses, {est.timings['total']:.1f} s)")

# 4. Map at the estimated poses. method= and model= are given explicitly; the beam model is fitted
#    to this log first (what `slam-ogm map` does), on the scans a user without the reference has.
mapped = scans.with_poses(est.poses)
config = MappingConfig(method="bp-max", model=SensorModel(kind="beam"), resolution=args.resolution,
                       max_seconds=args.budget)
grid = grid_for(mapped, config)
config.model = calibrate_model(mapped, config, grid).model
truth = world.rasterise(grid) if world is not None else None

# 5. Files.
args.out.mkdir(parents=True, exist_ok=True)
write_trajectory(args.out / "trajectory_estimated.txt", est.poses, scans.timestamps)
for method in ("ism", "bp-max"):
    out = map_scans(mapped, dataclasses.replace(config, method=method), grid=grid)
    r = out.result
    save_map(args.out / method, grid, r.labels, out.graph.observed, probabilities=r.marginals, result=r)
    f1 = "" if truth is None else f", occupied F1 {map_metrics(r.labels, truth, out.graph.observed)['f1']:.3f}"
    print(f"map {method}: energy {r.energy:.1f}{f1} ({out.solve_seconds:.1f} s)")
print(f"wrote {args.out}/: trajectory_estimated.txt, ism.* and bp-max.* (pgm, yaml, png, npz)")
