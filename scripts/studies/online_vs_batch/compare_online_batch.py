"""ATE of the online front end (iSAM2 only) against the batch estimator on the same blind log.

    python scripts/studies/online_vs_batch/compare_online_batch.py [cave] [intel]

cave: 120 s of the wander driver in the Stage cave (the built-in cave without the Stage bitmap);
intel: the Radish log, from the data root.
"""
import sys
import time

from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.locate import describe_search, find_data
from slam_ogm.poses import ate_rmse, estimate_poses
from slam_ogm.poses.estimate import blind_log
from slam_ogm.poses.online_frontend import front_end_for, online_key_scans
from slam_ogm.sim.simulator import simulate
from slam_ogm.sim.worlds import load_world, stage_world_path

which = sys.argv[1:] or ["cave", "intel"]
for name in which:
    if name == "cave":
        stage = stage_world_path("cave")
        scans = simulate(load_world(stage if stage is not None else "cave"), seconds=120.0, seed=0, progress=False)
    else:
        intel = find_data("radish", "intel-corrected.log.gz")
        if intel is None:
            print(f"intel: not found ({describe_search()}), skipped")
            continue
        scans = read_carmen(intel, progress=False).scans
    b, ref = blind_log(scans, 0)
    t = time.perf_counter(); est = estimate_poses(b, progress=False); tb = time.perf_counter() - t
    fe = front_end_for(b)
    t = time.perf_counter(); n = sum(1 for _ in online_key_scans(b, front_end=fe)); to = time.perf_counter() - t
    on = fe.finish()
    t2 = time.perf_counter(); solved = fe.finish(solve=True); ts = time.perf_counter() - t2
    print(name, f"batch ATE {ate_rmse(est.poses, ref):.4f} ({tb:.1f}s, {est.n_loop_closures} closures) "
          f"online iSAM2 ATE {ate_rmse(on, ref):.4f} ({to:.1f}s, {n} keys, {fe.n_accepted} closures) "
          f"online+final solve {ate_rmse(solved, ref):.4f} (+{ts:.1f}s)", flush=True)
