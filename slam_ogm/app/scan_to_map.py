"""End to end: scans in, poses estimated (kiss-icp + gtsam), forward-model and ISM maps out.

Where the truth is known (a simulated run's ground-truth poses, or a Radish corrected
log's scan-matched poses) the estimator never sees it: it gets the wheel odometry
(simulated: drifting; corrected logs: the reference motions with seeded noise, since
their odometry fields repeat the corrected poses) and the first pose as its anchor,
and the truth is used only to score trajectories and maps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..eval.map_metrics import format_metrics_table
from ..io.atomic import atomic_output, ensure_dir
from ..io.jsonfile import write_json
from ..io.trajectory import write_trajectory
from ..mapping.config import MappingConfig
from ..mapping.pipeline import build_graph, grid_for, noisy_no_returns_note
from ..mapping.record import write_config_json
from ..mapping.session import join_scans
from ..poses.estimate import evaluate_on_log
from ..poses.sessions import JointPoses, join_sessions
from ..viz.plots import map_image, plot_map_rows, pyplot, save_figure
from .maprun import describe_calibration, for_method, map_once, run_calibration


@dataclass
class ScanToMapResult:
    poses: np.ndarray
    reference: np.ndarray
    pose_report: dict
    maps: dict
    out: Path
    # name -> (grid, labels, marginals or None, observed): what each map is, for writers other than save_map
    map_arrays: dict = field(default_factory=dict)


def scan_to_map(scans: LaserScans, *, out: Path, config: MappingConfig, odometry: str = "auto", truth_world=None,
                progress: bool = True) -> ScanToMapResult:
    """Estimate the trajectory of `scans`, map with `config` (its method) and the ISM, write everything to `out`.

    A beam model that `config` calibrates (`MappingConfig.calibrates`) is first fitted to the scans at
    their estimated poses (what a user without the reference has); both maps, estimated and reference
    poses, use that one model. config.seed is also the pose estimate's (its synthetic odometry noise)."""
    out = Path(out)
    ensure_dir(out)
    reference = scans.truth if scans.truth is not None else scans.poses
    print(f"{scans.name}: {scans.n_scans} scans; estimating poses with kiss-icp + gtsam")
    ev = evaluate_on_log(scans, config.seed, odometry=odometry, progress=progress)
    est = ev.estimate.poses
    print(ev.describe())
    write_trajectory(out / "trajectory_estimated.txt", est, scans.timestamps)
    pose_report = {"ate_rmse_odometry_m": ev.ate_odometry, "ate_rmse_laser_odometry_m": ev.ate_laser_odometry,
                   "ate_rmse_estimate_m": ev.ate_estimate, "rpe_estimate_m": ev.rpe_estimate[0],
                   "rpe_estimate_rad": ev.rpe_estimate[1], "loop_closures": ev.n_loop_closures,
                   "loop_closures_rejected": ev.n_loop_rejected, "seconds": ev.timings.get("total")}

    reference_scans = scans.with_poses(reference)
    _say_noisy_no_returns(scans, config)
    grid = grid_for(reference_scans, config)  # one grid for every map, so they compare cell by cell
    start_map = None  # the calibration's map of its sample, at the estimated poses: for the map at them
    if config.calibrates():
        calibration = run_calibration(scans.with_poses(est), config, grid, progress=progress)
        config = config.with_fitted_model(calibration.model, calibration.summary())
        print(describe_calibration(calibration, "the scans at their estimated poses"))
        start_map = calibration.start_map
    methods = tuple(dict.fromkeys(("ism", config.method)))
    write_config_json(out, {"command": "run", "scans": scans.name, "n_scans": scans.n_scans, "method": config.method,
                            "resolution_m": config.resolution, "budget_seconds": config.max_seconds,
                            "seed": config.seed, "odometry": odometry, "truth": getattr(truth_world, "name", None)},
                      {m: for_method(config, m) for m in methods})
    maps: dict[str, dict] = {}
    map_arrays: dict[str, tuple] = {}
    panels = []
    truth = truth_world.rasterise(grid) if truth_world is not None else None
    if truth is not None:
        panels.append(("ground truth", map_image(truth, np.ones(grid.n_cells, bool), grid.shape)))
    for poses_name, poses in (("estimated", est), ("reference", reference)):
        _map_methods(scans.with_poses(poses), poses_name, config, methods, grid, out, truth, maps, map_arrays, panels,
                     progress, start_map if poses_name == "estimated" else None)
    plot_map_rows([("maps", panels)], [grid.extent], out / "maps.png")
    _plot_trajectories(out / "trajectory.png", grid, maps, panels, reference, est, ev.estimate.odometry.poses)
    report = {"poses": pose_report, "maps": maps}
    write_json(out / "report.json", report)
    _write_report(out, f"{scans.name}: scan to map", pose_report, maps)
    print(f"wrote {out}/: trajectory_estimated.txt, maps (*.pgm, *.yaml, *.png, *.npz), maps.png, trajectory.png, "
          "report.md, report.json")
    return ScanToMapResult(poses=est, reference=reference, pose_report=pose_report, maps=maps, out=out,
                           map_arrays=map_arrays)


