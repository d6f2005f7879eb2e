"""`slam-ogm bench --distributed`: the map across 1, 2 and 4 Dask workers against one process, on one log.

The log is the large section's (`large.large_log`: 1.7 M rays, ~87 M edges at 0.05 m); `--quick` maps the
Stage cave (120 s simulated) instead. The same fixed number of sweeps everywhere (convergence off), BP
flooding, the default model uncalibrated, one thread in every process (NUMBA_NUM_THREADS=1), so every run
does the same work. Figures of each run:

- wall and CPU seconds an iteration: the median of the trace's steps after the first; CPU is every
  worker's process time (sampled at each trace row) plus the client's;
- bytes exchanged an iteration (the shared cells' partial sums to the client and their totals back) and the
  share of a sweep's wall time outside the slowest tile's work (the exchange and the calls: an upper bound
  on the exchange's own share);
- each worker's peak RSS (`ru_maxrss` of its process, which starts with the cluster) and its RSS before the
  solve (dask and numba loaded), beside the one process's peak (a child process of its own that reads the
  log, traces the whole graph and solves it);
- the labels equal to one process's and the energy's relative difference.

The one-process run and each cluster run one after the other, never at once; every figure carries the
load average (other work shares these cores).
"""

from __future__ import annotations

import concurrent.futures
import datetime as _dt
import multiprocessing
import os
import resource
import statistics
import time
from pathlib import Path

import numpy as np

from ...distributed.solve import map_on_cluster
from ...io.recorded import read_recording
from ...mapping.config import DEFAULT_RESOLUTION, MappingConfig
from ...mapping.pipeline import build_graph
from ...mapping.solve import run_solver
from ...sim.simulator import simulate
from .common import cave_world, load_average
from .large import _commit, _per_iteration, large_log

WORKERS = (1, 2, 4)
METHOD = "bp-max"
SWEEPS = 6
ONE_THREAD = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _config(method: str, sweeps: int) -> MappingConfig:
    options = {"schedule": "flood"} if method.startswith("bp") else {}
    return MappingConfig(method=method, resolution=DEFAULT_RESOLUTION, calibrate=False, choose_model=False,
                         max_iters=sweeps, converge_tol=0.0, max_seconds=3600.0, fill_shadows=False, options=options)


def _scans(log: str | None):
    """The log's scans, or (log None) the Stage cave's 120 s."""
    if log is None:
        return simulate(cave_world(), seconds=120.0, seed=0, progress=False)
    return read_recording(log, progress=False).scans


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _one_process(log: str | None, method: str, sweeps: int) -> dict:
    """In a child process of its own (its peak RSS is its own): the whole graph traced and solved."""
    config = _config(method, sweeps)
    scans = _scans(log)
    graph = build_graph(scans, config)
    result = run_solver(graph, config)
    cpu, wall = _per_iteration(result.trace)
    return {"rays": int(graph.n_rays), "edges": int(graph.n_edges), "cpu_per_iteration": cpu,
            "wall_per_iteration": wall, "iterations": int(result.info.get("iterations", len(result.trace))),
            "energy": float(result.energy), "labels": result.labels, "peak_rss_mb": _peak_rss_mb(),
            "load": load_average()}


def _in_child(fn, *args):
    """fn(*args) in a fresh process (spawned: nothing of this one's memory), one thread."""
    saved = {k: os.environ.get(k) for k in ONE_THREAD}
    os.environ.update(ONE_THREAD)  # the child reads them at its start
    try:
        with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
            return pool.submit(fn, *args).result()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _on_cluster(scans, method: str, sweeps: int, n_workers: int, alone: dict) -> dict:
    from dask.distributed import Client, LocalCluster

    config = _config(method, sweeps)
    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      env={**os.environ, **ONE_THREAD}) as cluster, Client(cluster) as client:
        rss_before = client.run(_rss_mb)
        cpu_rows = []  # (iteration, workers' CPU s, the client's) at each trace row

        def sample(iteration, energy, bound):
            cpu_rows.append((iteration, sum(client.run(time.process_time).values()), time.process_time()))

        started = time.perf_counter()
        out = map_on_cluster(client, scans, config, callback=sample)
        wall = time.perf_counter() - started
        peaks = client.run(_peak_rss_mb)
    r = out.result
    info = r.info
    steps = [(b[1] - a[1] + b[2] - a[2]) / (b[0] - a[0]) for a, b in zip(cpu_rows[1:], cpu_rows[2:]) if b[0] > a[0]]
    outside = 1.0 - np.asarray(info["slowest_tile_seconds"]) / np.asarray(info["sweep_seconds"])
    workers = sorted(peaks)
    return {"workers": n_workers, "tiles": out.tiling.n_tiles, "row_bounds": list(out.tiling.row_bounds),
            "edges_per_tile": [s[1] for s in out.tile_sizes], "shared_cells": out.shared_cells,
            "wall_per_iteration": _per_iteration(r.trace)[1],
            "cpu_per_iteration": statistics.median(steps) if steps else float("nan"),
            "bytes_per_iteration": float(np.mean(info["exchanged_bytes"])),
            "exchange_share_median": float(np.median(outside)), "exchange_share_worst": float(outside.max()),
            "worker_peak_rss_mb": [peaks[w] for w in workers], "worker_rss_before_mb": [rss_before[w] for w in workers],
            "total_wall_seconds": wall, "iterations": int(info["iterations"]),
            "labels_equal": float(np.mean(r.labels == alone["labels"])),
            "energy_relative": abs(r.energy - alone["energy"]) / abs(alone["energy"]), "load": load_average()}


