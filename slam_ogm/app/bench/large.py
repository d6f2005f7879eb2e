"""`slam-ogm bench --large`: the default map of a 1.7 M-ray log, and the per-iteration kernels on both cores.

The log: 380 s of `simulate` on the Stage hospital section with 361 beams (4750 scans, 1.7 M rays,
~87 M ray-cell edges at 0.05 m), made once into the user's cache folder (`large_log`). Sections:

- `default_map`: wall seconds and peak RSS of `slam-ogm map LOG --poses log --out ...` (defaults
  everywhere, calibration included) in a fresh process, median of the repeats; how it stopped.
- `quality`: held-out beams within one cell (every 10th scan held out) of the default map and of
  BP-max run for 60 s with convergence off (the target: within 0.01).
- `kernels`: per iteration of BP-max, BP-sum and DD, the ISM pass and the tracing, on 1 thread
  and on all (numba.set_num_threads), as edges (cells) per second of CPU time per thread: CPU
  time survives a shared machine better than wall time. The energies must be equal on any
  thread count. The model is the one the default map calibrated (read from its record).
- `srmp`: SRMP's sweep against its whole iteration at 1 and all threads, a 24-iteration run's mean
  iteration (its decodings as a run has them), and its bytes per edge, on this log's graph;
  `srmp_cave`: the same on the Stage cave (120 s simulated, 0.05 m), and its first iteration in a
  warm process and in a cold one (`bench.bench_srmp`).
- `cold_start`: the default map in a fresh process with an empty numba cache (a fresh install)
  against a warm one.

Every figure carries the load average beside it; the section carries the commit and the date.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np

from ...core.errors import UserError
from ...core.grid import GridSpec
from ...core.workspace import Workspace
from ...graph.tracing import trace_rays
from ...io.carmen.writer import write_carmen
from ...io.jsonfile import write_json
from ...io.recorded import read_recording
from ...mapping.config import DEFAULT_RESOLUTION, MappingConfig
from ...mapping.pipeline import build_graph
from ...mapping.record import load_map_record
from ...sim.simulator import LaserConfig, simulate
from ...sim.worlds import load_world, stage_world_path
from ...solvers import DEFAULT_METHOD, get_method
from ...solvers.base import Stop
from ...solvers.ism import ism_logodds
from ..evaluate import evaluate_map
from .bandwidth import read_bandwidth, share_of_bandwidth
from .cold_start import bench_cold_start
from .common import cave_world, load_average
from .srmp import bench_srmp

LOG_NAME = "hospital-380s-361.log.gz"
SIM = {"world": "hospital_section", "seconds": 380.0, "beams": 361, "seed": 0}
RESOLUTION = DEFAULT_RESOLUTION
HOLD_OUT = 10
QUALITY_SECONDS = 60.0
KERNEL_ITERS = {"bp-max": 4, "bp-sum": 4, "dd": 4}


def cache_folder() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "slam_ogm" / "bench"


def large_log(folder: Path | None = None) -> tuple[Path, float | None]:
    """(path of the large log, seconds it took to simulate it now, or None if it was there)."""

    folder = cache_folder() if folder is None else Path(folder)
    path = folder / LOG_NAME
    if path.exists():
        return path, None
    folder.mkdir(parents=True, exist_ok=True)
    print(f"simulating {path} ({SIM['seconds']:g} s on the hospital section, {SIM['beams']} beams) ...", flush=True)
    start = time.perf_counter()
    world_path = stage_world_path("hospital_section")
    if world_path is None:
        raise UserError("bench --large simulates the Stage hospital section: stage/hospital_section.png was not "
                        "found under the data root (see slam_ogm.io.locate)")
    world = load_world(str(world_path))
    scans = simulate(world, seconds=SIM["seconds"], seed=SIM["seed"], laser=LaserConfig(n_beams=SIM["beams"]),
                     progress=False)
    write_carmen(path, scans)  # atomic: a stopped run leaves no half log
    return path, time.perf_counter() - start


def _run_map(args: list[str], env: dict | None = None) -> dict:
    """One `slam-ogm map` in a fresh process: wall seconds, its own peak RSS (MB), its output."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "slam_ogm", "map", *args], stdout=out, stderr=err, env=env)
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage (RUSAGE_CHILDREN is a max over all)
        proc.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - start
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if proc.returncode != 0:
        raise RuntimeError(f"slam-ogm map {' '.join(args)} failed ({proc.returncode}): {stderr.strip()[-500:]}")
    return {"wall_seconds": wall, "peak_rss_mb": usage.ru_maxrss / 1024, "stdout": stdout}


def _summary_line(stdout: str) -> str:
    lines = [line for line in stdout.splitlines() if " edges, " in line]
    return lines[-1] if lines else ""


