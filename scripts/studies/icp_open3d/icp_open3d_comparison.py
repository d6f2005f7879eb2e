"""icp2d against open3d's registration on loop-closure-sized problems (the README's numbers).

The icp2d API (build_grid, icp_2d, inlier_fitness, translation_information) rebuilt on
open3d: point-to-point ICP stages, then point-to-plane on z = 0 points whose in-plane normals
come from open3d's covariances (KD-tree neighbours). Both register 35 later scans of a
simulated Stage-cave run onto submaps of an earlier visit from a perturbed guess.

    python scripts/studies/icp_open3d/icp_open3d_comparison.py [--line-radius 0.25]    # 0: point-to-point only
    python scripts/studies/icp_open3d/icp_open3d_comparison.py --estimator              # also swap it into evaluate_on_log
"""
import argparse
import math
import time

import numpy as np
import open3d as o3d

from slam_ogm.poses.icp2d import _MAX_FLATNESS, Registration2D
from slam_ogm.poses.odometry import matrix_to_se2, se2_to_matrix

reg = o3d.pipelines.registration


def _cloud(points):
    p = np.zeros((len(points), 3))
    p[:, :2] = points
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))


class Target:
    def __init__(self, points, cell=None):
        self.points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        self.cloud = _cloud(self.points)
        self._normals = {}

    def line_normals(self, radius, max_flatness=_MAX_FLATNESS):
        key = (radius, max_flatness)
        if key not in self._normals:
            c = o3d.geometry.PointCloud(self.cloud)
            c.estimate_covariances(o3d.geometry.KDTreeSearchParamRadius(radius))
            cov = np.asarray(c.covariances)[:, :2, :2]
            lam, vec = np.linalg.eigh(cov)
            ok = (lam[:, 1] > 0) & (lam[:, 0] <= max_flatness * lam[:, 1])
            n = np.zeros((len(cov), 3))
            n[:, :2] = np.where(ok[:, None], vec[:, :, 0], 0.0)
            self._normals[key] = (n, ok)
        return self._normals[key]

    def with_normals(self, radius):
        n, ok = self.line_normals(radius)
        c = o3d.geometry.PointCloud(self.cloud)
        c.normals = o3d.utility.Vector3dVector(n)
        return c


def build_grid(points, cell=None):
    return Target(points)


def inlier_fitness(source, pose, target, distance):
    if len(source) == 0 or len(target.points) == 0:
        return 0.0, math.inf
    e = reg.evaluate_registration(_cloud(source), target.cloud, float(distance), se2_to_matrix(pose))
    return e.fitness, (e.inlier_rmse if e.fitness > 0 else math.inf)


def translation_information(source, pose, target, distance, normal_radius=0.25, max_flatness=_MAX_FLATNESS):
    if len(source) == 0 or len(target.points) < 3:
        return np.zeros((2, 2))
    e = reg.evaluate_registration(_cloud(source), target.cloud, float(distance), se2_to_matrix(pose))
    corr = np.asarray(e.correspondence_set)
    if len(corr) == 0:
        return np.zeros((2, 2))
    n, ok = target.line_normals(normal_radius, max_flatness)
    m = corr[:, 1][ok[corr[:, 1]]]
    if len(m) == 0:
        return np.zeros((2, 2))
    nn = n[m, :2]
    h = nn.T @ nn / len(m)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    return rot.T @ h @ rot


def icp_2d(source, target, initial_guess, radii=(1.0, 0.5, 0.25, 0.1), inlier_distance=0.1, max_iterations=30,
           tolerance=1e-4, line_radius=0.25):
    source = np.ascontiguousarray(source, dtype=np.float64)
    init = np.asarray(initial_guess, dtype=np.float64).copy()
    if len(source) < 3 or len(target.points) < 3:
        return Registration2D(init, 0.0, math.inf, len(source))
    src = _cloud(source)
    T = se2_to_matrix(init)
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=int(max_iterations))
    p2p = reg.TransformationEstimationPointToPoint()
    for r in radii:
        T = reg.registration_icp(src, target.cloud, float(r), T, p2p, crit).transformation
        T = se2_to_matrix(matrix_to_se2(T))
    if line_radius > 0:
        tgt = target.with_normals(float(line_radius))
        p2l = reg.TransformationEstimationPointToPlane(reg.HuberLoss(float(radii[-1]) / 2))
        T = reg.registration_icp(src, tgt, float(radii[-1]), T, p2l, crit).transformation
    pose = matrix_to_se2(T)
    fitness, rmse = inlier_fitness(source, pose, target, inlier_distance)
    return Registration2D(pose, fitness, rmse, len(source))


