"""`slam-ogm bench`: speed and memory figures on the cave world (medians of repeated runs).

Compile time is kept out of every figure: each kernel runs once on the real data before timing.
Solvers run in forked child processes so each one's peak memory is its own.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import resource
import statistics
import time

import numpy as np

from ...core.errors import UserError
from ...core.grid import GridSpec
from ...graph.tracing import trace_rays
from ...mapping.config import MappingConfig
from ...solvers.ism import ism_logodds

SOLVER_ITERS = {"bp-sum": 5, "bp-max": 5, "dd": 10, "mh": 2, "mh-heat": 2, "srmp": 5}


def cave_world():
    from ...sim.worlds import load_world, stage_world_path

    path = stage_world_path("cave")
    return load_world(str(path) if path is not None else "cave")


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_tracing(scans, grid, repeats: int) -> dict:
    graph = trace_rays(scans, grid)  # compile + first touch
    t_trace = _median_time(lambda: trace_rays(scans, grid), repeats)
    ism_logodds(graph)  # compile
    t_ism = _median_time(lambda: ism_logodds(graph), repeats)
    t_transpose = _median_time(lambda: (setattr(graph, "_transpose", None), graph.transpose()), repeats)
    e = graph.n_edges
    return {
        "rays": graph.n_rays, "edges": e, "grid": [grid.nx, grid.ny], "resolution": grid.resolution,
        "trace_seconds": t_trace, "ism_seconds": t_ism, "transpose_seconds": t_transpose,
        "rays_per_second_trace": graph.n_rays / t_trace,
        "ray_cells_per_second_trace": e / t_trace,
        "ray_cells_per_second_ism": e / t_ism,
        "ray_cells_per_second_trace_plus_ism": e / (t_trace + t_ism),
        "rays_per_second_trace_plus_ism": graph.n_rays / (t_trace + t_ism),
        "bytes_per_edge": graph.bytes_per_edge(),
        "bytes_per_edge_edge_arrays": (graph.ray_cells.itemsize + graph.ray_dist.itemsize
                                       + graph.cell_edges.itemsize),
    }, graph


def bench_octomap(scans, resolution: float, repeats: int, max_scans: int | None = None) -> dict:
    """OctoMap's rays/s for the same scans: insertPointCloud per scan, end points in z = 0."""
    try:
        import pyoctomap
    except ImportError:
        return {"skipped": "pyoctomap is not installed (pip install -e '.[bench]')"}
    n = scans.n_scans if max_scans is None else min(max_scans, scans.n_scans)
    hit = scans.hit
    clouds = []
    for t in range(n):
        r = scans.ranges[t, hit[t]].astype(np.float64)
        a = scans.poses[t, 2] + scans.angles[hit[t]]
        pts = np.column_stack([scans.poses[t, 0] + r * np.cos(a), scans.poses[t, 1] + r * np.sin(a),
                               np.zeros_like(r)])
        clouds.append((pts, np.array([scans.poses[t, 0], scans.poses[t, 1], 0.0])))
    n_rays = sum(len(c[0]) for c in clouds)

    def run():
        tree = pyoctomap.OcTree(resolution)
        for pts, origin in clouds:
            tree.insertPointCloud(pts, origin, max_range=scans.max_range)

    run_times = [_median_time(run, 1) for _ in range(max(1, repeats))]
    t = statistics.median(run_times)
    return {"scans": n, "rays": n_rays, "seconds": t, "rays_per_second": n_rays / t}


def _solver_child(conn, graph, method: str, iters: int, budget: float) -> None:
    from ...mapping.solve import run_solver

    config = MappingConfig(method=method, max_iters=1, max_seconds=budget, converge_tol=0.0)  # fixed work
    run_solver(graph, config)  # compile outside the figures
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    config.max_iters = iters
    config.max_seconds = math.inf
    t = time.perf_counter()
    timed = run_solver(graph, config)
    per_call = (time.perf_counter() - t) / max(1, int(timed.trace[-1, 2]) if len(timed.trace) else iters)
    config.max_iters = 10**9
    config.max_seconds = budget
    long = run_solver(graph, config)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Steady state: CPU seconds between consecutive trace rows over the iterations they span
    # (set-up, compile and the first row excluded), median over the run.
    steps = np.diff(long.trace[:, 2])
    ok = steps > 0
    per_iter = float(np.median(np.diff(long.trace[:, 0])[ok] / steps[ok])) if ok.any() else per_call
    conn.send({"seconds_per_iteration": per_iter, "wall_seconds_per_iteration_short_run": per_call,
               "trace": long.trace, "energy": long.energy,
               "bound": long.bound, "peak_rss_mb": peak / 1024, "rss_growth_mb": (peak - before) / 1024})
    conn.close()


