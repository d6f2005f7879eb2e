"""SRMP's benchmarks: a sweep's time on every thread count, its first iteration with an empty numba cache, its memory, and warm starts after new scans."""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import pickle
import statistics
import subprocess
import sys
import tempfile
import time

import numba
import numpy as np

from ...core.errors import UserError
from ...core.grid import GridSpec
from ...graph.tracing import trace_rays
from ...mapping.config import DEFAULT_RESOLUTION
from ...model.sensor import SensorModel
from ...solvers import Stop, solve, srmp
from ...solvers.warmup import compile_kernels
from .common import first_time, load_average


def warm_start_fraction(scans, *, model=None, resolution: float = DEFAULT_RESOLUTION, prefix_fraction: float = 0.9,
                        max_iters: int = 20, icm_passes: int = 2) -> dict:
    """How much of a cold start's time a warm start needs after new scans arrive.

    Maps the first `prefix_fraction` of the scans, then solves all of them twice on the same
    grid: cold (from zero) and warm (from the prefix run's state), each for max_iters sweeps.
    Returns the CPU seconds of the cold run and the fractions of them the warm run needed
    to reach the cold run's final energy and its final relative gap (inf: never reached).
    The prefix run's own time is not counted: it is the mapping done before the scans came.
    """

    model = SensorModel() if model is None else model
    if not (0.0 < prefix_fraction < 1.0):
        raise UserError(f"prefix_fraction must be in (0, 1), got {prefix_fraction}")
    n_prefix = max(1, int(round(prefix_fraction * scans.n_scans)))
    grid = GridSpec.from_scans(scans, resolution)
    prefix = trace_rays(scans.subset(np.arange(n_prefix)), grid)
    full = trace_rays(scans, grid)
    options = srmp.SRMPOptions(icm_passes=icm_passes)
    before = srmp.solve(prefix, model, options, Stop(max_iters=max_iters, converge_tol=0.0))
    cold = srmp.solve(full, model, options, Stop(max_iters=max_iters, converge_tol=0.0))
    cold_seconds = float(cold.trace[-1, 0])
    target_energy = cold.energy
    target_gap = cold.gap

    def gap_of(e: float, b: float) -> float:
        return (e - b) / abs(e) if e != 0 else math.nan

    warm = srmp.solve(full, model, options, Stop(max_iters=4 * max_iters, converge_tol=0.0), init_state=before.state,
                 callback=lambda i, e, b: not (e <= target_energy and gap_of(e, b) <= target_gap))
    t_energy = first_time(warm.trace, lambda e, b: e <= target_energy)
    t_gap = first_time(warm.trace, lambda e, b: gap_of(e, b) <= target_gap)
    return {"scans": scans.n_scans, "prefix_scans": n_prefix, "rays": full.n_rays, "edges": full.n_edges,
            "new_rays": full.n_rays - prefix.n_rays, "cold_seconds": cold_seconds, "cold_energy": cold.energy,
            "cold_gap": target_gap, "warm_energy": warm.energy, "warm_gap": warm.gap,
            "warm_seconds_to_energy": t_energy, "warm_seconds_to_gap": t_gap,
            "fraction_to_energy": t_energy / cold_seconds, "fraction_to_gap": t_gap / cold_seconds}


def bench_warm_start(scans, quick: bool) -> dict:
    return warm_start_fraction(scans, max_iters=5 if quick else 20)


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
    """SRMP's figures on `graph`: its first iteration's CPU from the call in a warm
    process (kernels compiled, median of `repeats`) and in a new one with an empty and with a
    filled numba cache; sweep against whole-iteration CPU and wall at 1 and 2 threads
    (medians over `iters` iterations, the first left out; their ratio from the totals, as
    decoding runs after some sweeps only) and whether the runs agree bit for bit; a run of
    `run_iters` iterations on every thread, whose mean iteration counts its decodings as a
    run has them (after every sweep early on, each 2, 4 then 8 sweeps later); the peak
    bytes per edge the solver adds to a process holding the graph, beside the graph's own.
    CPU times count every thread; compare them at a load near 0."""
    model = SensorModel()
    out: dict = {"edges": graph.n_edges, "rays": graph.n_rays, "cells": graph.n_cells, "load_before": load_average()}
    compile_kernels("srmp", model)
    solve("srmp", graph, model, stop=Stop(max_iters=1, converge_tol=0.0))  # first touch of the kernels' data
    out.update(_first_iterations(graph, model, repeats, cold))
    runs = {}
    for threads in sorted({1, max(2, numba.config.NUMBA_NUM_THREADS)} if numba.config.NUMBA_NUM_THREADS > 1 else {1}):
        runs[threads], out[f"{threads}_thread" + ("s" if threads > 1 else "")] = _on_threads(graph, model, threads,
                                                                                             iters)
    out["run"] = _long_run(graph, model, run_iters)
    if len(runs) == 2:
        one, two = runs.values()
        out["same_result_1_and_2_threads"] = bool(np.array_equal(one.labels, two.labels)
                                                  and np.array_equal(one.state.reparam, two.state.reparam)
                                                  and one.info["bounds"] == two.info["bounds"])
    out["memory"] = _memory(graph)
    out["load_after"] = load_average()
    return out