@dataclass
class SessionsToMapResult:
    """joint: the joint pose graph's answer (`poses.sessions.JointPoses`); scans: the placed sessions' scans, one
    after the other, at their joint poses (what was mapped); the rest as ScanToMapResult's."""

    joint: JointPoses
    scans: LaserScans
    pose_report: dict
    maps: dict
    out: Path
    map_arrays: dict = field(default_factory=dict)


def sessions_to_map(sessions: Sequence[LaserScans], initial: Sequence | None = None, *, out: Path,
                    config: MappingConfig, odometry: str | Sequence[str] = "auto",
                    progress: bool = True) -> SessionsToMapResult:
    """Several logs of one place into one map: each session's poses estimated as `scan_to_map` estimates them (its
    own frame, seeded noisy odometry config.seed + its number where it has none of its own), the sessions joined in
    one gtsam graph (`poses.sessions.join_sessions`: each later one placed against the map so far from its
    `initial` guess, then inter-session loop closures), and every placed session mapped on the joint poses with
    `config` (its method) and the ISM. A session that cannot be placed is reported in one line and left out.
    `odometry` is scan_to_map's rule, one for every session or one each. Writes what `scan_to_map` writes but
    the reference maps (each log's reference is in its own frame)."""
    out = Path(out)
    sessions = list(sessions)
    first = sessions[0]
    for s in sessions[1:]:
        if s.angles.shape != first.angles.shape or not np.allclose(s.angles, first.angles) \
                or s.max_range != first.max_range or s.min_range != first.min_range:
            raise UserError(f"{s.name}: its laser ({s.n_beams} beams, max range {s.max_range:g}) is not "
                            f"{first.name}'s ({first.n_beams} beams, max range {first.max_range:g}): one map is "
                            "made from one laser")
    rules = [odometry] * len(sessions) if isinstance(odometry, str) else list(odometry)
    ensure_dir(out)
    evaluations = []
    for k, scans in enumerate(sessions):
        print(f"{scans.name}: {scans.n_scans} scans; estimating poses with kiss-icp + gtsam")
        ev = evaluate_on_log(scans, config.seed + k, odometry=rules[k], progress=progress)
        print(ev.describe())
        evaluations.append(ev)
    print(f"joining {len(sessions)} sessions in one pose graph")
    joint = join_sessions(sessions, initial, estimates=[ev.estimate for ev in evaluations],
                          names=[s.name for s in sessions])
    for p in joint.placements[1:]:
        print(p.describe())
    placed = joint.placed
    mapped = sessions[placed[0]].with_poses(joint.poses[placed[0]])
    for s in placed[1:]:
        mapped = join_scans(mapped, sessions[s].with_poses(joint.poses[s]), what=sessions[s].name)
    write_trajectory(out / "trajectory_estimated.txt", mapped.poses, mapped.timestamps)
    pose_report = {"sessions": len(sessions), "placed": len(placed), "scans_mapped": mapped.n_scans}
    session_rows = [_session_row(sessions[k], p, evaluations[k]) for k, p in enumerate(joint.placements)]

    _say_noisy_no_returns(mapped, config)
    grid = grid_for(mapped, config)
    start_map = None
    if config.calibrates():
        calibration = run_calibration(mapped, config, grid, progress=progress)
        config = config.with_fitted_model(calibration.model, calibration.summary())
        print(describe_calibration(calibration, "the sessions' scans at their joint poses"))
        start_map = calibration.start_map
    methods = tuple(dict.fromkeys(("ism", config.method)))
    write_config_json(out, {"command": "run", "scans": [s.name for s in sessions], "n_scans": mapped.n_scans,
                            "method": config.method, "resolution_m": config.resolution,
                            "budget_seconds": config.max_seconds, "seed": config.seed, "odometry": rules,
                            "initial": [p.initial.tolist() for p in joint.placements[1:]]},
                      {m: for_method(config, m) for m in methods})
    maps: dict[str, dict] = {}
    map_arrays: dict[str, tuple] = {}
    panels: list = []
    _map_methods(mapped, "estimated", config, methods, grid, out, None, maps, map_arrays, panels, progress, start_map)
    plot_map_rows([("maps", panels)], [grid.extent], out / "maps.png")
    _plot_sessions(out / "trajectory.png", grid, panels[-1][1], [(sessions[s].name, joint.poses[s]) for s in placed])
    write_json(out / "report.json", {"poses": pose_report, "sessions": session_rows, "maps": maps})
    lines = "".join(f"\n- {p.describe()}" for p in joint.placements[1:])
    _write_report(out, f"{' + '.join(s.name for s in sessions)}: sessions to one map", pose_report, maps,
                  "\n\n## Sessions\n" + lines)
    print(f"wrote {out}/: trajectory_estimated.txt (the placed sessions one after the other), maps (*.pgm, *.yaml, "
          "*.png, *.npz), maps.png, trajectory.png, report.md, report.json")
    return SessionsToMapResult(joint=joint, scans=mapped, pose_report=pose_report, maps=maps, out=out,
                               map_arrays=map_arrays)