def bench_solvers(graph, budget: float) -> dict:
    from ...solvers import available_methods

    ctx = mp.get_context("fork")
    out = {}
    for method in available_methods():
        if method == "ism":
            continue
        parent, child = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_solver_child, args=(child, graph, method, SOLVER_ITERS.get(method, 5), budget))
        proc.start()
        child.close()
        try:
            res = parent.recv()
        except EOFError:
            res = {"error": f"child exited with {proc.exitcode}"}
        proc.join()
        if "seconds_per_iteration" in res:
            edges = graph.n_edges
            res["edges_per_second_per_iteration"] = edges / res["seconds_per_iteration"]
        out[method] = res
    best = min((r["trace"][:, 3].min() for r in out.values() if "trace" in r and len(r["trace"])), default=math.nan)
    for r in out.values():
        if "trace" not in r:
            continue
        tr = r.pop("trace")
        for tol, key in ((1e-2, "seconds_to_1pct"), (1e-3, "seconds_to_0.1pct")):
            ok = np.flatnonzero(tr[:, 3] <= best + tol * abs(best))
            r[key] = float(tr[ok[0], 0]) if ok.size else None
        r["best_energy_all_solvers"] = best
    return out


def bench_poses(cave_scans, quick: bool) -> dict:
    """ATE of kiss-icp + gtsam against the truth, and what the estimated poses do to the map.

    Simulated cave (its drifting simulated odometry as prior) and, when the data is there,
    intel-corrected with seeded synthetic odometry noise (its corrected poses are the reference).
    """
    from ...eval.map_metrics import map_metrics
    from ...mapping.pipeline import build_graph
    from ...mapping.solve import run_solver
    from ...poses.estimate import evaluate_on_log

    out = {}
    ev = evaluate_on_log(cave_scans, 0)
    config = MappingConfig(resolution=0.05, method="bp-max", max_iters=20)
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
    intel = _shared_data() / "radish" / "intel-corrected.log.gz"
    if quick:
        out["intel"] = {"skipped": "--quick"}
    elif intel.exists():
        from ...io.carmen.reader import read_carmen

        ev = evaluate_on_log(read_carmen(intel, progress=False).scans, 0)
        out["intel"] = {"ate_rmse_odometry_m": ev.ate_odometry, "ate_rmse_estimate_m": ev.ate_estimate,
                        "loop_closures": ev.n_loop_closures, "seconds": ev.timings["total"]}
    else:
        out["intel"] = {"skipped": f"{intel} not found"}
    return out


