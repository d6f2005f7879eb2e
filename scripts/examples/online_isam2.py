#!/usr/bin/env python3
"""Keep an occupancy map beside your own gtsam iSAM2 estimate, scan by scan.

In the style of GTSAM's Pose2ISAM2Example.py: a robot drives a simulated cave; every scan
becomes a Pose2 variable X(i) linked to the previous one by a wheel-odometry factor, and iSAM2
updates the estimate incrementally. At the last scan a loop-closure factor back to the start
(taken from the ground truth here; a scan matcher would find it on a robot) pulls the drifted
trajectory into place. `OnlineMapper` holds the scans by key and, at each `update(values)`,
re-traces only the scans whose poses moved and warm-starts its solver, so the map follows the
estimate at a fraction of a rebuild's cost.

    python scripts/examples/online_isam2.py [--seconds 20] [--update-every 50] [--out online_map]

Prints one line an update (rays re-traced, CPU, energy), then the trajectory's error and the
final map's occupied-cell F1 against the world's floor plan, and writes the map files.
"""

import argparse
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from slam_ogm.eval.map_metrics import map_metrics
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.online import OnlineMapper
from slam_ogm.model.sensor import SensorModel
from slam_ogm.poses import ate_rmse
from slam_ogm.sim.simulator import simulate
from slam_ogm.sim.worlds import load_world

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--seconds", type=float, default=20.0, help="length of the simulated run (default 20)")
parser.add_argument("--update-every", type=int, default=50, help="update the map every N scans (default 50)")
parser.add_argument("--out", type=Path, default=Path("online_map"), help="map files prefix (default online_map)")
args = parser.parse_args()

world = load_world("cave")
scans = simulate(world, seconds=args.seconds, seed=0, progress=False)  # your robot's laser and wheel odometry
odometry = [gtsam.Pose2(*p) for p in scans.odometry]
prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))
odometry_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.02]))
isam = gtsam.ISAM2()
# BP-max on the beam model, fitted to the scans at the first update and again as they grow tenfold.
mapper = OnlineMapper(MappingConfig(method="bp-max", model=SensorModel(kind="beam"), resolution=0.1, max_iters=20),
                      calibrate=True)

for i in range(scans.n_scans):
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    if i == 0:
        graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*scans.poses[0]), prior_noise))
        initial.insert(X(0), gtsam.Pose2(*scans.poses[0]))
    else:
        step = odometry[i - 1].between(odometry[i])
        graph.add(gtsam.BetweenFactorPose2(X(i - 1), X(i), step, odometry_noise))
        initial.insert(X(i), isam.calculateEstimate().atPose2(X(i - 1)).compose(step))
    if i == scans.n_scans - 1:  # a loop closure back to the start
        closure = gtsam.Pose2(*scans.truth[i]).between(gtsam.Pose2(*scans.truth[0]))
        graph.add(gtsam.BetweenFactorPose2(X(i), X(0), closure, odometry_noise))
    isam.update(graph, initial)
    mapper.add_scan(X(i), scans.ranges[i], scans.angles, max_range=scans.max_range)
    if i % args.update_every == args.update_every - 1 or i == scans.n_scans - 1:
        report = mapper.update(isam.calculateEstimate())
        print(f"{report.scans} scans: re-traced {report.rays_retraced} rays in {report.cpu_seconds:.2f} CPU s, "
              f"energy {report.energy:.6g}")

estimate = isam.calculateEstimate()
poses = np.array([[p.x(), p.y(), p.theta()] for p in (estimate.atPose2(X(i)) for i in range(scans.n_scans))])
print(f"trajectory: ATE {ate_rmse(poses, scans.truth):.3f} m (wheel odometry alone "
      f"{ate_rmse(scans.odometry, scans.truth):.3f} m)")
occupancy = mapper.map()  # labels, marginals (where the method has them), observed cells, grid
scores = map_metrics(occupancy.labels, world.rasterise(occupancy.grid), occupancy.observed)
print(f"final map: {occupancy.grid.nx} x {occupancy.grid.ny} cells, occupied F1 {scores['f1']:.3f} "
      f"against the floor plan")
paths = mapper.save(args.out)  # PREFIX.pgm/.yaml/.png/.npz, all four or none
print("wrote " + ", ".join(str(p) for p in paths.values()))
