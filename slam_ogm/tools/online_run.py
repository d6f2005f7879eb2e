"""`slam-ogm run LOG --online`: the pose graph grows scan by scan and the map follows it.

A front end turns scans into key scans of an iSAM2 pose graph (odometry edges, loop closures as
they are confirmed); an `OnlineMapper` beside it is updated every `update_every` key scans and
once more at the end with the full budget. The output folder receives, as each update completes:
`online.json` ({"updates": [{"scans", "key_scans", "cpu_seconds", "rays_retraced", "energy",
"bound", "closures"}, ...]}), `online/update_NNNN.png` (a snapshot of the map) and the map itself
(`METHOD_estimated.*`, the four files of `mapio.save_map`, as the offline `run` names them); at
the end `online.gif` (every snapshot on the final grid), `trajectory_estimated.txt`,
`ism_estimated.*` and `report.json`. Every file is written atomically, so a Ctrl-C
leaves the last complete snapshot, map and `online.json`.

Front end: until the incremental front end of slam_ogm.poses lands, `replay_front_end` replays
the batch estimator (kiss-icp + gtsam) key scan by key scan into a fresh iSAM2: odometry edges
from its laser odometry and each accepted loop closure at the key scan where it was found.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from tqdm import tqdm

from ..atomic import atomic_output, ensure_dir, write_json
from ..config import MappingConfig
from ..mapio import grey_image, save_map
from ..online import OnlineMapper
from ..scans import LaserScans
from ..se2 import se2_between, se2_compose

GIF_MAX_SIDE = 512


@dataclass
class FrontEndStep:
    """One scan through the front end."""

    scan: int                              # index of the scan in the log
    key: int                               # gtsam key of the key scan it hangs on
    relative: np.ndarray                   # its sensor pose in that key scan's frame
    is_key: bool                           # it is a key scan (a new pose-graph variable)
    key_scans: int                         # key scans so far
    closures: int                          # loop closures accepted so far
    estimate: Callable[[], gtsam.Values]   # the current iSAM2 estimate (asked only when mapping)


@dataclass
class FrontEnd:
    steps: Iterator[FrontEndStep]
    final_poses: Callable[[], np.ndarray]  # (T, 3) every scan's pose once the steps are done
    describe: Callable[[], str]
    report: Callable[[], dict]


def replay_front_end(scans: LaserScans, seed: int = 0, *, odometry: str = "auto", progress: bool = True) -> FrontEnd:
    """The batch estimate (`evaluate_on_log`) replayed into iSAM2 one key scan at a time."""
    from ..poses.estimate import evaluate_on_log

    ev = evaluate_on_log(scans, seed, odometry=odometry, progress=progress)
    laser = ev.estimate.odometry.poses
    keys = np.asarray(ev.estimate.keyframes, dtype=np.int64)
    owner = np.searchsorted(keys, np.arange(scans.n_scans), side="right") - 1
    relative = se2_between(laser[keys[owner]], laser)
    closures_at: dict[int, list] = {}
    for lc in ev.estimate.closures:
        if lc.accepted:
            a, b = int(np.searchsorted(keys, lc.j)), int(np.searchsorted(keys, lc.i))
            closures_at.setdefault(max(a, b), []).append((a, b, lc))
    isam = gtsam.ISAM2()
    odo_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.01]))
    loop_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(1.0),
                                                gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.1, 0.02])))
    state = {"closures": 0, "values": None}

    def estimate() -> gtsam.Values:
        if state["values"] is None:
            state["values"] = isam.calculateEstimate()
        return state["values"]

    def steps() -> Iterator[FrontEndStep]:
        k = -1
        for t in range(scans.n_scans):
            is_key = k + 1 < len(keys) and keys[k + 1] == t
            if is_key:
                k += 1
                graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
                if k == 0:
                    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*laser[t]),
                                                     gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))))
                    initial.insert(X(0), gtsam.Pose2(*laser[t]))
                else:
                    step = se2_between(laser[keys[k - 1]], laser[t])
                    graph.add(gtsam.BetweenFactorPose2(X(k - 1), X(k), gtsam.Pose2(*step), odo_noise))
                    p = estimate().atPose2(X(k - 1))
                    initial.insert(X(k), p.compose(gtsam.Pose2(*step)))
                for a, b, lc in closures_at.get(k, ()):
                    graph.add(gtsam.BetweenFactorPose2(X(a), X(b), gtsam.Pose2(*lc.relative), loop_noise))
                    state["closures"] += 1
                isam.update(graph, initial)
                if k in closures_at:
                    isam.update()
                state["values"] = None
            yield FrontEndStep(scan=t, key=X(int(owner[t])), relative=relative[t], is_key=bool(is_key),
                               key_scans=k + 1, closures=state["closures"], estimate=estimate)

    def final_poses() -> np.ndarray:
        values = estimate()
        key_poses = np.array([[p.x(), p.y(), p.theta()] for p in (values.atPose2(X(k)) for k in range(len(keys)))])
        return se2_compose(key_poses[owner], relative)

    return FrontEnd(steps=steps(), final_poses=final_poses, describe=ev.describe,
                    report=lambda: {"ate_rmse_batch_estimate_m": ev.ate_estimate,
                                    "loop_closures": ev.n_loop_closures,
                                    "loop_closures_rejected": ev.n_loop_rejected})


# ----------------------------------------------------------------------------------------------
# Snapshots
# ----------------------------------------------------------------------------------------------

class Snapshots:
    """A PNG per update in `folder`, and an animated GIF of all of them on the last grid."""

    def __init__(self, folder: Path):
        self.folder = ensure_dir(folder)
        self.frames: list[tuple] = []  # (grid, image) of every update

    def add(self, grid, labels, observed) -> Path:
        from PIL import Image

        image = grey_image(grid, labels, observed)
        self.frames.append((grid, image))
        path = self.folder / f"update_{len(self.frames):04d}.png"
        with atomic_output(path) as f:
            Image.fromarray(image).save(f, format="PNG")
        return path

    def write_gif(self, path: Path, seconds_per_frame: float = 0.4) -> Path | None:
        from PIL import Image

        if not self.frames:
            return None
        final = self.frames[-1][0]
        scale = min(1.0, GIF_MAX_SIDE / max(final.shape))
        size = (max(1, round(final.nx * scale)), max(1, round(final.ny * scale)))
        pictures = []
        for grid, image in self.frames:
            canvas = np.full(final.shape, 205, dtype=np.uint8)  # unknown grey
            dx = int(round((grid.origin[0] - final.origin[0]) / grid.resolution))
            dy = int(round((grid.origin[1] - final.origin[1]) / grid.resolution))
            top = final.ny - (dy + grid.ny)  # image rows run top-down
            canvas[top:top + grid.ny, dx:dx + grid.nx] = image
            pictures.append(Image.fromarray(canvas).resize(size, Image.NEAREST))
        with atomic_output(path) as f:
            pictures[0].save(f, format="GIF", save_all=True, append_images=pictures[1:],
                             duration=int(seconds_per_frame * 1000), loop=0)
        return path


# ----------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------

@dataclass
class OnlineRunResult:
    poses: np.ndarray
    updates: list[dict]
    mapper: OnlineMapper
    out: Path
    cpu_seconds: float


def online_scan_to_map(scans: LaserScans, *, out: Path, method: str = "dd", resolution: float = 0.05,
                       budget: float = 30.0, seed: int = 0, odometry: str = "auto", update_every: int = 10,
                       update_iters: int = 10, progress: bool = True, front_end: FrontEnd | None = None,
                       on_update: Callable[[dict], None] | None = None) -> OnlineRunResult:
    """Run the front end over `scans`, update an OnlineMapper every `update_every` key scans, write `out`."""
    from ..datasets.trajectory import write_trajectory
    from ..pipeline import build_graph, run_solver

    cpu0 = time.process_time()
    out = ensure_dir(Path(out))
    print(f"{scans.name}: {scans.n_scans} scans; online: map updated every {update_every} key scans")
    front_end = front_end or replay_front_end(scans, seed, odometry=odometry, progress=progress)
    config = MappingConfig(method=method, resolution=resolution, max_seconds=budget, seed=seed)
    mapper = OnlineMapper(config, update_iters=update_iters, update_seconds=budget / 10.0)
    snapshots = Snapshots(out / "online")
    updates: list[dict] = []
    bar = tqdm(total=scans.n_scans, desc="online", unit="scan", disable=not progress, leave=False)
    last_update_at = 0
    step = None

    def do_update(step: FrontEndStep, full: bool = False) -> None:
        report = mapper.update(step.estimate(), full=full)
        m = mapper.map()
        row = {"scans": report.scans, "key_scans": step.key_scans, "cpu_seconds": report.cpu_seconds,
               "rays_retraced": report.rays_retraced, "scans_retraced": report.scans_retraced,
               "energy": report.energy, "bound": report.bound, "closures": step.closures,
               "grid": [m.grid.nx, m.grid.ny], "final": full}
        snapshots.add(m.grid, m.labels, m.observed)
        mapper.save(out / f"{method}_estimated")
        updates.append(row)
        write_json(out / "online.json", {"method": method, "update_every": update_every, "updates": updates})
        bar.set_postfix_str(f"closures {step.closures} updates {len(updates)} E {report.energy:.4g}", refresh=False)
        if on_update is not None:
            on_update(row)

    try:
        for step in front_end.steps:
            mapper.add_scan(step.key, np.where(scans.valid[step.scan], scans.ranges[step.scan], np.nan),
                            scans.angles, max_range=scans.max_range, min_range=scans.min_range,
                            relative=None if step.is_key else step.relative)
            bar.update(1)
            if step.is_key and step.key_scans - last_update_at >= update_every:
                last_update_at = step.key_scans
                do_update(step)
        if step is None:
            return OnlineRunResult(np.zeros((0, 3)), [], mapper, out, 0.0)
        do_update(step, full=True)  # the last map gets the offline budget
    finally:
        bar.close()
    poses = front_end.final_poses()
    write_trajectory(out / "trajectory_estimated.txt", poses, scans.timestamps)
    snapshots.write_gif(out / "online.gif")
    m = mapper.map()
    ism_config = MappingConfig(method="ism", resolution=resolution, seed=seed)
    ism = run_solver(build_graph(scans.with_poses(poses), ism_config, m.grid), ism_config)
    save_map(out / "ism_estimated", m.grid, ism.labels, m.observed, probabilities=ism.marginals, result=ism,
             extra={"poses": poses})
    cpu = time.process_time() - cpu0
    cpu_updates = [u["cpu_seconds"] for u in updates]
    report = {"online": {"updates": len(updates), "update_every": update_every, "cpu_seconds": cpu,
                         "update_cpu_median": float(np.median(cpu_updates)),
                         "update_cpu_p95": float(np.percentile(cpu_updates, 95)),
                         "energy": m.energy, "bound": m.bound},
              "poses": front_end.report()}
    write_json(out / "report.json", report)
    print(front_end.describe())
    print(f"{len(updates)} map updates, median {report['online']['update_cpu_median']:.2f} s, "
          f"p95 {report['online']['update_cpu_p95']:.2f} s CPU; whole run {cpu:.1f} s CPU; final energy "
          f"{m.energy:.6g}" + ("" if math.isnan(m.bound) else f", bound {m.bound:.6g}"))
    print(f"wrote {out}/: online.json, online/*.png, online.gif, trajectory_estimated.txt, "
          f"{method}_estimated.*, ism_estimated.*, report.json")
    return OnlineRunResult(poses=poses, updates=updates, mapper=mapper, out=out, cpu_seconds=cpu)