def bench_default_map(log: Path, repeats: int) -> tuple[dict, Path]:
    """The default map, `repeats` times in fresh processes (the numba cache warm: one run first)."""
    keep = Path(tempfile.mkdtemp(prefix="slam_ogm_large_"))
    _run_map([str(log), "--poses", "log", "--out", str(keep / "first")])  # warms the cache
    runs = []
    for k in range(repeats):
        load = load_average()
        r = _run_map([str(log), "--poses", "log", "--out", str(keep / f"run{k}")])
        runs.append({"wall_seconds": r["wall_seconds"], "peak_rss_mb": r["peak_rss_mb"], "load": load,
                     "summary": _summary_line(r["stdout"])})
    wall = statistics.median(r["wall_seconds"] for r in runs)
    peak = statistics.median(r["peak_rss_mb"] for r in runs)
    print(f"default map: {wall:.1f} s wall, {peak:.0f} MB peak (median of {repeats}; load {load_average()})",
          flush=True)
    return {"command": f"slam-ogm map {log} --poses log --out PREFIX", "runs": runs, "wall_seconds_median": wall,
            "peak_rss_mb_median": peak, "target": "<= 20 s wall, <= 2048 MB"}, keep / "first"


def bench_quality(log: Path, folder: Path) -> dict:
    """Held-out beams within one cell: the default map against BP-max after 60 s (convergence off)."""

    scans = read_recording(log).scans
    out = {"hold_out": HOLD_OUT, "load_before": load_average()}
    for name, extra in (("default", []), ("bp_max_60s", ["--method", "bp-max", "--seconds", f"{QUALITY_SECONDS:g}",
                                                         "--converge", "0"])):
        prefix = folder / f"quality_{name}"
        r = _run_map([str(log), "--poses", "log", "--hold-out", str(HOLD_OUT), *extra, "--out", str(prefix)])
        figures = evaluate_map(Path(f"{prefix}.yaml"), scans, hold_out=HOLD_OUT)
        out[name] = {"within1": figures["within1"], "within2": figures["within2"],
                     "wall_seconds": r["wall_seconds"], "summary": _summary_line(r["stdout"])}
    out["within1_difference"] = out["default"]["within1"] - out["bp_max_60s"]["within1"]
    out["target"] = "default within 0.01 of BP-max after 60 s"
    out["load_after"] = load_average()
    return out


def _per_iteration(trace: np.ndarray) -> tuple[float, float]:
    """Median CPU and wall seconds between trace rows after the first (set-up excluded)."""
    cpu = np.diff(trace[:, 0])[1:]
    wall = np.diff(trace[:, 1])[1:]
    if cpu.size == 0:
        return float(trace[-1, 0]), float(trace[-1, 1])
    return float(np.median(cpu)), float(np.median(wall))


def _timed(fn, repeats: int) -> tuple[float, float, object]:
    """(median CPU s, median wall s, last result) of fn() over `repeats` calls."""
    cpu, wall, out = [], [], None
    for _ in range(repeats):
        c, w = time.process_time(), time.perf_counter()
        out = fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(cpu), statistics.median(wall), out