def bench_bag_reading(n_scans: int, repeats: int) -> dict:
    """Seconds to read the same n_scans scans (with odometry and truth) from a CARMEN log and from an MCAP bag.

    A 120 s cave run repeated, moved on in time, until it has n_scans scans; both files are
    written once into a temporary folder, then each is read `repeats` times (medians).
    """
    import tempfile
    from pathlib import Path

    from ...core.scans import LaserScans
    from ...io.carmen.reader import read_carmen
    from ...io.carmen.writer import write_carmen
    from ...io.ros.reader import read_bag
    from ...io.ros.writer import write_bag
    from ...sim.simulator import simulate

    base = simulate(cave_world(), seconds=120.0, seed=1, progress=False)
    reps = -(-n_scans // base.n_scans)
    tile = lambda a: np.concatenate([a] * reps)[:n_scans]  # noqa: E731
    period = base.timestamps[-1] + base.timestamps[1]
    stamps = (base.timestamps[None, :] + period * np.arange(reps)[:, None]).reshape(-1)[:n_scans]
    scans = LaserScans(poses=tile(base.poses), ranges=tile(np.where(base.valid, base.ranges, np.nan)),
                       angles=base.angles, max_range=base.max_range, timestamps=stamps,
                       odometry=tile(base.odometry), truth=tile(base.truth), name="bench", _derived=True)
    with tempfile.TemporaryDirectory() as tmp:
        log_path, bag_path = Path(tmp) / "bench.log", Path(tmp) / "bench.mcap"
        write_carmen(log_path, scans)
        write_bag(bag_path, scans)
        t_log = _median_time(lambda: read_carmen(log_path, progress=False), repeats)
        t_bag = _median_time(lambda: read_bag(bag_path, progress=False), repeats)
        sizes = {"log_mb": log_path.stat().st_size / 1e6, "bag_mb": bag_path.stat().st_size / 1e6}
    return {"scans": n_scans, "beams": scans.n_beams, "carmen_seconds": t_log, "bag_seconds": t_bag,
            "bag_over_carmen": t_bag / t_log, "bag_microseconds_per_scan": 1e6 * t_bag / n_scans, **sizes}


def bench_pose_graph_scale(quick: bool, repeats: int) -> dict:
    """The per-key-scan loop of the pose graph on 5,000 key scans (issue 10 item 6).

    A brisk 2 m/s wander of the cave world, cut after its 5,000th key scan (key scans come
    every 0.3 m or 0.3 rad: about 21 minutes, 16,000 scans; --quick: 500 key scans). To time the pose graph alone, its laser-odometry input is the truth
    with KISS-ICP-sized drift (0.5 % of distance, 0.2 deg per m) instead of a KISS-ICP run;
    the wheel odometry is the simulator's (5 %, 2 deg per m); loop closures register the real
    scans. CPU seconds are the process's own (the machine is shared).
    """
    from ...core.se2 import relative_motions
    from ...poses.config import PoseGraphConfig
    from ...poses.metrics import ate_rmse
    from ...poses.odometry import OdometryResult
    from ...poses.posegraph import optimize_pose_graph, select_keyframes, values_to_array
    from ...sim.simulator import WanderConfig, simulate, simulate_odometry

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


def _shared_data():
    from ...io.locate import data_root_or_default

    return data_root_or_default()


def _first_time(trace: np.ndarray, reached) -> float:
    """CPU seconds of the first trace row for which reached(energy, bound) holds (inf if none)."""
    for row in trace:
        if reached(row[3], row[4]):
            return float(row[0])
    return math.inf


def warm_start_fraction(scans, *, model=None, resolution: float = 0.05, prefix_fraction: float = 0.9,
                        max_iters: int = 20, icm_passes: int = 2) -> dict:
    """How much of a cold start's time a warm start needs after new scans arrive.

    Maps the first `prefix_fraction` of the scans, then solves all of them twice on the same
    grid: cold (from zero) and warm (from the prefix run's state), each for max_iters sweeps.
    Returns the CPU seconds of the cold run and the fractions of them the warm run needed
    to reach the cold run's final energy and its final relative gap (inf: never reached).
    The prefix run's own time is not counted: it is the mapping done before the scans came.
    """
    from ...model.sensor import SensorModel
    from ...solvers.base import Stop
    from ...solvers.srmp import SRMPOptions, solve

    model = SensorModel() if model is None else model
    if not (0.0 < prefix_fraction < 1.0):
        raise UserError(f"prefix_fraction must be in (0, 1), got {prefix_fraction}")
    n_prefix = max(1, int(round(prefix_fraction * scans.n_scans)))
    grid = GridSpec.from_scans(scans, resolution)
    prefix = trace_rays(scans.subset(np.arange(n_prefix)), grid)
    full = trace_rays(scans, grid)
    options = SRMPOptions(icm_passes=icm_passes)
    before = solve(prefix, model, options, Stop(max_iters=max_iters, converge_tol=0.0))
    cold = solve(full, model, options, Stop(max_iters=max_iters, converge_tol=0.0))
    cold_seconds = float(cold.trace[-1, 0])
    target_energy = cold.energy
    target_gap = cold.gap

    def gap_of(e: float, b: float) -> float:
        return (e - b) / abs(e) if e != 0 else math.nan

    warm = solve(full, model, options, Stop(max_iters=4 * max_iters, converge_tol=0.0), init_state=before.state,
                 callback=lambda i, e, b: not (e <= target_energy and gap_of(e, b) <= target_gap))
    t_energy = _first_time(warm.trace, lambda e, b: e <= target_energy)
    t_gap = _first_time(warm.trace, lambda e, b: gap_of(e, b) <= target_gap)
    return {"scans": scans.n_scans, "prefix_scans": n_prefix, "rays": full.n_rays, "edges": full.n_edges,
            "new_rays": full.n_rays - prefix.n_rays, "cold_seconds": cold_seconds, "cold_energy": cold.energy,
            "cold_gap": target_gap, "warm_energy": warm.energy, "warm_gap": warm.gap,
            "warm_seconds_to_energy": t_energy, "warm_seconds_to_gap": t_gap,
            "fraction_to_energy": t_energy / cold_seconds, "fraction_to_gap": t_gap / cold_seconds}


def bench_warm_start(scans, quick: bool) -> dict:
    return warm_start_fraction(scans, max_iters=5 if quick else 20)


def load_average() -> str:
    """The machine's load averages (1, 5, 15 min): other jobs share these cores."""
    try:
        return " ".join(f"{v:.2f}" for v in __import__("os").getloadavg())
    except OSError:
        return "n/a"


def bench_threads(scans, graph, repeats: int, iters: int = 4) -> dict:
    """Wall seconds of tracing and of one DD / BP-max iteration on one thread and on all, in the
    same run (same-run ratios survive a loaded machine better than absolute figures)."""
    import numba

    from ...model.sensor import SensorModel
    from ...solvers import Stop, solve

    out = {"threads": numba.config.NUMBA_NUM_THREADS, "load_before": load_average()}
    graph.transpose()
    for n in sorted({1, numba.config.NUMBA_NUM_THREADS}):
        numba.set_num_threads(n)
        row = {"trace_seconds": _median_time(lambda: trace_rays(scans, graph.grid), repeats)}
        row["ray_cells_per_second_trace"] = graph.n_edges / row["trace_seconds"]
        for method in ("dd", "bp-max"):
            r = solve(method, graph, SensorModel(), stop=Stop(max_iters=iters, converge_tol=0.0))
            per_iter = float(np.median(np.diff(r.trace[:, 1]))) if len(r.trace) > 1 else math.nan
            row[f"{method}_seconds_per_iteration"] = per_iter
            row[f"{method}_edges_per_second"] = graph.n_edges / per_iter
            row[f"{method}_energy"] = r.energy
        out[f"{n}_thread" + ("s" if n > 1 else "")] = row
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    if len(out) > 3:
        one, all_ = out["1_thread"], out[f"{numba.config.NUMBA_NUM_THREADS}_threads"]
        out["speedup"] = {k: one[k] / all_[k] for k in one if k.endswith("seconds") or k.endswith("per_iteration")}
        out["same_energies"] = all(one[f"{m}_energy"] == all_[f"{m}_energy"] for m in ("dd", "bp-max"))
    out["load_after"] = load_average()
    return out


# ----------------------------------------------------------------------------------------------
# SRMP (issue 10): first iteration warm and cold, sweep against iteration at 1 and 2 threads,
# memory per edge
# ----------------------------------------------------------------------------------------------

_SRMP_COLD_CHILD = """
import json, pickle, sys, time
graph = pickle.load(open(sys.argv[1], "rb"))
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import Stop, solve
cpu, wall = time.process_time(), time.perf_counter()
solve("srmp", graph, SensorModel(), stop=Stop(max_iters=1, converge_tol=0.0))
print(json.dumps([time.process_time() - cpu, time.perf_counter() - wall]))
"""


def _srmp_first_iteration_child(graph_file: str, cache_dir: str) -> tuple[float, float]:
    """(CPU, wall) seconds of SRMP's first iteration from the call, in a new process whose numba
    cache is `cache_dir` (empty: a fresh install)."""
    import json
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", _SRMP_COLD_CHILD, graph_file], env=env, check=True,
                         capture_output=True, text=True).stdout
    cpu, wall = json.loads(out.strip().splitlines()[-1])
    return cpu, wall


