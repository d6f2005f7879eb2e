"""Sessions on a real log: cut it in two, move the second half's frame, place it back, and map the two as one.

    python scripts/dev/sessions_split.py intel [--move 1,-0.6,15] [--error 0.3,5] [--cases 4] [--hold-out 10]

LOG is a Radish name (`intel` reads ../shared/data/radish/intel-corrected.log.gz) or a log's path. The log is cut
at its middle scan; the second half's poses (its reference, hence the seeded noisy odometry the estimator sees)
are moved by --move (x m, y m, degrees), a transform the mapper is not told. Each half's poses are estimated in its
own frame (`estimate_poses` on `blind_log`, as `slam-ogm run` does; the halves get the very odometry noise the
whole log's estimate gets, so the two compare), then `join_sessions` places the second half
from a guess: the truth, --move's inverse, off by --error (m, degrees) in --cases directions (0, 90, 180, 270
degrees of the translation error, the heading error's sign alternating). For each guess it prints:

- exact: the placement when each half's own graph is its reference poses (a chain of tight BetweenFactors over
  its key scans, no closures of its own), against the exact truth, --move's inverse, as the displacement of the
  second half's poses (RMS, m) and the angle (deg): the placement step alone, with no estimate's drift in it;
- placement (the halves' own estimates): the rigid motion the joint solve gives the second half's own frame, against the true one: --move's
  inverse composed with the half's own estimate's misalignment to its reference and the first half's estimate's
  to the reference (so an estimate's own drift is not counted as a placement error), as the displacement of the
  second half's poses (RMS, m) and the angle (deg);
- rigid: the second half's misalignment once the map's frame is fixed by the first half (the best rigid motion of
  the second half's joint poses onto its reference after the first half's joint poses are aligned onto theirs),
  at the second half's centroid, the same for the single-log estimate beside it;
- pairs: the relative pose of every pair of scans of the two halves less than 2.5 m apart (every 3rd scan)
  against the reference's, median translation (m) and rotation (deg), joint and single-log.

Then the held-out prediction, twice (every --hold-out-th scan left out of the map; `map --hold-out 10` and
scripts/studies/model_choice/heldout.py score it so): the default method (the model chosen per log and
calibrated) maps the rest at the log's reference poses, at the single-log estimate (the whole log through
`estimate_poses`) and at the joint estimate of the first guess, and each map is scored on the held-out scans at
that estimate's own poses of them: within1 and within2 of each, and the joint's difference from the single log's.
A held-out scan in an estimate has its pose fitted to its own readings (which flatters an estimate's map), so the
second time the held-out scans are left out of the estimates too (the single log's and both halves', the halves
joined from the first guess's direction) and placed from the scan before each by the odometry between them.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from slam_ogm.core.scans import LaserScans
from slam_ogm.core.se2 import se2_between, se2_compose, se2_inverse
from slam_ogm.eval.scan_prediction import held_out_index, held_out_prediction, split_hold_out
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.locate import find_data
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.solve import run_solver
from slam_ogm.poses.estimate import blind_log, estimate_poses
from slam_ogm.poses.metrics import align_se2, apply_se2
from slam_ogm.poses.sessions import in_frame, join_sessions


def triple(text: str) -> np.ndarray:
    x, y, deg = (float(v) for v in text.split(","))
    return np.array([x, y, math.radians(deg)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log")
    ap.add_argument("--move", type=triple, default=triple("1,-0.6,15"), help="x,y,deg (default 1,-0.6,15)")
    ap.add_argument("--error", default="0.3,5", help="guess error: metres,degrees (default 0.3,5)")
    ap.add_argument("--cases", type=int, default=4, help="guesses, in as many directions (default 4)")
    ap.add_argument("--hold-out", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-maps", action="store_true", help="placements only")
    args = ap.parse_args()
    path = Path(args.log) if Path(args.log).exists() else find_data("radish", f"{args.log}-corrected.log.gz")
    scans = read_carmen(path, progress=False).scans
    ref = scans.truth if scans.truth is not None else scans.poses
    h = scans.n_scans // 2
    first, second = scans.subset(np.arange(h)), scans.subset(np.arange(h, scans.n_scans))
    first.name, second.name = "first half", "second half"
    moved = in_frame(second, args.move)
    truth = se2_inverse(args.move)
    print(f"{path.name}: {scans.n_scans} scans, cut at {h}; second half moved by ({args.move[0]:g} m, "
          f"{args.move[1]:g} m, {math.degrees(args.move[2]):g} deg)")

    t0 = time.process_time()
    # One odometry for all three estimates (the whole log's blind_log), so the halves see the very noise the single
    # log does; each half's estimate starts from its own first reference pose (the second's moved).
    whole = blind_log(scans, args.seed)[0]
    blind = [blind_log(with_odometry(part, whole.odometry[idx]), odometry="log")[0]
             for part, idx in ((first, slice(0, h)), (moved, slice(h, None)))]
    estimates = [estimate_poses(b, progress=False) for b in blind]
    single = estimate_poses(whole, progress=False)
    print(f"estimates (both halves and the whole log): {time.process_time() - t0:.1f} CPU s")

    ideal = [reference_graph(e, p) for e, p in zip(estimates, (first.poses, moved.poses))]
    err_m, err_deg = (float(v) for v in args.error.split(","))
    joints = []
    for k in range(args.cases):
        a = 2 * math.pi * k / args.cases
        off = np.array([err_m * math.cos(a), err_m * math.sin(a), math.radians(err_deg) * (1 if k % 2 == 0 else -1)])
        guess = se2_compose(off, truth)
        t0 = time.process_time()
        joint = join_sessions([blind[0], blind[1]], [guess], estimates=estimates, names=["first half", "second half"])
        cpu = time.process_time() - t0
        p = joint.placements[1]
        head = (f"guess {k + 1} (truth off by {err_m * math.cos(a):+.2f} m, {err_m * math.sin(a):+.2f} m, "
                f"{math.degrees(off[2]):+.1f} deg): ")
        exact = join_sessions([blind[0], blind[1]], [guess], estimates=ideal, names=["first half", "second half"])
        if exact.placements[1].placed:
            shift = apply_se2(exact.placements[1].transform, moved.poses)[:, :2] - apply_se2(truth, moved.poses)[:, :2]
            head += (f"exact {math.sqrt(np.mean(np.sum(shift ** 2, axis=1))):.3f} m "
                     f"{math.degrees(se2_between(truth, exact.placements[1].transform)[2]):+.2f} deg; ")
        else:
            head += f"exact: {exact.placements[1].describe()}; "
        if not p.placed:
            print(head + p.describe() + f" [{cpu:.1f} CPU s]")
            continue
        joints.append(joint)
        # the true placement of the second half's own estimate in the joint frame
        own = estimates[1].poses
        true_t = se2_compose(se2_inverse(align_se2(joint.poses[0], ref[:h])),
                             se2_compose(truth, align_se2(own, moved.poses)))
        shift = apply_se2(p.transform, own)[:, :2] - apply_se2(true_t, own)[:, :2]
        rms = math.sqrt(np.mean(np.sum(shift ** 2, axis=1)))
        turn = math.degrees(se2_between(true_t, p.transform)[2])
        print(head + f"placed: placement {rms:.3f} m {turn:+.2f} deg; "
              + rigid_and_pairs(joint.poses[0], joint.poses[1], ref, h, "joint")
              + f"; {p.agree}/{p.fits} checks agree, {p.closures} inter-session closures [{cpu:.1f} CPU s]")
    print("single-log estimate: " + rigid_and_pairs(single.poses[:h], single.poses[h:], ref, h, "single"))
    if args.no_maps:
        return
    rows = {"reference": ref, "single log": single.poses}
    if joints:
        rows["joint"] = np.concatenate([joints[0].poses[0], joints[0].poses[1]])
    scores = {}
    for name, poses in rows.items():
        t0 = time.process_time()
        scores[name] = held_out(scans.with_poses(poses), args.hold_out)
        print(f"held-out (every {args.hold_out}th scan) at {name} poses: within1 {scores[name]['within1']:.4f} "
              f"within2 {scores[name]['within2']:.4f} [{time.process_time() - t0:.1f} CPU s]", flush=True)
    if "joint" in scores:
        d = scores["joint"]["within1"] - scores["single log"]["within1"]
        print(f"joint - single log: within1 {d:+.4f}")
    # A held-out scan in the estimate has its pose fitted to its own readings, which flatters every estimate's map.
    # Left out of the estimates too, it is placed from the scan before it by the odometry between them.
    held = held_out_index(scans.n_scans, args.hold_out)
    keep = np.ones(scans.n_scans, bool)
    keep[held] = False
    kept = np.flatnonzero(keep)
    t0 = time.process_time()
    single_kept = estimate_poses(whole.subset(keep), progress=False).poses
    halves = [np.flatnonzero(keep[:h]), h + np.flatnonzero(keep[h:])]
    blind_kept = [blind_log(with_odometry(part.subset(idx - off), whole.odometry[idx]), odometry="log")[0]
                  for part, idx, off in ((first, halves[0], 0), (moved, halves[1], h))]
    guess = se2_compose(np.array([err_m, 0.0, math.radians(err_deg)]), truth)
    joint_kept = join_sessions(blind_kept, [guess], names=["first half", "second half"])
    print(f"left out of the estimates too: {joint_kept.placements[1].describe()} "
          f"[{time.process_time() - t0:.1f} CPU s]")
    rows = {"single log": single_kept}
    if joint_kept.placements[1].placed:
        rows["joint"] = np.concatenate(joint_kept.poses)
    for name, poses in rows.items():
        full = np.empty((scans.n_scans, 3))
        full[kept] = poses
        full[held] = se2_compose(full[held - 1], se2_between(whole.odometry[held - 1], whole.odometry[held]))
        t0 = time.process_time()
        scores[name + " (out)"] = held_out(scans.with_poses(full), args.hold_out)
        print(f"held-out scans out of the estimate, at {name} poses: within1 {scores[name + ' (out)']['within1']:.4f} "
              f"within2 {scores[name + ' (out)']['within2']:.4f} [{time.process_time() - t0:.1f} CPU s]", flush=True)
    if "joint (out)" in scores:
        d = scores["joint (out)"]["within1"] - scores["single log (out)"]["within1"]
        print(f"joint - single log, held-out scans out of the estimates: within1 {d:+.4f}")


def with_odometry(scans, odometry: np.ndarray):
    """`scans` with another wheel odometry (its frame does not matter: only its motions are used)."""
    return LaserScans(poses=scans.poses, ranges=np.where(scans.valid, scans.ranges, np.nan), angles=scans.angles,
                      max_range=scans.max_range, min_range=scans.min_range, timestamps=scans.timestamps,
                      odometry=odometry, truth=scans.truth, name=scans.name, _derived=True)


def reference_graph(est, poses: np.ndarray):
    """`est` with its poses, its odometry and its own graph replaced by the reference's: a chain of tight
    BetweenFactors over the same key scans and no closures, so a placement of it has no estimate's drift in it."""
    keys = est.keyframes
    chain = gtsam.NonlinearFactorGraph()
    chain.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*poses[keys[0]]),
                                     gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-4, 1e-4, 1e-5]))))
    tight = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.01, 0.002]))
    for k in range(1, len(keys)):
        chain.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(*se2_between(poses[keys[k - 1]],
                                                                                     poses[keys[k]])), tight))
    return replace(est, poses=poses.copy(), chain=chain, closures=[],
                   odometry=replace(est.odometry, poses=poses.copy()))