def _first_iterations(graph, model, repeats: int, cold: bool) -> dict:
    """The first iteration's CPU and wall from the call: in this warm process (median of `repeats`), and in
    a new process with an empty numba cache, then with that cache filled."""
    firsts = []
    for _ in range(repeats):
        cpu, wall = time.process_time(), time.perf_counter()
        solve("srmp", graph, model, stop=Stop(max_iters=1, converge_tol=0.0))
        firsts.append((time.process_time() - cpu, time.perf_counter() - wall))
    out = {"first_iteration_warm": {"cpu_seconds": statistics.median(c for c, _ in firsts),
                                    "wall_seconds": statistics.median(w for _, w in firsts), "load": load_average()}}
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
    return out


def _on_threads(graph, model, threads: int, iters: int):
    """(result, figures) of `iters` iterations on `threads` threads: medians of the sweep and the whole
    iteration (the first left out), their ratio from the totals (decoding runs after some sweeps only)."""
    numba.set_num_threads(threads)
    try:
        r = solve("srmp", graph, model, stop=Stop(max_iters=iters, converge_tol=0.0))
    finally:
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    cpu = np.diff(r.trace[:, 0])
    wall = np.diff(r.trace[:, 1])
    sweep_cpu = np.array(r.info["sweep_seconds"][1:])
    sweep_wall = np.array(r.info["sweep_wall_seconds"][1:])
    return r, {"sweep_cpu_seconds": float(np.median(sweep_cpu)), "iteration_cpu_seconds": float(np.median(cpu)),
               "sweep_wall_seconds": float(np.median(sweep_wall)), "iteration_wall_seconds": float(np.median(wall)),
               "iteration_over_sweep_cpu": float(cpu.sum() / sweep_cpu.sum()),
               "sweep_edges_per_second_wall": graph.n_edges / float(np.median(sweep_wall)),
               "iteration_edges_per_second_wall": graph.n_edges / float(np.median(wall)),
               "energy": r.energy, "bound": r.bound, "load": load_average()}


def _long_run(graph, model, run_iters: int) -> dict:
    """A run of `run_iters` iterations on every thread: its mean iteration counts its decodings as a run has
    them (after every sweep early on, each 2, 4 then 8 sweeps later)."""
    all_threads = numba.config.NUMBA_NUM_THREADS
    long = solve("srmp", graph, model, stop=Stop(max_iters=run_iters, converge_tol=0.0))
    cpu = float(long.trace[-1, 0]) / run_iters
    return {"iterations": run_iters, "decoded": long.info["polishes"], "threads": all_threads,
            "iteration_cpu_seconds": cpu, "iteration_wall_seconds": float(long.trace[-1, 1]) / run_iters,
            "sweep_cpu_seconds": float(np.mean(long.info["sweep_seconds"])),
            "edges_per_second": graph.n_edges / (cpu / all_threads), "load": load_average()}


def _memory(graph) -> dict:
    """The peak bytes per edge the solver adds to a process holding the graph (a forked child), beside the
    graph's own."""
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_srmp_memory_child, args=(child, graph, 2))
    proc.start()
    got = parent.recv()
    proc.join()
    if not isinstance(got, tuple):
        return {"skipped": got}
    base, peak = got
    return {"graph_bytes_per_edge": graph.bytes_per_edge(),
            "solver_peak_bytes_per_edge": (peak - base) / max(1, graph.n_edges),
            "solver_peak_bytes": peak - base, "process_peak_bytes": peak,
            "state_bytes_per_edge": 4.0}  # r, float32: the only edge-sized array SRMP keeps
