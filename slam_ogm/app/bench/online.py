"""The online benchmark (`slam-ogm bench --online-only`, or a section of the full `bench`).

On one log (the simulated cave with its drifting odometry; intel-corrected with seeded synthetic
odometry noise when the data is there) it runs, in this process, with the same method and budget:

- the offline `slam-ogm run` (batch poses, then the maps), for its CPU seconds;
- the online run (`slam-ogm run --online`, an update every 10 key scans): per-update CPU seconds,
  median and 95th percentile, and the whole run's CPU seconds over the offline run's;
- at up to three updates whose re-trace moved >= 30 % of the scans (a loop closure), spread over
  the run (a quarter of the log apart), a cold rebuild on the same poses (trace every scan, solve from scratch with the full budget): the update's CPU over
  the rebuild's, and the F1 of both maps against the ground truth (simulations);
- after the last update (solved from scratch on the spliced graph, as `run --online` ends), an
  offline map traced afresh from the same final poses on the same grid (same method and budget):
  occupied-class F1 between it and the online map, i.e. what the graph upkeep (splices, scans
  left within the re-trace tolerance) changes.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from numba import njit

from ...eval.map_metrics import map_metrics
from ...graph.tracing import trace_rays
from ...io.carmen.reader import read_carmen
from ...mapping.config import DEFAULT_RESOLUTION
from ...mapping.online import online_config
from ...mapping.solve import run_solver
from ...sim.simulator import simulate
from ...solvers import DEFAULT_METHOD
from ..online_run import online_scan_to_map
from ..scan_to_map import scan_to_map
from .common import cave_world, load_average, shared_data

CLOSURE_SHARE = 0.30     # an update re-tracing at least this share of the scans counts as a loop closure
MAX_COLD_REBUILDS = 3    # cold rebuilds measured per log (each costs a full budget)
# runs of each cold rebuild, the median's CPU taken: one run's CPU moved by 1.4x between two benches of the same
# closure (2.9 and 4.1 CPU s, the 5-minute cave), more than the update's share of it can be judged by
COLD_REPEATS = 3


def occupied_f1(a: np.ndarray, b: np.ndarray, observed: np.ndarray) -> float:
    """Occupied-class F1 of labels `a` against labels `b` over the observed cells."""
    return float(map_metrics(a, b, observed)["f1"])


@njit(cache=True)
def _seen(ray_ptr, ray_cells, labels, seen):
    for f in range(ray_ptr.shape[0] - 1):
        for e in range(ray_ptr[f], ray_ptr[f + 1]):
            seen[ray_cells[e]] = True
            if labels[ray_cells[e]] != 0:
                break


def seen_cells(graph, labels: np.ndarray) -> np.ndarray:
    """(N,) bool: cells some ray reaches up to and including its first occupied cell under `labels`.

    The forward-model energy depends on no other cell (PCSM, GSM: a ray's cost is fixed by its
    first occupied cell), so a solver labels the others arbitrarily, e.g. inside thick walls.
    """
    seen = np.zeros(graph.n_cells, dtype=np.bool_)
    _seen(graph.ray_ptr, graph.ray_cells, np.ascontiguousarray(labels, dtype=np.uint8), seen)
    return seen


def f1_where_seen(graph, a: np.ndarray, b: np.ndarray) -> float:
    """Occupied F1 of `a` against `b` over the cells both labellings let the energy see."""
    return occupied_f1(a, b, seen_cells(graph, a) & seen_cells(graph, b))


HOLD_OUT = 10  # without ground truth, every 10th scan is kept out of the maps and predicted by them


def bench_online_log(scans, *, method: str, budget: float, resolution: float, update_every: int = 10,
                     truth_world=None, seed: int = 0) -> dict:
    """The online figures of one log (see the module docstring). Without `truth_world`, maps are
    scored by held-out scan prediction (every HOLD_OUT-th scan out of the online maps)."""
    # `slam-ogm run`'s settings (offline and online alike), with this log's method, cells, budget and seed
    config = online_config(method=method, resolution=resolution, max_seconds=budget, seed=seed)
    hold_out = 0 if truth_world is not None else HOLD_OUT
    n_mapped = scans.n_scans - (scans.n_scans // hold_out if hold_out else 0)  # row["scans"] counts these
    probe = _ClosureProbe(config, truth_world, n_mapped)
    with tempfile.TemporaryDirectory(prefix="bench-online-") as tmp:
        t0 = time.process_time()
        scan_to_map(scans, out=Path(tmp) / "offline", config=config, truth_world=truth_world, progress=False)
        offline_cpu = time.process_time() - t0
        t0 = time.process_time()
        run = online_scan_to_map(scans, out=Path(tmp) / "online", config=config, update_every=update_every,
                                 progress=False, hold_out=hold_out, on_update=probe)
        online_cpu = time.process_time() - t0 - probe.spent
    cpu = [u["cpu_seconds"] for u in run.updates if not u["final"]]
    final = run.mapper.map()
    graph, offline, final_iterations = _offline_from_final_poses(scans, run, config)
    out = {"scans": scans.n_scans, "method": method, "budget_seconds": budget, "resolution": resolution,
           "update_every_key_scans": update_every, "updates": len(run.updates),
           "update_cpu_median": float(np.median(cpu)) if cpu else None,
           "update_cpu_p95": float(np.percentile(cpu, 95)) if cpu else None,
           "final_update_cpu": run.updates[-1]["cpu_seconds"],
           "online_cpu_seconds": online_cpu, "offline_run_cpu_seconds": offline_cpu,
           "online_over_offline": online_cpu / offline_cpu,
           "f1_online_vs_offline_final": occupied_f1(final.labels, offline.labels, graph.observed),
           "f1_online_vs_offline_final_seen": f1_where_seen(graph, final.labels, offline.labels),
           "energy_online_final": final.energy, "energy_offline_final": offline.energy,
           "offline_final_iterations": final_iterations,
           "solver_online_final": {k: final.result.info.get(k) for k in ("sweeps", "stopped_by")},
           "solver_offline_final": {k: offline.info.get(k) for k in ("sweeps", "stopped_by")},
           "held_out_every": hold_out or None,
           "refit_updates": [{k: u[k] for k in ("scans", "scans_retraced", "cpu_seconds")}
                             for u in run.updates if u.get("refit") and not u["final"]],
           "loop_closure_updates": probe.events}
    out.update(_worst_closures(probe.events, truth_world is not None))
    return out


def _offline_from_final_poses(scans, run, config):
    """The offline map from the online run's final poses, on the same grid and distance scale (the beam model
    reads distances), same method and model, for as many iterations as the online run's last solve made: a
    wall-clock budget stops two equal solves at different iterations on a shared machine."""
    final = run.mapper.map()
    mapped = ~run.held_out.is_held
    graph = trace_rays(scans.with_poses(run.poses).subset(mapped), final.grid, usable_range=run.mapper.usable_range,
                       dist_scale=run.mapper.graph.dist_scale, min_chord=config.min_chord,
                       overshoot=run.mapper.config.model.overshoot())
    final_iterations = int(final.result.trace[-1, 2])
    offline = run_solver(graph, dataclasses.replace(run.mapper.config, max_iters=final_iterations,
                                                    max_seconds=math.inf))
    return graph, offline, final_iterations


def _worst_closures(events: list[dict], with_truth: bool) -> dict:
    if not events:
        return {}
    out = {"worst_update_over_cold": max(e["update_over_cold"] for e in events)}
    # None: even the full-budget cold rebuild never got down to the update's energy
    to_energy = [e["update_over_cold_to_same_energy"] for e in events if e["update_over_cold_to_same_energy"]]
    out["worst_update_over_cold_to_same_energy"] = max(to_energy) if to_energy else None
    out["updates_below_the_cold_rebuilds_energy"] = len(events) - len(to_energy)
    if with_truth:
        out["worst_f1_difference"] = max(e["f1_difference"] for e in events)
    else:
        out["worst_held_out_within1_difference"] = max(e["held_out_within1_difference"] for e in events)
    return out


class _ClosureProbe:
    """The online run's update hook: at up to MAX_COLD_REBUILDS loop closures spread over the run (the first
    not before a quarter of the log, then a quarter apart, not the first three of a small map at its start),
    a cold rebuild of the same scans to compare the update with. Its own CPU time is kept apart (`spent`)."""

    def __init__(self, config, truth_world, n_mapped: int) -> None:
        self.config, self.truth_world = config, truth_world
        self.events: list[dict] = []
        self.spent = 0.0
        self.spacing = n_mapped / (MAX_COLD_REBUILDS + 1)
        self.next_at = self.spacing

    def __call__(self, row: dict, mapper, held) -> None:
        t_hook = time.process_time()
        try:
            if self._wanted(row):
                self.next_at = row["scans"] + self.spacing
                self.events.append(self._measure(row, mapper, held))
        finally:
            self.spent += time.process_time() - t_hook

    def _wanted(self, row: dict) -> bool:
        if row["final"] or len(self.events) >= MAX_COLD_REBUILDS or row["scans"] < self.next_at:
            return False
        if row["scans_retraced"] < CLOSURE_SHARE * row["scans"] or row["scans_retraced"] == row["scans"]:
            return False
        return not row["refit"]  # a new model re-solves every ray: not a loop closure's cost (its own figure)

    def _cold_rebuild(self, mapper, grid, energy: float):
        """One cold rebuild of the mapper's scans at their poses: (trace CPU s, trace + solve CPU s, CPU s to reach
        `energy` or None, graph, result)."""
        t0 = time.process_time()
        graph = trace_rays(mapper.traced_scans(), grid, usable_range=mapper.usable_range,
                           dist_scale=mapper.graph.dist_scale, min_chord=self.config.min_chord,
                           overshoot=mapper.config.model.overshoot())
        trace_cpu = time.process_time() - t0
        cold = run_solver(graph, mapper.config)  # the mapper's config: the model it maps with now
        cold_cpu = time.process_time() - t0
        reached = np.flatnonzero(cold.trace[:, 3] <= energy)
        return trace_cpu, cold_cpu, (trace_cpu + float(cold.trace[reached[0], 0])) if reached.size else None, graph, cold

    def _measure(self, row: dict, mapper, held) -> dict:
        m = mapper.map()
        runs = []
        for _ in range(COLD_REPEATS):  # the same rebuild each time (deterministic); its CPU is the median run's
            graph = cold = None  # the last run's go before the next is made: one rebuild at a time in memory
            *times, graph, cold = self._cold_rebuild(mapper, m.grid, row["energy"])
            runs.append(times)
        trace_cpu, cold_cpu, cold_to_energy = sorted(runs, key=lambda r: r[1])[len(runs) // 2]
        event = {"scans": row["scans"], "scans_retraced": row["scans_retraced"],
                 "share_retraced": row["scans_retraced"] / row["scans"], "update_cpu_seconds": row["cpu_seconds"],
                 "update_trace_cpu_seconds": row["trace_cpu_seconds"], "update_solve_cpu_seconds": row["solve_cpu_seconds"],
                 "cold_trace_cpu_seconds": trace_cpu, "cold_rebuild_cpu_seconds_runs": [r[1] for r in runs],
                 "cold_rebuild_cpu_seconds": cold_cpu, "update_over_cold": row["cpu_seconds"] / cold_cpu,
                 "cold_cpu_seconds_to_update_energy": cold_to_energy,
                 "update_over_cold_to_same_energy": (row["cpu_seconds"] / cold_to_energy
                                                     if cold_to_energy else None),
                 "energy_update": row["energy"], "energy_cold": cold.energy,
                 "f1_update_vs_cold": occupied_f1(m.labels, cold.labels, m.observed),
                 "f1_update_vs_cold_seen": f1_where_seen(graph, m.labels, cold.labels)}
        event.update(self._quality(row, m, cold, held))
        event["update_solver"] = {k: m.result.info.get(k) for k in ("sweeps", "stopped_by")}
        event["cold_solver"] = {k: cold.info.get(k) for k in ("sweeps", "stopped_by")}
        return event

    def _quality(self, row: dict, m, cold, held) -> dict:
        if self.truth_world is not None:
            truth = self.truth_world.rasterise(m.grid)
            update, rebuilt = occupied_f1(m.labels, truth, m.observed), occupied_f1(cold.labels, truth, m.observed)
            return {"f1_update_truth": update, "f1_cold_truth": rebuilt, "f1_difference": abs(update - rebuilt)}
        rebuilt = held.score(m.grid, cold.labels, m.observed)
        # the share of held-out beams predicted within one cell: the F1-like score of a map without truth
        return {"held_out_update": row["held_out"], "held_out_cold": rebuilt,
                "held_out_within1_difference": abs(row["held_out"]["within1"] - rebuilt["within1"])}


LONG_RUN_SECONDS = 1200.0  # a 20-minute simulated run with loop closures
# its first five minutes (the same seed): loop closures whose cold rebuilds cost a few CPU seconds, for a closure
# figure in a tenth of the long run's time
SHORT_RUN_SECONDS = 300.0


ONLINE_LOGS = ("cave", "intel", "cave_20min", "cave_5min")


def bench_online(*, quick: bool = False, method: str | None = None, budget: float = 30.0,
                 logs: tuple[str, ...] = ONLINE_LOGS) -> dict:
    """The online figures of `logs`: the cave (120 s simulated), intel-corrected with seeded synthetic
    odometry noise, a 20-minute simulated cave run (many loop closures) and its first 5 minutes; --quick: a
    30 s cave alone.
    method: default the default method, what `run --online` maps with."""

    method = DEFAULT_METHOD if method is None else method

    world = cave_world()
    out = {}
    if "cave" in logs:
        scans = simulate(world, seconds=30.0 if quick else 120.0, seed=0, progress=False)
        out["cave"] = bench_online_log(scans, method=method, budget=5.0 if quick else budget, resolution=DEFAULT_RESOLUTION,
                                       truth_world=world)
    intel = shared_data() / "radish" / "intel-corrected.log.gz"
    if "intel" in logs:
        if quick:
            out["intel"] = {"skipped": "--quick"}
        elif intel.exists():
            out["intel"] = bench_online_log(read_carmen(intel, progress=False).scans, method=method, budget=budget,
                                            resolution=0.1)
            out["intel"]["odometry"] = "synthetic, seeded (poses.estimate.blind_log, seed 0)"
        else:
            out["intel"] = {"skipped": f"{intel} not found"}
    for name, seconds in (("cave_20min", LONG_RUN_SECONDS), ("cave_5min", SHORT_RUN_SECONDS)):
        if name not in logs:
            continue
        if quick:
            out[name] = {"skipped": "--quick"}
        else:
            run = simulate(world, seconds=seconds, seed=1, progress=False)
            out[name] = bench_online_log(run, method=method, budget=budget, resolution=DEFAULT_RESOLUTION,
                                         truth_world=world)
    for name in ("cave", "cave_20min", "cave_5min"):
        if "skipped" not in out.get(name, {"skipped": ""}):
            out[name]["world"] = world.name  # the Stage cave, or the built-in one without the data (bench.common)
    for r in out.values():
        if "skipped" not in r:
            r["load_average"] = load_average()
    return out


def _worst_to_energy(r: dict) -> str:
    worst, below = r["worst_update_over_cold_to_same_energy"], r["updates_below_the_cold_rebuilds_energy"]
    text = "n/a" if worst is None else f"{worst:.3f}"
    return text + (f" ({below} update(s) below the full cold rebuild's energy)" if below else "")


def format_online(figures: dict) -> list[str]:
    lines = []
    for name, r in figures.items():
        if "skipped" in r:
            lines.append(f"| online {name} | skipped: {r['skipped']} | |")
            continue
        lines.append(f"| online {name} ({r['method']}): per-update CPU s, median / p95 (every "
                     f"{r['update_every_key_scans']} key scans) | {r['update_cpu_median']:.2f} / "
                     f"{r['update_cpu_p95']:.2f} | |")
        lines.append(f"| online {name}: whole run CPU over offline run | {r['online_over_offline']:.2f} x | <= 3 x |")
        lines.append(f"| online {name}: occupied F1 online vs offline map, same final poses (seen cells) | "
                     f"{r['f1_online_vs_offline_final']:.4f} ({r['f1_online_vs_offline_final_seen']:.4f}) | >= 0.98 |")
        if r["loop_closure_updates"]:
            lines.append(f"| online {name}: loop-closure update CPU over full-budget cold rebuild (worst of "
                         f"{len(r['loop_closure_updates'])}) | {r['worst_update_over_cold']:.3f} | <= 0.20 |")
            lines.append(f"| online {name}: loop-closure update CPU over cold solve run to the update's energy "
                         f"(worst of {len(r['loop_closure_updates'])}) | {_worst_to_energy(r)} | <= 0.20 |")
            if "worst_f1_difference" in r:
                lines.append(f"| online {name}: F1 (truth) loop-closure update vs cold rebuild, worst difference | "
                             f"{r['worst_f1_difference']:.4f} | <= 0.005 |")
            if "worst_held_out_within1_difference" in r:
                lines.append(f"| online {name}: held-out beams within 1 cell, loop-closure update vs cold rebuild, "
                             f"worst difference | {r['worst_held_out_within1_difference']:.4f} | <= 0.005 |")
        else:
            lines.append(f"| online {name}: no update moved >= 30 % of the scans | | |")
    return lines