def rigid_and_pairs(pa: np.ndarray, pb: np.ndarray, ref: np.ndarray, h: int, label: str) -> str:
    """The second half's rigid misalignment once the first half fixes the frame, and the cross-half pairs' errors."""
    s = align_se2(pa, ref[:h])
    r = align_se2(apply_se2(s, pb), ref[h:])
    c = ref[h:, :2].mean(axis=0)
    moved_c = apply_se2(r, np.array([[c[0], c[1], 0.0]]))[0, :2]
    ia, ib = np.arange(0, h, 3), np.arange(0, len(pb), 3)
    d = np.hypot(ref[ia, 0][:, None] - ref[h + ib, 0][None], ref[ia, 1][:, None] - ref[h + ib, 1][None])
    aa, bb = np.nonzero(d < 2.5)
    e = se2_between(se2_between(ref[ia[aa]], ref[h + ib[bb]]), se2_between(pa[ia[aa]], pb[ib[bb]]))
    return (f"{label} rigid {np.linalg.norm(moved_c - c):.3f} m {math.degrees(r[2]):+.2f} deg, pairs ({len(aa)}) "
            f"median {np.median(np.hypot(e[:, 0], e[:, 1])):.3f} m {np.median(np.degrees(np.abs(e[:, 2]))):.2f} deg")


def held_out(scans, every: int) -> dict:
    """heldout.py's protocol: the default map of the scans but every `every`-th, scored on those."""
    train, test = split_hold_out(scans, every)
    config = MappingConfig()
    grid = grid_for(train, config)
    if config.calibrates():
        cal = calibrate_model(train, config, grid)
        config = config.with_fitted_model(cal.model, cal.summary())
    graph = build_graph(train, config, grid)
    result = run_solver(graph, config)
    return held_out_prediction(test, grid, result.labels, graph.observed)


if __name__ == "__main__":
    main()
