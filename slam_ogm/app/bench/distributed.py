"""`slam-ogm bench --distributed`: the map across 1, 2 and 4 Dask workers against one process, on one log.

The log is the large section's (`large.large_log`: 1.7 M rays, ~87 M edges at 0.05 m); `--quick` maps the
Stage cave (120 s simulated) instead, `--distributed-log` a log of the user's (at `--distributed-resolution`,
on `--distributed-workers`, for `--distributed-sweeps`: issue 27's scale run). The same fixed number of sweeps
everywhere (convergence off), BP flooding from cold messages, the default model uncalibrated, one thread in
every process (NUMBA_NUM_THREADS=1), so every run does the same work. Figures of each run:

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
from ...mapping.pipeline import build_graph, grid_for
from ...mapping.solve import run_solver
from ...model.tables import tables_pay_for
from ...sim.simulator import simulate
from .common import cave_world, load_average
from .large import _commit, _per_iteration, large_log

WORKERS = (1, 2, 4)
METHOD = "bp-max"
SWEEPS = 6
ONE_THREAD = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


ONE_PROCESS = ("run", "fit")  # how the one-process peak is had: measured, or fitted at smaller shares
FIT_SHARES = (1 / 8, 1 / 4, 1 / 2)  # of the scans (the first ones), for one_process="fit"


def _config(method: str, sweeps: int, resolution: float) -> MappingConfig:
    # cold messages in one process too (BP-max's default there is a sample map's first guess): the same work
    options = {"schedule": "flood", "start": "cold"} if method.startswith("bp") else {}
    return MappingConfig(method=method, resolution=resolution, calibrate=False, choose_model=False,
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


def _one_process(log: str | None, method: str, sweeps: int, resolution: float, share: float = 1.0) -> dict:
    """In a child process of its own (its peak RSS is its own): the whole graph traced and solved; `share` < 1:
    the graph of the first `share` of the scans, on the whole log's grid (for `fitted_peak`)."""
    config = _config(method, sweeps, resolution)
    scans = _scans(log)
    grid = grid_for(scans, config)
    if share < 1.0:
        scans = scans.subset(slice(0, max(1, round(share * scans.n_scans))))
    started = time.perf_counter()
    graph = build_graph(scans, config, grid=grid)
    traced = time.perf_counter() - started
    result = run_solver(graph, config)
    cpu, wall = _per_iteration(result.trace)
    return {"share": share, "rays": int(graph.n_rays), "edges": int(graph.n_edges),
            "tables": tables_pay_for(graph.n_rays, graph.n_edges, config.model), "trace_seconds": traced,
            "cpu_per_iteration": cpu, "wall_per_iteration": wall,
            "iterations": int(result.info.get("iterations", len(result.trace))), "energy": float(result.energy),
            "labels": result.labels, "peak_rss_mb": _peak_rss_mb(), "load": load_average()}


def fitted_peak(points: list[dict], edges: int, rays: int, tables: bool) -> dict:
    """The one-process peak (MB) of a graph of `edges` and `rays` estimated from smaller graphs' measured peaks
    (`points`: _one_process rows): a least-squares line peak = a + b * edges. A graph holds its ray energies
    (`model.tables`, 4 bytes an edge and a ray) only within a size, so a point's tables are taken out of its
    peak before the fit and the whole graph's put back if it has them."""
    if len(points) < 2 or len({p["edges"] for p in points}) < 2:
        raise ValueError("a line needs the peaks of two graphs of different sizes")
    x = np.array([p["edges"] for p in points], dtype=np.float64)
    y = np.array([p["peak_rss_mb"] - (_tables_mb(p["edges"], p["rays"]) if p["tables"] else 0.0) for p in points])
    b, a = np.polyfit(x, y, 1)
    residual = y - (a + b * x)
    return {"intercept_mb": float(a), "mb_per_m_edges": float(b * 1e6),
            "worst_residual_mb": float(np.abs(residual).max()),
            "peak_rss_mb": float(a + b * edges + (_tables_mb(edges, rays) if tables else 0.0))}


def _tables_mb(edges: int, rays: int) -> float:
    return 4 * (edges + rays) / 2**20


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


def _on_cluster(scans, method: str, sweeps: int, resolution: float, n_workers: int, alone: dict | None) -> dict:
    """`map_on_cluster` on a LocalCluster of n_workers; `alone`: the one-process run to compare labels with (None:
    none was made)."""
    from dask.distributed import Client, LocalCluster

    config = _config(method, sweeps, resolution)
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
    compared = {} if alone is None else {
        "labels_equal": float(np.mean(r.labels == alone["labels"])),
        "energy_relative": abs(r.energy - alone["energy"]) / abs(alone["energy"])}
    return {"workers": n_workers, "tiles": out.tiling.n_tiles, "row_bounds": list(out.tiling.row_bounds),
            "rays": out.n_rays, "edges": out.n_edges, "cells": int(r.labels.size), "energy": float(r.energy),
            "edges_per_tile": [s[1] for s in out.tile_sizes], "shared_cells": out.shared_cells,
            "wall_per_iteration": _per_iteration(r.trace)[1],
            "cpu_per_iteration": statistics.median(steps) if steps else float("nan"),
            "bytes_per_iteration": float(np.mean(info["exchanged_bytes"])),
            "exchange_share_median": float(np.median(outside)), "exchange_share_worst": float(outside.max()),
            "worker_peak_rss_mb": [peaks[w] for w in workers], "worker_rss_before_mb": [rss_before[w] for w in workers],
            "total_wall_seconds": wall, "iterations": int(info["iterations"]), **compared, "load": load_average()}