def bench_distributed(*, quick: bool = False, method: str = METHOD, sweeps: int = SWEEPS,
                      workers: tuple[int, ...] = WORKERS, folder: Path | None = None) -> dict:
    """The section `bench --distributed` writes under 'distributed' (see the module)."""
    log = None if quick else str(large_log(folder)[0])
    out = {"commit": _commit(), "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "log": log or "the Stage cave, 120 s simulated", "method": method, "sweeps": sweeps,
           "resolution": DEFAULT_RESOLUTION, "load_start": load_average()}
    alone = _in_child(_one_process, log, method, sweeps)
    print(f"one process: {alone['edges'] / 1e6:.1f} M edges, {alone['wall_per_iteration']:.2f} s an iteration, "
          f"peak {alone['peak_rss_mb']:.0f} MB (load {alone['load']})", flush=True)
    scans = _scans(log)
    out["one_process"] = {k: v for k, v in alone.items() if k != "labels"}
    out["clusters"] = []
    for n in workers:
        row = _on_cluster(scans, method, sweeps, n, alone)
        out["clusters"].append(row)
        print(f"{n} workers: {row['wall_per_iteration']:.2f} s an iteration, {row['bytes_per_iteration'] / 1e6:.2f} MB "
              f"exchanged, {100 * row['exchange_share_median']:.1f} % outside the slowest tile, peak "
              f"{max(row['worker_peak_rss_mb']):.0f} MB a worker (load {row['load']})", flush=True)
    by = {row["workers"]: row for row in out["clusters"]}
    if 1 in by and 2 in by:
        out["two_over_one_wall"] = by[2]["wall_per_iteration"] / by[1]["wall_per_iteration"]
    out["load_end"] = load_average()
    out["targets"] = {"exchange_share_2_workers": "<= 0.15", "two_over_one_wall": "<= 1",
                      "worker_peak_over_one_process_4_workers": "<= 0.40 (at >= 600 M edges)"}
    return out


def format_distributed(f: dict) -> list[str]:
    """Table rows (| figure | value | target |) of the section."""
    one = f["one_process"]
    lines = [f"| one process ({one['edges'] / 1e6:.1f} M edges, {f['method']}, {f['sweeps']} sweeps): wall / CPU s "
             f"an iteration, peak RSS | {one['wall_per_iteration']:.2f} / {one['cpu_per_iteration']:.2f} s, "
             f"{one['peak_rss_mb']:.0f} MB | |"]
    for row in f["clusters"]:
        peak = max(row["worker_peak_rss_mb"])
        lines.append(f"| {row['workers']} workers: wall / CPU s an iteration, MB exchanged an iteration, share "
                     f"outside the slowest tile (median, worst), worker peak RSS (before the solve) | "
                     f"{row['wall_per_iteration']:.2f} / {row['cpu_per_iteration']:.2f} s, "
                     f"{row['bytes_per_iteration'] / 1e6:.2f} MB, {100 * row['exchange_share_median']:.1f} % "
                     f"({100 * row['exchange_share_worst']:.1f} %), {peak:.0f} MB "
                     f"({max(row['worker_rss_before_mb']):.0f}) = {peak / one['peak_rss_mb']:.2f} of one process; "
                     f"labels equal {row['labels_equal']:.6f}, energy {row['energy_relative']:.1e} | "
                     f"<= 15 % with 2 |")
    if "two_over_one_wall" in f:
        lines.append(f"| 2 workers over 1, wall an iteration | {f['two_over_one_wall']:.2f} | <= 1 |")
    return lines
