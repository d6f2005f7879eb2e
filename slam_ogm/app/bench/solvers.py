"""The bench's solver sections: every method's iteration in a child process of its own (its peak memory its own), and the threads' speed-up."""

from __future__ import annotations

import math
import multiprocessing as mp
import resource
import time

import numba
import numpy as np

from ...graph.tracing import trace_rays
from ...mapping.config import MappingConfig
from ...mapping.solve import run_solver
from ...model.sensor import SensorModel
from ...solvers import Stop, available_methods, get_method, solve
from .common import load_average, median_time

SOLVER_ITERS = {"bp-sum": 5, "bp-max": 5, "dd": 10, "mh": 2, "mh-heat": 2, "srmp": 5}


def _solver_child(conn, graph, method: str, iters: int, budget: float) -> None:

    config = MappingConfig(method=method, model=SensorModel(kind="pcsm"), max_iters=1, max_seconds=budget,
                           converge_tol=0.0)  # fixed work, under the paper's model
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

    ctx = mp.get_context("fork")
    out = {}
    for method in available_methods():
        if get_method(method).one_pass:  # the ISM's pass is timed beside the tracing (bench_tracing)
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


def bench_threads(scans, graph, repeats: int, iters: int = 4) -> dict:
    """Wall seconds of tracing and of one DD / BP-max iteration on one thread and on all, in the
    same run (same-run ratios survive a loaded machine better than absolute figures)."""


    out = {"threads": numba.config.NUMBA_NUM_THREADS, "load_before": load_average()}
    graph.transpose()
    for n in sorted({1, numba.config.NUMBA_NUM_THREADS}):
        numba.set_num_threads(n)
        row = {"trace_seconds": median_time(lambda: trace_rays(scans, graph.grid), repeats)}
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