def bench_distributed(*, quick: bool = False, log: str | Path | None = None, resolution: float = DEFAULT_RESOLUTION,
                      method: str = METHOD, sweeps: int = SWEEPS, workers: tuple[int, ...] = WORKERS,
                      one_process: str = "run", folder: Path | None = None) -> dict:
    """The section `bench --distributed` writes under 'distributed' (see the module); `log`: that log rather than
    the large section's (or, quick, the cave's); `one_process`: "run" measures the one process's peak, "fit"
    estimates it (`fitted_peak`) where the whole graph would not fit in memory."""
    if one_process not in ONE_PROCESS:
        raise ValueError(f"one_process must be one of {ONE_PROCESS}, got {one_process!r}")
    if log is None and not quick:
        log = large_log(folder)[0]
    log = None if log is None else str(log)
    out = {"commit": _commit(), "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
           "log": log or "the Stage cave, 120 s simulated", "method": method, "sweeps": sweeps,
           "resolution": resolution, "one_process_peak": "measured" if one_process == "run" else "fitted",
           "load_start": load_average()}
    alone = None
    if one_process == "run":
        alone = _in_child(_one_process, log, method, sweeps, resolution)
        print(f"one process: {alone['edges'] / 1e6:.1f} M edges, {alone['wall_per_iteration']:.2f} s an iteration, "
              f"peak {alone['peak_rss_mb']:.0f} MB (load {alone['load']})", flush=True)
        out["one_process"] = {k: v for k, v in alone.items() if k != "labels"}
    scans = _scans(log)
    out["clusters"] = []
    for n in workers:
        row = _on_cluster(scans, method, sweeps, resolution, n, alone)
        out["clusters"].append(row)
        print(f"{n} workers: {row['edges'] / 1e6:.1f} M edges, {row['wall_per_iteration']:.2f} s an iteration, "
              f"{row['bytes_per_iteration'] / 1e6:.2f} MB exchanged, {100 * row['exchange_share_median']:.1f} % "
              f"outside the slowest tile, peak {max(row['worker_peak_rss_mb']):.0f} MB a worker (load {row['load']})",
              flush=True)
    del scans
    if one_process == "fit":
        points = []
        for share in FIT_SHARES:
            point = _in_child(_one_process, log, method, sweeps, resolution, share)
            points.append({k: v for k, v in point.items() if k != "labels"})
            print(f"one process, the first {share:g} of the scans: {point['edges'] / 1e6:.1f} M edges, peak "
                  f"{point['peak_rss_mb']:.0f} MB (load {point['load']})", flush=True)
        whole = out["clusters"][0]
        fit = fitted_peak(points, whole["edges"], whole["rays"],
                          tables_pay_for(whole["rays"], whole["edges"], _config(method, sweeps, resolution).model))
        out["one_process"] = {"edges": whole["edges"], "rays": whole["rays"], "peak_rss_mb": fit["peak_rss_mb"],
                              "fit": fit, "points": points}
        print(f"one process, fitted: {fit['peak_rss_mb']:.0f} MB at {whole['edges'] / 1e6:.1f} M edges "
              f"({fit['mb_per_m_edges']:.1f} MB a million edges, worst residual {fit['worst_residual_mb']:.0f} MB)",
              flush=True)
    for row in out["clusters"]:
        row["worker_peak_over_one_process"] = max(row["worker_peak_rss_mb"]) / out["one_process"]["peak_rss_mb"]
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
    if "fit" in one:
        fit = one["fit"]
        points = ", ".join(f"{p['edges'] / 1e6:.0f} M: {p['peak_rss_mb']:.0f}" for p in one["points"])
        shares = ", ".join(f"{p['share']:g}" for p in one["points"])
        lines = [f"| one process ({one['edges'] / 1e6:.1f} M edges, {f['method']}, {f['sweeps']} sweeps): peak RSS "
                 f"fitted to the first {shares} of the scans ({points} MB) | {one['peak_rss_mb']:.0f} MB "
                 f"({fit['intercept_mb']:.0f} + {fit['mb_per_m_edges']:.1f} a million edges) | |"]
    else:
        lines = [f"| one process ({one['edges'] / 1e6:.1f} M edges, {f['method']}, {f['sweeps']} sweeps): wall / CPU "
                 f"s an iteration, peak RSS | {one['wall_per_iteration']:.2f} / {one['cpu_per_iteration']:.2f} s, "
                 f"{one['peak_rss_mb']:.0f} MB | |"]
    for row in f["clusters"]:
        peak = max(row["worker_peak_rss_mb"])
        compared = ("" if "labels_equal" not in row else
                    f"; labels equal {row['labels_equal']:.6f}, energy {row['energy_relative']:.1e}")
        lines.append(f"| {row['workers']} workers: wall / CPU s an iteration, MB exchanged an iteration, share "
                     f"outside the slowest tile (median, worst), worker peak RSS (before the solve) | "
                     f"{row['wall_per_iteration']:.2f} / {row['cpu_per_iteration']:.2f} s, "
                     f"{row['bytes_per_iteration'] / 1e6:.2f} MB, {100 * row['exchange_share_median']:.1f} % "
                     f"({100 * row['exchange_share_worst']:.1f} %), {peak:.0f} MB "
                     f"({max(row['worker_rss_before_mb']):.0f}) = {peak / one['peak_rss_mb']:.2f} of one process"
                     f"{compared} | <= 15 % with 2; peak <= 0.40 of one process with 4 |")
    if "two_over_one_wall" in f:
        lines.append(f"| 2 workers over 1, wall an iteration | {f['two_over_one_wall']:.2f} | <= 1 |")
    return lines