def patch():
    """Swap the open3d versions into the odometry and the loop closures."""
    import slam_ogm.poses.loop_closure as lc
    import slam_ogm.poses.odometry as od
    for m in (od, lc):
        for name in ("build_grid", "icp_2d", "inlier_fitness", "translation_information"):
            if hasattr(m, name):
                setattr(m, name, globals()[name])


def main():
    import slam_ogm.poses.icp2d as ours
    from slam_ogm.core.se2 import se2_between
    from slam_ogm.poses.icp2d import icp_schedule, scan_points_2d, transform_points
    from slam_ogm.sim.simulator import WanderConfig, simulate
    from slam_ogm.sim.worlds import load_world, stage_world_path

    stage = stage_world_path("cave")  # the Stage bitmap from the data root, else the built-in cave
    cave = load_world(stage if stage is not None else "cave")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--line-radius", type=float, default=0.25)
    ap.add_argument("--estimator", action="store_true")
    args = ap.parse_args()
    scans = simulate(cave, seconds=1200.0, seed=0, wander=WanderConfig(cruise_speed=1.2), progress=False)
    ref = scans.truth
    rng = np.random.default_rng(0)
    cases = []
    for j in range(200, 14000, 400):
        target = np.concatenate([transform_points(se2_between(ref[j], ref[k]), scan_points_2d(scans, k, 30.0, 0.1))
                                 for k in range(j - 35, j + 36, 5)])
        d = np.hypot(*(ref[j + 500:, :2] - ref[j, :2]).T)
        i = j + 500 + int(np.argmin(d))
        true = se2_between(ref[j], ref[i])
        guess = true + np.array([rng.normal(0, 0.15), rng.normal(0, 0.15), rng.normal(0, 0.03)])
        cases.append((scan_points_2d(scans, i, 30.0, 0.1), target, guess, true))
    import sys
    for mod, name in ((ours, "icp2d (numba)"), (sys.modules[__name__], "open3d")):
        mod.icp_2d(cases[0][0], mod.build_grid(cases[0][1], 0.25), cases[0][2], icp_schedule(1.5, 0.1))  # warm
        c = time.process_time()
        errs = []
        for src, tgt, guess, true in cases:
            r = mod.icp_2d(src, mod.build_grid(tgt, 0.25), guess, icp_schedule(0.75, 0.1), line_radius=args.line_radius)
            errs.append(np.hypot(*(r.pose[:2] - true[:2])))
        dt = (time.process_time() - c) / len(cases)
        errs = np.array(errs)
        print(f"{name}: {dt * 1e3:.2f} ms CPU per ICP (submap ~{len(cases[0][1])} points, scan ~{len(cases[0][0])}), "
              f"median error {np.median(errs) * 100:.1f} cm, within 5 cm {np.mean(errs < 0.05):.2f}")
    if args.estimator:
        from slam_ogm.io.carmen.reader import read_carmen
        from slam_ogm.io.locate import data_root
        from slam_ogm.poses.estimate import evaluate_on_log
        patch()
        runs = [("cave", simulate(cave, seconds=120.0, seed=0, progress=False))]
        root = data_root()
        if root is not None and (root / "radish" / "intel-corrected.log.gz").exists():
            runs.append(("intel", read_carmen(root / "radish" / "intel-corrected.log.gz", progress=False).scans))
        for name, s in runs:
            ev = evaluate_on_log(s, 0)
            print(f"estimator with open3d ICP, {name}: ATE {ev.ate_estimate:.4f} m, {ev.timings['total']:.1f} s")


if __name__ == "__main__":
    main()