def bench_kernels(scans, graph, model, repeats: int = 3) -> dict:
    """Per-iteration edges / s of each solver, the ISM and the tracing, on 1 thread and on all."""


    all_threads = numba.config.NUMBA_NUM_THREADS
    edges = graph.n_edges
    out: dict = {"edges": edges, "rays": graph.n_rays, "threads": all_threads,
                 "measure": "edges / (CPU seconds / threads): edges per second with every thread on a core of its own",
                 "bandwidth": read_bandwidth()}
    bw = out["bandwidth"]["bytes_per_second"]
    reach = float(graph.ray_range.max())
    for n in sorted({1, all_threads}):
        numba.set_num_threads(n)
        row: dict = {"load_before": load_average()}
        # in fresh memory, then in memory used again (an online mapper's workspace): in a VM memory left
        # free for a second or two costs ~4 ms a MB to touch again, which the fresh-memory figure pays
        # unevenly from run to run
        for key, workspace in (("trace", None), ("trace_reused_memory", Workspace())):
            def trace():
                return trace_rays(scans, graph.grid, usable_range=reach, min_chord=0.5, workspace=workspace)

            trace()  # compiled, memory touched
            cpu, wall, traced = _timed(trace, repeats)
            row[key] = {"cpu_seconds": cpu, "wall_seconds": wall, "cells_per_second": edges / (cpu / n),
                        "same_graph": bool(np.array_equal(traced.ray_cells, graph.ray_cells))}
            del traced
        del workspace
        ism_logodds(graph)
        cpu, wall, lo = _timed(lambda: ism_logodds(graph), repeats)
        row["ism"] = {"cpu_seconds": cpu, "wall_seconds": wall, "edges_per_second": edges / (cpu / n),
                      "logodds_sum": float(np.sum(lo, dtype=np.float64))}
        for method, iters in KERNEL_ITERS.items():
            config = MappingConfig(method=method, model=model, resolution=graph.grid.resolution)
            options = config.solver_options()
            if hasattr(options, "schedule"):  # a kernel's rate: every edge each sweep, from cold messages (BP-max's
                # default residual sweeps after a sample start update a fraction of them: its iterations looked
                # three times faster than its kernel is)
                options = dataclasses.replace(options, schedule="flood", start="cold")
            solver = get_method(method)
            solver.solve(graph, model, options, Stop(max_iters=1, converge_tol=0.0))  # compiled
            r = solver.solve(graph, model, options, Stop(max_iters=iters, converge_tol=0.0))
            cpu, wall = _per_iteration(r.trace)
            row[method] = {"cpu_seconds_per_iteration": cpu, "wall_seconds_per_iteration": wall,
                           "edges_per_second": edges / (cpu / n), "iterations": iters, "energy": r.energy,
                           "bound": r.bound}
        row["load_after"] = load_average()
        for v in row.values():  # each kernel against the probe's one word an edge, per core
            if isinstance(v, dict):
                v["share_of_bandwidth"] = share_of_bandwidth(v.get("edges_per_second", v.get("cells_per_second")), bw)
        out[f"{n}_thread" + ("s" if n > 1 else "")] = row
        print(f"kernels on {n} thread(s): " + ", ".join(
            f"{k} {v.get('edges_per_second', v.get('cells_per_second', 0)) / 1e6:.0f} M/s"
            for k, v in row.items() if isinstance(v, dict)) + f" (load {row['load_after']})", flush=True)
    numba.set_num_threads(all_threads)
    rows = [v for k, v in out.items() if k.endswith(("_thread", "_threads"))]
    if len(rows) == 2:
        one, many = rows
        out["same_numbers_on_any_thread_count"] = all(
            one[m]["energy"] == many[m]["energy"] and (one[m]["bound"] == many[m]["bound"] or
                                                       (math.isnan(one[m]["bound"]) and math.isnan(many[m]["bound"])))
            for m in KERNEL_ITERS) and one["ism"]["logodds_sum"] == many["ism"]["logodds_sum"] \
            and all(row[k]["same_graph"] for row in (one, many) for k in ("trace", "trace_reused_memory"))
    out["target"] = "every solver iteration >= 150 M edges / s with both cores; tracing >= 300 M cells / s"
    return out


def _commit() -> str:
    root = Path(__file__).resolve().parents[2]
    try:
        return subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _cave_graph():
    """The Stage cave's graph as `slam-ogm bench` builds it: 120 s simulated, 0.05 m cells."""

    scans = simulate(cave_world(), seconds=120.0, seed=0)
    return trace_rays(scans, GridSpec.from_scans(scans, RESOLUTION))