def _session_row(scans: LaserScans, placement, ev) -> dict:
    return {"name": placement.name, "scans": scans.n_scans, "placed": placement.placed, "reason": placement.reason,
            "initial": placement.initial.tolist(),
            "transform": None if placement.transform is None else placement.transform.tolist(),
            "fitness": placement.fitness, "local_checks": placement.checks, "local_fits": placement.fits,
            "local_agree": placement.agree, "inter_session_closures": placement.closures,
            "ate_rmse_estimate_m": ev.ate_estimate, "loop_closures": ev.n_loop_closures}


def _plot_sessions(path, grid, image, trajectories) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(image, cmap="gray", vmin=0, vmax=1, origin="lower", extent=grid.extent, interpolation="nearest")
    for name, poses in trajectories:
        ax.plot(poses[:, 0], poses[:, 1], "-", lw=0.8, label=name)
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    save_figure(fig, path)


def _map_methods(scans: LaserScans, poses_name: str, config: MappingConfig, methods, grid, out: Path, truth,
                 maps: dict, map_arrays: dict, panels: list, progress: bool, start_map: tuple | None = None) -> None:
    """`METHOD_{poses_name}` maps of the scans at their poses by each method, their rows, arrays and panels
    (start_map: the calibration's map of these scans' sample, `run_solver`'s)."""
    graph = build_graph(scans, config, grid)
    for m in methods:
        name = f"{m}_{poses_name}"
        run = map_once(graph, for_method(config, m), out / name, label=f"{m} ({poses_name} poses)", truth=truth,
                       extra={"poses": scans.poses}, progress=None if progress else False, start_map=start_map)
        maps[name] = run.row
        map_arrays[name] = (grid, run.result.labels, run.result.marginals, graph.observed)
        panels.append((name, run.image))


def _write_report(out: Path, title: str, pose_report: dict, maps: dict, sections: str = "") -> None:
    """report.md: the pose figures, `sections` (markdown), the maps' table and the figures; the table printed."""
    table = format_metrics_table(maps)
    with atomic_output(out / "report.md", "w") as fh:
        fh.write(f"# {title}\n\n")
        fh.write("\n".join(f"- {k}: {v:.4g}" if isinstance(v, float) else f"- {k}: {v}"
                           for k, v in pose_report.items() if v is not None))
        fh.write(sections + "\n\n" + table + "\n\n![maps](maps.png)\n\n![trajectory](trajectory.png)\n")
    print(table)


def _plot_trajectories(path, grid, maps, panels, reference, estimate, laser_odometry):
    plt = pyplot()
    img = dict(panels).get(next((k for k in maps if k.endswith("_estimated") and not k.startswith("ism")),
                                next(iter(maps))))
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(img, cmap="gray", vmin=0, vmax=1, origin="lower", extent=grid.extent, interpolation="nearest")
    ax.plot(reference[:, 0], reference[:, 1], "-", color="tab:green", lw=1.0, label="reference")
    ax.plot(laser_odometry[:, 0], laser_odometry[:, 1], ":", color="tab:orange", lw=1.0, label="laser odometry")
    ax.plot(estimate[:, 0], estimate[:, 1], "-", color="tab:red", lw=0.8, label="pose graph estimate")
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    save_figure(fig, path)


def _say_noisy_no_returns(scans, config: MappingConfig) -> None:
    if note := noisy_no_returns_note(scans, config):
        print(note)