def _vm_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def _srmp_memory_child(conn, graph, iters: int) -> None:
    """Peak resident bytes SRMP adds to a process holding the graph (Linux: VmHWM reset first)."""
    from ...model.sensor import SensorModel
    from ...solvers import Stop, solve

    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset the peak to the current resident size
        base = _vm_kib("VmRSS")
        solve("srmp", graph, SensorModel(), stop=Stop(max_iters=iters, converge_tol=0.0))
        conn.send((base * 1024, _vm_kib("VmHWM") * 1024))
    except OSError as exc:
        conn.send(str(exc))
    conn.close()


def bench_srmp(graph, *, repeats: int = 5, iters: int = 6, run_iters: int = 24, cold: bool = True) -> dict:
    """SRMP's figures on `graph` (issue 10): its first iteration's CPU from the call in a warm
    process (kernels compiled, median of `repeats`) and in a new one with an empty and with a
    filled numba cache; sweep against whole-iteration CPU and wall at 1 and 2 threads
    (medians over `iters` iterations, the first left out; their ratio from the totals, as
    decoding runs after some sweeps only) and whether the runs agree bit for bit; a run of
    `run_iters` iterations on every thread, whose mean iteration counts its decodings as a
    run has them (after every sweep early on, each 2, 4 then 8 sweeps later); the peak
    bytes per edge the solver adds to a process holding the graph, beside the graph's own.
    CPU times count every thread; compare them at a load near 0."""
    import os
    import pickle
    import tempfile

    import numba

    from ...model.sensor import SensorModel
    from ...solvers import Stop, solve
    from ...solvers.warmup import compile_kernels

    model = SensorModel()
    out: dict = {"edges": graph.n_edges, "rays": graph.n_rays, "cells": graph.n_cells, "load_before": load_average()}
    compile_kernels("srmp", model)
    solve("srmp", graph, model, stop=Stop(max_iters=1, converge_tol=0.0))  # first touch of the kernels' data
    firsts = []
    for _ in range(repeats):
        cpu, wall = time.process_time(), time.perf_counter()
        solve("srmp", graph, model, stop=Stop(max_iters=1, converge_tol=0.0))
        firsts.append((time.process_time() - cpu, time.perf_counter() - wall))
    out["first_iteration_warm"] = {"cpu_seconds": statistics.median(c for c, _ in firsts),
                                   "wall_seconds": statistics.median(w for _, w in firsts), "load": load_average()}
    if cold:
        with tempfile.TemporaryDirectory() as tmp:
            graph_file = os.path.join(tmp, "graph.pickle")
            with open(graph_file, "wb") as f:
                pickle.dump(graph, f)
            cache = os.path.join(tmp, "numba-cache")
            cpu, wall = _srmp_first_iteration_child(graph_file, cache)
            cached_cpu, cached_wall = _srmp_first_iteration_child(graph_file, cache)
        out["first_iteration_cold"] = {"cpu_seconds": cpu, "wall_seconds": wall,
                                       "cpu_seconds_cache_filled": cached_cpu, "wall_seconds_cache_filled": cached_wall,
                                       "load": load_average()}
    runs = {}
    for threads in sorted({1, max(2, numba.config.NUMBA_NUM_THREADS)} if numba.config.NUMBA_NUM_THREADS > 1 else {1}):
        numba.set_num_threads(threads)
        try:
            r = solve("srmp", graph, model, stop=Stop(max_iters=iters, converge_tol=0.0))
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
        runs[threads] = r
        cpu = np.diff(r.trace[:, 0])
        wall = np.diff(r.trace[:, 1])
        sweep_cpu = np.array(r.info["sweep_seconds"][1:])
        sweep_wall = np.array(r.info["sweep_wall_seconds"][1:])
        out[f"{threads}_thread" + ("s" if threads > 1 else "")] = {
            "sweep_cpu_seconds": float(np.median(sweep_cpu)), "iteration_cpu_seconds": float(np.median(cpu)),
            "sweep_wall_seconds": float(np.median(sweep_wall)), "iteration_wall_seconds": float(np.median(wall)),
            "iteration_over_sweep_cpu": float(cpu.sum() / sweep_cpu.sum()),
            "sweep_edges_per_second_wall": graph.n_edges / float(np.median(sweep_wall)),
            "iteration_edges_per_second_wall": graph.n_edges / float(np.median(wall)),
            "energy": r.energy, "bound": r.bound, "load": load_average()}
    all_threads = numba.config.NUMBA_NUM_THREADS
    long = solve("srmp", graph, model, stop=Stop(max_iters=run_iters, converge_tol=0.0))
    cpu = float(long.trace[-1, 0]) / run_iters
    out["run"] = {"iterations": run_iters, "decoded": long.info["polishes"], "threads": all_threads,
                  "iteration_cpu_seconds": cpu, "iteration_wall_seconds": float(long.trace[-1, 1]) / run_iters,
                  "sweep_cpu_seconds": float(np.mean(long.info["sweep_seconds"])),
                  "edges_per_second": graph.n_edges / (cpu / all_threads), "load": load_average()}
    if len(runs) == 2:
        one, two = runs.values()
        out["same_result_1_and_2_threads"] = bool(np.array_equal(one.labels, two.labels)
                                                  and np.array_equal(one.state["reparam"], two.state["reparam"])
                                                  and one.info["bounds"] == two.info["bounds"])
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_srmp_memory_child, args=(child, graph, 2))
    proc.start()
    got = parent.recv()
    proc.join()
    if isinstance(got, tuple):
        base, peak = got
        out["memory"] = {"graph_bytes_per_edge": graph.bytes_per_edge(),
                         "solver_peak_bytes_per_edge": (peak - base) / max(1, graph.n_edges),
                         "solver_peak_bytes": peak - base, "process_peak_bytes": peak,
                         "state_bytes_per_edge": 4.0}  # r, float32: the only edge-sized array SRMP keeps
    else:
        out["memory"] = {"skipped": got}
    out["load_after"] = load_average()
    return out


