"""`slam-ogm bench`: speed and memory figures on the cave world (medians of repeated runs).

Compile time is kept out of every figure: each kernel runs once on the real data before timing.
Solvers run in forked child processes so each one's peak memory is its own.
"""

from __future__ import annotations

import numba

from ...core.grid import GridSpec
from ...mapping.config import DEFAULT_RESOLUTION
from ...sim.simulator import simulate
from .bandwidth import PROBE_BYTES, QUICK_PROBE_BYTES, read_bandwidth, share_of_bandwidth
from .common import cave_world
from .online import bench_online, format_online
from .poses import bench_pose_graph_scale, bench_poses
from .reading import bench_bag_reading
from .solvers import bench_solvers, bench_threads
from .srmp import bench_warm_start
from .tracing import bench_octomap, bench_tracing

# ----------------------------------------------------------------------------------------------
# SRMP: first iteration warm and cold, sweep against iteration at 1 and 2 threads,
# memory per edge
# ----------------------------------------------------------------------------------------------


def run_bench(*, repeats: int = 5, quick: bool = False, solvers: bool = True, budget: float = 30.0,
              poses: bool = True, bags: bool = True, online: bool = True, online_method: str | None = None) -> dict:

    world = cave_world()
    seconds = 30.0 if quick else 120.0
    repeats = min(repeats, 3) if quick else repeats
    scans = simulate(world, seconds=seconds, seed=0)
    grid = GridSpec.from_scans(scans, DEFAULT_RESOLUTION)
    print(f"cave world ({world.name}), {seconds:g} s simulated: {scans.n_scans} scans, {scans.n_rays} rays, "
          f"grid {grid.nx} x {grid.ny} at {DEFAULT_RESOLUTION:g} m; medians of {repeats} runs")
    figures = {"world": world.name, "sim_seconds": seconds, "repeats": repeats}
    figures["bandwidth"] = read_bandwidth(QUICK_PROBE_BYTES if quick else PROBE_BYTES)
    figures["tracing"], graph = bench_tracing(scans, grid, repeats)
    figures["threads"] = bench_threads(scans, graph, repeats)
    figures["octomap"] = bench_octomap(scans, DEFAULT_RESOLUTION, 1 if quick else min(3, repeats))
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
        figures["online"] = bench_online(quick=quick, method=online_method, budget=budget)
    add_bandwidth_shares(figures)
    print(format_bench(figures))
    return figures


def add_bandwidth_shares(figures: dict) -> None:
    """Each kernel's edges per second per core as a share of the probe's one-word-per-edge rate
    (`share_of_bandwidth`), beside the absolute figure: the ISM pass (its wall rate over the threads), DD's
    and BP-max's iterations on each thread count (wall, over that count), and every solver's iteration (its
    rate per CPU second)."""
    bw = figures.get("bandwidth", {}).get("bytes_per_second")
    if not bw:
        return
    t = figures.get("tracing", {})
    if "ray_cells_per_second_ism" in t:  # a wall-clock rate on every thread: per core, shared out
        t["ism_share_of_bandwidth"] = share_of_bandwidth(t["ray_cells_per_second_ism"] / numba.get_num_threads(), bw)
    for key, row in figures.get("threads", {}).items():
        if isinstance(row, dict) and key.endswith(("_thread", "_threads")):
            n = int(key.split("_")[0])
            for method in ("dd", "bp-max"):
                if f"{method}_edges_per_second" in row:
                    row[f"{method}_share_of_bandwidth"] = share_of_bandwidth(row[f"{method}_edges_per_second"] / n, bw)
    for r in figures.get("solvers", {}).values():
        if "edges_per_second_per_iteration" in r:
            r["share_of_bandwidth"] = share_of_bandwidth(r["edges_per_second_per_iteration"], bw)


def format_bench(f: dict) -> str:
    t = f["tracing"]
    lines = ["| figure | value | target |", "|---|---|---|"]
    bw = f.get("bandwidth")
    if bw:
        lines.append(f"| streaming read bandwidth, one core ({bw['probe_bytes'] / 2**30:.2g} GiB numba sum) | "
                     f"{bw['bytes_per_second'] / 1e9:.1f} GB/s = {bw['bytes_per_second'] / 8e6:.0f} M words/s | |")
    if "ism_share_of_bandwidth" in t:
        lines.append(f"| ISM pass: share of one word an edge at that rate | {t['ism_share_of_bandwidth']:.2f} | >= 0.5 |")
    lines += [
             f"| rays traced / s | {t['rays_per_second_trace'] / 1e6:.2f} M | |",
             f"| ray-cells / s, tracing | {t['ray_cells_per_second_trace'] / 1e6:.0f} M | |",
             f"| ray-cells / s, ISM update | {t['ray_cells_per_second_ism'] / 1e6:.0f} M | |",
             f"| ray-cells / s, tracing + ISM | {t['ray_cells_per_second_trace_plus_ism'] / 1e6:.0f} M | >= 100 M |",
             f"| CSR bytes / edge (all arrays, transpose included) | {t['bytes_per_edge']:.2f} | <= 12 |"]
    th = f.get("threads", {})
    for key, row in th.items():
        if isinstance(row, dict) and key.endswith(("_thread", "_threads")):
            lines.append(f"| {key.replace('_', ' ')}: tracing / DD / BP-max M edges per s (wall) | "
                         f"{row['ray_cells_per_second_trace'] / 1e6:.0f} / {row['dd_edges_per_second'] / 1e6:.0f} / "
                         f"{row['bp-max_edges_per_second'] / 1e6:.0f} | >= 300 / 150 / 150 (both cores) |")
            if "dd_share_of_bandwidth" in row:
                lines.append(f"| {key.replace('_', ' ')}: DD / BP-max per core, share of one word an edge | "
                             f"{row['dd_share_of_bandwidth']:.2f} / {row['bp-max_share_of_bandwidth']:.2f} | >= 0.25 |")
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
        share = f" ({r['share_of_bandwidth']:.2f} of one word an edge)" if "share_of_bandwidth" in r else ""
        lines.append(f"| {m}: edges / s per iteration | {r['edges_per_second_per_iteration'] / 1e6:.0f} M{share} | "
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
        lines += format_online(f["online"])
    return "\n".join(lines)


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.2f}"