def bench_large(*, repeats: int = 5, folder: Path | None = None, cold_start: bool = True,
                quality: bool = True) -> dict:
    """Every section above, in this order, into one dict (what `bench --large` writes under 'large_log')."""

    out: dict = {"commit": _commit(), "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                 "load_start": load_average(), "repeats": repeats}
    log, made = large_log(folder)
    out["log"] = {"path": str(log), **SIM, "simulated_now_seconds": made}
    out["default_map"], first = bench_default_map(log, repeats)
    record = load_map_record(Path(f"{first}.yaml"))
    scans = read_recording(log).scans
    graph = build_graph(scans, record.config)
    out["kernels"] = bench_kernels(scans, graph, record.model, repeats=min(repeats, 3))
    out["srmp"] = bench_srmp(graph, repeats=min(repeats, 3), cold=False)
    del graph
    out["srmp_cave"] = bench_srmp(_cave_graph(), repeats=repeats, cold=True)
    if quality:
        out["quality"] = bench_quality(log, first.parent)
    if cold_start:
        out["cold_start"] = {**bench_cold_start(log, DEFAULT_METHOD, repeats=max(1, min(repeats, 3))), "target": "<= 2"}
    out["load_end"] = load_average()
    return out


def format_large(f: dict) -> list[str]:
    """Table rows (| figure | value | target |) of the large-log section."""
    lines = []
    d = f.get("default_map")
    if d:
        lines.append(f"| default map of {Path(f['log']['path']).name}: wall / peak RSS (median of {len(d['runs'])}) | "
                     f"{d['wall_seconds_median']:.1f} s / {d['peak_rss_mb_median']:.0f} MB | <= 20 s / 2048 MB |")
    k = f.get("kernels", {})
    for key, row in k.items():
        if not key.endswith(("_thread", "_threads")):
            continue
        parts = [f"trace {row['trace']['cells_per_second'] / 1e6:.0f}"]
        if "trace_reused_memory" in row:
            parts[0] += f" (in memory used again {row['trace_reused_memory']['cells_per_second'] / 1e6:.0f})"
        parts += [f"ism {row['ism']['edges_per_second'] / 1e6:.0f}"]
        parts += [f"{m} {row[m]['edges_per_second'] / 1e6:.0f}" for m in KERNEL_ITERS]
        lines.append(f"| {key.replace('_', ' ')}: M edges / s per CPU s a thread (load {row['load_after']}) | "
                     f"{', '.join(parts)} | >= 150 (solvers), 300 (trace), both cores |")
        if "share_of_bandwidth" in row["ism"]:
            shares = [f"ism {row['ism']['share_of_bandwidth']:.2f}"] + [
                f"{m} {row[m]['share_of_bandwidth']:.2f}" for m in KERNEL_ITERS]
            lines.append(f"| {key.replace('_', ' ')}: share of one word an edge at "
                         f"{k['bandwidth']['bytes_per_second'] / 1e9:.1f} GB/s a core | {', '.join(shares)} | "
                         f">= 0.5 (ism), 0.25 (bp-max, dd) |")
    if "same_numbers_on_any_thread_count" in k:
        lines.append(f"| same energies on 1 and all threads | {k['same_numbers_on_any_thread_count']} | True |")
    q = f.get("quality")
    if q:
        lines.append(f"| held-out within 1 cell: default / BP-max 60 s | {q['default']['within1']:.4f} / "
                     f"{q['bp_max_60s']['within1']:.4f} | within 0.01 |")
    for key, what in (("srmp", "SRMP on this log"), ("srmp_cave", "SRMP on the Stage cave")):
        sr = f.get(key)
        if not sr:
            continue
        for threads in ("1_thread", "2_threads"):
            if threads in sr:
                t = sr[threads]
                lines.append(f"| {what}, {threads.replace('_', ' ')}: sweep / iteration CPU s, iteration over sweep "
                             f"(load {t['load']}) | {t['sweep_cpu_seconds']:.2f} / {t['iteration_cpu_seconds']:.2f}, "
                             f"{t['iteration_over_sweep_cpu']:.2f} | iteration near its sweep |")
        if "run" in sr:
            run = sr["run"]
            lines.append(f"| {what}: a run of {run['iterations']} iterations ({run['decoded']} decoded) on "
                         f"{run['threads']} threads: CPU s an iteration, M edges / s per CPU s a thread (load "
                         f"{run['load']}) | {run['iteration_cpu_seconds']:.2f}, "
                         f"{run['edges_per_second'] / 1e6:.0f} | >= 150 |")
        if "first_iteration_warm" in sr and key == "srmp_cave":
            w = sr["first_iteration_warm"]
            cold = sr.get("first_iteration_cold", {})
            lines.append(f"| {what} ({sr['edges'] / 1e6:.1f} M edges): first iteration CPU s warm / cold | "
                         f"{w['cpu_seconds']:.2f} / {cold.get('cpu_seconds', math.nan):.2f} | <= 1.0 / 3 |")
        if "memory" in sr and "solver_peak_bytes_per_edge" in sr["memory"]:
            lines.append(f"| {what}: solver peak bytes per edge (graph's own) | "
                         f"{sr['memory']['solver_peak_bytes_per_edge']:.1f} ({sr['memory']['graph_bytes_per_edge']:.1f})"
                         f" | 600 M edges within 16 GB |")
    c = f.get("cold_start")
    if c:
        lines.append(f"| default map cold / warm numba cache (wall) | {c['cold_wall_seconds']:.1f} / "
                     f"{c['warm_wall_seconds']:.1f} s = {c['cold_over_warm_wall']:.2f} x | <= 2 x |")
        if "after_warmup_wall_seconds" in c:
            lines.append(f"| default map after `slam-ogm warmup` / warm (wall; the warm-up's own) | "
                         f"{c['after_warmup_over_warm_wall']:.2f} x ({c['warmup_wall_seconds']:.1f} s, "
                         f"{c['warmup_cpu_seconds']:.1f} CPU s) | <= 1.5 x |")
    return lines


def merge_into(path: Path, section: dict, key: str = "large_log") -> None:
    """Write `section` under `key` of the JSON file at `path`, keeping its other keys."""

    figures = {}
    if Path(path).exists():
        try:
            figures = json.loads(Path(path).read_text())
        except ValueError:
            figures = {}
    figures[key] = section
    write_json(path, figures)