def bench_cold_start(log_path, method: str = "ism", repeats: int = 3, extra: tuple[str, ...] = ()) -> dict:
    """Wall and CPU seconds of `slam-ogm map LOG --poses log` in a new process with an empty numba
    cache (a fresh install) and with a warm one, medians of `repeats`."""
    import os
    import subprocess
    import sys
    import tempfile

    def run(cache_dir: str) -> tuple[float, float]:
        with tempfile.TemporaryDirectory() as out:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "slam_ogm", "map", str(log_path), "--poses", "log", "--method",
                            method, *extra, "--out", os.path.join(out, "m")], env=env, check=True, capture_output=True)
            wall = time.perf_counter() - t
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    cold, warm = [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as cache:
            cold.append(run(cache))
            warm.append(run(cache))
    med = lambda xs, i: statistics.median(x[i] for x in xs)  # noqa: E731
    return {"log": str(log_path), "method": method, "options": list(extra), "load": load_average(),
            "cold_wall_seconds": med(cold, 0), "warm_wall_seconds": med(warm, 0),
            "cold_cpu_seconds": med(cold, 1), "warm_cpu_seconds": med(warm, 1),
            "cold_over_warm_wall": med(cold, 0) / med(warm, 0), "cold_over_warm_cpu": med(cold, 1) / med(warm, 1)}


def run_bench(*, repeats: int = 5, quick: bool = False, solvers: bool = True, budget: float = 30.0,
              poses: bool = True, bags: bool = True, online: bool = True, online_method: str | None = None) -> dict:
    from ...sim.simulator import simulate

    world = cave_world()
    seconds = 30.0 if quick else 120.0
    repeats = min(repeats, 3) if quick else repeats
    scans = simulate(world, seconds=seconds, seed=0)
    grid = GridSpec.from_scans(scans, 0.05)
    print(f"cave world ({world.name}), {seconds:g} s simulated: {scans.n_scans} scans, {scans.n_rays} rays, "
          f"grid {grid.nx} x {grid.ny} at 0.05 m; medians of {repeats} runs")
    figures = {"world": world.name, "sim_seconds": seconds, "repeats": repeats}
    figures["tracing"], graph = bench_tracing(scans, grid, repeats)
    figures["threads"] = bench_threads(scans, graph, repeats)
    figures["octomap"] = bench_octomap(scans, 0.05, 1 if quick else min(3, repeats))
    if "rays_per_second" in figures["octomap"]:
        figures["octomap"]["our_rays_per_second_over_octomap"] = (
            figures["tracing"]["rays_per_second_trace_plus_ism"] / figures["octomap"]["rays_per_second"])
    if solvers:
        figures["solvers"] = bench_solvers(graph, 5.0 if quick else budget)
        figures["srmp_warm_start"] = bench_warm_start(scans, quick)
    if poses:
        figures["poses"] = bench_poses(scans, quick)
        figures["pose_graph_scale"] = bench_pose_graph_scale(quick, repeats)
    if bags:
        figures["bag_reading"] = bench_bag_reading(20_000 if quick else 100_000, repeats)
    if online:
        from .online import bench_online

        figures["online"] = bench_online(quick=quick, method=online_method, budget=budget)
    print(format_bench(figures))
    return figures


def format_bench(f: dict) -> str:
    t = f["tracing"]
    lines = ["| figure | value | target |", "|---|---|---|",
             f"| rays traced / s | {t['rays_per_second_trace'] / 1e6:.2f} M | |",
             f"| ray-cells / s, tracing | {t['ray_cells_per_second_trace'] / 1e6:.0f} M | |",
             f"| ray-cells / s, ISM update | {t['ray_cells_per_second_ism'] / 1e6:.0f} M | |",
             f"| ray-cells / s, tracing + ISM | {t['ray_cells_per_second_trace_plus_ism'] / 1e6:.0f} M | >= 100 M |",
             f"| CSR bytes / edge (all arrays, transpose included) | {t['bytes_per_edge']:.2f} | <= 12 |"]
    th = f.get("threads", {})
    for key, row in th.items():
        if key.endswith("thread") or key.endswith("threads"):
            lines.append(f"| {key.replace('_', ' ')}: tracing / DD / BP-max M edges per s (wall) | "
                         f"{row['ray_cells_per_second_trace'] / 1e6:.0f} / {row['dd_edges_per_second'] / 1e6:.0f} / "
                         f"{row['bp-max_edges_per_second'] / 1e6:.0f} | >= 300 / 150 / 150 (both cores) |")
    o = f.get("octomap", {})
    if "rays_per_second" in o:
        lines.append(f"| OctoMap rays / s (insertPointCloud) | {o['rays_per_second'] / 1e6:.3f} M | |")
        lines.append(f"| our rays / s over OctoMap's | {o['our_rays_per_second_over_octomap']:.1f} x | >= 3 x |")
    else:
        lines.append(f"| OctoMap | {o.get('skipped', 'n/a')} | |")
    for m, r in f.get("solvers", {}).items():
        if "error" in r:
            lines.append(f"| {m} | {r['error']} | |")
            continue
        lines.append(f"| {m}: edges / s per iteration | {r['edges_per_second_per_iteration'] / 1e6:.0f} M | "
                     f"{'>= 100 M' if m in ('bp-sum', 'bp-max', 'dd', 'srmp') else ''} |")
        s01 = r.get("seconds_to_0.1pct")
        lines.append(f"| {m}: CPU s to within 0.1 % of best energy | {'never' if s01 is None else f'{s01:.1f}'} | "
                     f"{'<= 30' if m == 'dd' else ''} |")
        lines.append(f"| {m}: final energy / bound | {r['energy']:.6g} / {r['bound']:.6g} | |")
        lines.append(f"| {m}: peak RSS | {r['peak_rss_mb']:.0f} MB | |")
    w = f.get("srmp_warm_start")
    if w:
        lines.append(f"| srmp warm start after the last 10 % of scans: fraction of cold time | "
                     f"{_fmt(w.get('fraction_to_energy'))} (energy), {_fmt(w.get('fraction_to_gap'))} (gap) | |")
    for name, p in f.get("poses", {}).items():
        if "skipped" in p:
            lines.append(f"| poses {name} | skipped: {p['skipped']} | |")
            continue
        target = "<= 0.05 m" if name == "cave" else "<= 0.15 m"
        lines.append(f"| poses {name}: ATE RMSE estimate (odometry) | {p['ate_rmse_estimate_m']:.3f} m "
                     f"({p['ate_rmse_odometry_m']:.3f} m) | {target} |")
        if "map_f1_true_poses_bp_max" in p:
            lines.append(f"| poses {name}: map F1 true / estimated poses (bp-max) | {p['map_f1_true_poses_bp_max']:.3f}"
                         f" / {p['map_f1_estimated_poses_bp_max']:.3f} | within 0.05 |")
    b = f.get("bag_reading")
    if b:
        lines.append(f"| reading {b['scans'] // 1000} k scans: MCAP bag / CARMEN log | {b['bag_seconds']:.2f} s / "
                     f"{b['carmen_seconds']:.2f} s = {b['bag_over_carmen']:.2f} x | <= 1.5 x |")
    g = f.get("pose_graph_scale")
    if g:
        lines.append(f"| pose graph, {g['key_scans']} key scans ({g['loop_closures']} closures): CPU s (wall) | "
                     f"{g['cpu_seconds']:.1f} ({g['wall_seconds']:.1f}) | <= 60 for 5,000 |")
    if "online" in f:
        from .online import format_online

        lines += format_online(f["online"])
    return "\n".join(lines)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"
