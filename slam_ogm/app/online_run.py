"""`slam-ogm run LOG --online`: the pose graph grows scan by scan and the map follows it.

A front end turns scans into key scans of an iSAM2 pose graph (odometry edges, loop closures as
they are confirmed); an `OnlineMapper` beside it is updated every `update_every` key scans
(warm-started, bounded budget) and once more at the end from scratch with the full budget (the
map `run` would make from these poses). The output folder receives, as each update completes:
`online.json` ({"updates": [{"scans", "key_scans", "cpu_seconds", "rays_retraced", "energy",
"bound", "closures", "refit"}, ...]}), `online/update_NNNN.png` (a snapshot of the map) and the map itself
(`METHOD_estimated.*`, the four files of `maps.files.save_map`, as the offline `run` names them); at
the end `online.gif` (every snapshot on the final grid), `trajectory_estimated.txt`,
`ism_estimated.*` and `report.json`; with the last map, the mapper's session `METHOD_estimated.session/`
(`OnlineMapper.save`: `OnlineMapper.load` goes on from it). Every file is written atomically, so a Ctrl-C
leaves the last complete snapshot, map and `online.json`.

Front end: slam_ogm.poses.online_frontend (KISS-ICP frame by frame, key scans into iSAM2, loop
closures verified as the batch estimator verifies them). Every scan is mapped: a key scan under
its own key, the scans after it on that key with their laser-odometry offset (`relative=`), so
the final map is traced from exactly the poses written to `trajectory_estimated.txt`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

import gtsam
import numpy as np
from tqdm import tqdm

from ..core.scans import LaserScans
from ..core.se2 import se2_between
from ..eval.scan_prediction import held_out_index, held_out_prediction
from ..graph.splice import grid_offset
from ..io.atomic import atomic_output, ensure_dir
from ..io.jsonfile import jsonable, write_json
from ..io.trajectory import write_trajectory
from ..mapping.config import MappingConfig
from ..mapping.online import OnlineMapper, online_config
from ..mapping.pipeline import build_graph
from ..mapping.solve import run_solver
from ..maps.bag import snapshot
from ..maps.files import grey_image, save_map
from ..model.sensor import SensorModel
from ..poses.estimate import blind_log
from ..poses.icp2d import scan_points_2d
from ..poses.metrics import ate_rmse
from ..poses.online_frontend import KeyScan, front_end_for
from .maprun import describe_calibration, for_method

GIF_MAX_SIDE = 512


@dataclass
class FrontEndStep:
    """One scan through the front end."""

    scan: int                 # index of the scan in the log
    key: int                  # gtsam key of the key scan it hangs on
    relative: np.ndarray      # its sensor pose in that key scan's frame (laser odometry)
    is_key: bool              # it is a key scan (a new pose-graph variable)
    key_scans: int            # key scans so far
    closures: int             # loop closures accepted so far
    key_scan: KeyScan         # the key scan it hangs on (iSAM2's estimate is read from it on demand)

    @property
    def estimate(self) -> gtsam.Values:
        """iSAM2's current estimate of the key scans: read only when asked (a map update), since
        reading it costs O(key scans); iSAM2 changes only at key scans, so a non-key step's is its key's."""
        return self.key_scan.estimate


@dataclass
class FrontEnd:
    steps: Iterator[FrontEndStep]
    final_poses: Callable[[], np.ndarray]  # (T, 3) every scan's pose once the steps are done
    report: Callable[[np.ndarray], dict]   # figures of the trajectory, given the final poses


def incremental_front_end(scans: LaserScans, seed: int = 0, *, odometry: str = "auto") -> FrontEnd:
    """slam_ogm.poses.online_frontend over the log, seen as `evaluate_on_log` sees it (`blind_log`:
    noisy odometry where the log has none of its own, the reference kept for scoring only)."""
    blind, reference = blind_log(scans, seed, odometry=odometry)
    fe = front_end_for(blind)
    wheel = blind.odometry

    def steps() -> Iterator[FrontEndStep]:
        key_step = None
        for t in range(blind.n_scans):
            ks = fe.add_scan(scan_points_2d(blind, t, fe.max_range, fe.min_range),
                             None if wheel is None else wheel[t])
            laser = fe.laser_pose()
            if ks is not None:
                key_step = FrontEndStep(scan=t, key=ks.key, relative=np.zeros(3), is_key=True,
                                        key_scans=ks.number + 1, closures=ks.n_closures, key_scan=ks)
                key_laser = laser
                yield key_step
            else:
                yield FrontEndStep(scan=t, key=key_step.key, relative=se2_between(key_laser, laser), is_key=False,
                                   key_scans=key_step.key_scans, closures=key_step.closures,
                                   key_scan=key_step.key_scan)

    def report(poses: np.ndarray) -> dict:
        return {"ate_rmse_online_m": ate_rmse(poses, reference), "ate_rmse_odometry_m": ate_rmse(blind.odometry,
                                                                                                 reference)
                if blind.odometry is not None else None,
                "key_scans": int(fe.keyframes.shape[0]), "loop_closures": int(fe.n_accepted),
                "loop_closures_rejected": int(sum(not c.accepted for c in fe.closures))}

    return FrontEnd(steps=steps(), final_poses=fe.finish, report=report)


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
            dx, dy = grid_offset(grid, final)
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

class HeldOut:
    """Scans kept out of the map (every `every`-th of the log) and posed by the same estimate, to
    score a map where there is no ground truth (slam_ogm.eval.scan_prediction)."""

    def __init__(self, scans: LaserScans, every: int):
        self.log = scans
        self.is_held = np.zeros(scans.n_scans, dtype=bool)
        if every:
            self.is_held[held_out_index(scans.n_scans, every)] = True
        self._index: list[int] = []
        self._poses = OnlineMapper()  # its pose bookkeeping only (key + offset per scan); never updated
        self.values: gtsam.Values | None = None  # the estimate of the last map update

    def add(self, step: FrontEndStep) -> None:
        self._index.append(step.scan)
        self._poses.add_scan(step.key, self.log.ranges[step.scan], self.log.angles, max_range=self.log.max_range,
                             min_range=self.log.min_range, relative=step.relative)

    def scans(self) -> LaserScans | None:
        """The held-out scans so far, at the poses of the last map update's estimate (None: none yet)."""
        if not self._index or self.values is None:
            return None
        return self.log.subset(np.asarray(self._index)).with_poses(self._poses.sensor_poses(self.values))

    def score(self, grid, labels, observed) -> dict | None:
        """Held-out scan prediction of a map (within1 / within2 / median_err / n_beams), None without scans."""
        held = self.scans()
        return None if held is None else held_out_prediction(held, grid, labels, observed)


@dataclass
class OnlineRunResult:
    poses: np.ndarray
    updates: list[dict]
    mapper: OnlineMapper
    out: Path
    cpu_seconds: float
    held_out: HeldOut


def online_scan_to_map(scans: LaserScans, *, out: Path, config: MappingConfig | None = None, odometry: str = "auto",
                       update_every: int = 10, update_iters: int | None | str = "auto", progress: bool = True,
                       front_end: FrontEnd | None = None, hold_out: int = 0,
                       on_update: Callable[[dict, OnlineMapper, HeldOut], None] | None = None,
                       map_updates: list | None = None) -> OnlineRunResult:
    """Run the front end over `scans`, update an OnlineMapper every `update_every` key scans, write `out`.

    config: the mapping settings (default `online_config()`, `slam-ogm run --online`'s); config.max_seconds
    is the budget of the first and the last solve, a tenth of it each update's. A beam model that config
    calibrates (`MappingConfig.calibrates`) is fitted to the scans of the first update, and again as they
    grow tenfold (`OnlineMapper(calibrate=True)`: what an online run has by then). config.seed is also
    the front end's (its synthetic odometry noise).

    hold_out K > 0: every K-th scan goes through the front end but not into the map, and every
    update's row scores the map on them ("held_out": held-out scan prediction).
    on_update(row, mapper, held_out) is called after each update's files are written (row: its
    online.json entry).
    map_updates: each update's map is appended to it as a `maps.bag.MapUpdate` (`--out-bag`'s), whose Path is
    the poses that update mapped, as the estimate it followed placed them (before a loop closure, not the
    final ones), stamped as the log's scans they are of.
    """
    cpu0 = time.process_time()
    out = ensure_dir(Path(out))
    print(f"{scans.name}: {scans.n_scans} scans; online: map updated every {update_every} key scans")
    config = config if config is not None else online_config()
    method = config.method
    front_end = front_end or incremental_front_end(scans, config.seed, odometry=odometry)
    mapper = OnlineMapper(config, update_iters=update_iters, update_seconds=config.max_seconds / 10.0,
                          calibrate=config.calibrates())
    snapshots = Snapshots(out / "online")
    held = HeldOut(scans, hold_out)
    updates: list[dict] = []
    bar = tqdm(total=scans.n_scans, desc="online", unit="scan", disable=not progress, leave=False)
    last_update_at = 0
    step = None
    mapped: list[int] = []  # the log's index of each scan the mapper holds, in its registration order
    encoded: list[str] = []  # each update's online.json row, encoded once (not all of them again at every update)

    def do_update(step: FrontEndStep, full: bool = False) -> None:
        values = step.estimate  # a read costs O(key scans): once per update
        calibrated = mapper.calibration
        report = mapper.update(values, full=full)
        if mapper.calibration is not calibrated:
            tqdm.write(describe_calibration(mapper.calibration, f"the {report.scans} scans so far"))
        m = mapper.map()
        row = {"scans": report.scans, "key_scans": step.key_scans, "cpu_seconds": report.cpu_seconds,
               "rays_retraced": report.rays_retraced, "scans_retraced": report.scans_retraced,
               "trace_cpu_seconds": report.trace_seconds, "solve_cpu_seconds": report.solve_seconds,
               "energy": report.energy, "bound": report.bound, "closures": step.closures,
               "grid": [m.grid.nx, m.grid.ny], "refit": report.refit, "final": full}
        held.values = values
        if hold_out:
            row["held_out"] = held.score(m.grid, m.labels, m.observed)
        snapshots.add(m.grid, m.labels, m.observed)
        if map_updates is not None:
            map_updates.append(snapshot(m.grid, m.labels, m.marginals, m.observed, n_scans=report.scans,
                                        poses=mapper.sensor_poses(values), scan_index=mapped))
        # the last map with the mapper's session beside it (OnlineMapper.load goes on from it)
        (mapper.save if full else mapper.save_map)(out / f"{method}_estimated")
        updates.append(row)
        encoded.append(json.dumps(jsonable(row), allow_nan=False))
        _write_online_json(out / "online.json", method, update_every, encoded)
        bar.set_postfix_str(f"closures {step.closures} updates {len(updates)} E {report.energy:.4g}", refresh=False)
        if on_update is not None:
            on_update(row, mapper, held)

    try:
        for step in front_end.steps:
            bar.update(1)
            if held.is_held[step.scan]:
                held.add(step)
            else:
                mapped.append(step.scan)
                mapper.add_scan(step.key, np.where(scans.valid[step.scan], scans.ranges[step.scan], np.nan),
                                scans.angles, max_range=scans.max_range, min_range=scans.min_range,
                                relative=None if step.is_key else step.relative)
            if step.is_key and step.key_scans - last_update_at >= update_every:
                last_update_at = step.key_scans
                do_update(step)
        if step is None:
            return OnlineRunResult(np.zeros((0, 3)), [], mapper, out, 0.0, held)
        do_update(step, full=True)  # the last map: solved cold with the offline budget, as `run` would
    finally:
        bar.close()
    poses = front_end.final_poses()
    write_trajectory(out / "trajectory_estimated.txt", poses, scans.timestamps)
    snapshots.write_gif(out / "online.gif")
    _save_ism_map(out / "ism_estimated", scans, poses, mapper, held, config)
    cpu = time.process_time() - cpu0
    _report(out, updates, update_every, cpu, mapper.map(), front_end.report(poses), method)
    return OnlineRunResult(poses=poses, updates=updates, mapper=mapper, out=out, cpu_seconds=cpu, held_out=held)


def _write_online_json(path: Path, method: str, update_every: int, rows: list[str]) -> None:
    """OUT/online.json, {"method", "update_every", "updates": [row, ...]}, from rows already encoded, atomically: a
    pretty-printed rewrite of every row at every update cost 1.4 CPU s over 158 updates (rows like the 20-minute
    cave run's), against 0.07."""
    head = json.dumps({"method": method, "update_every": update_every})[:-1]
    with atomic_output(path, "w") as f:
        f.write(head + ', "updates": [\n' + ",\n".join(rows) + "\n]}\n")


def _save_ism_map(prefix: Path, scans: LaserScans, poses: np.ndarray, mapper: OnlineMapper, held: HeldOut,
                  config: MappingConfig) -> None:
    """The ISM's map beside the online one, from the final poses, on the mapper's grid and usable range. Its
    energy is under the paper's PCSM, as online runs have always reported it, and its rays end at their
    readings whatever the run's model."""
    m = mapper.map()
    ism_config = replace(for_method(config, "ism"), model=SensorModel(kind="pcsm"), usable_range=mapper.usable_range)
    mapped = ~held.is_held
    ism = run_solver(build_graph(scans.with_poses(poses).subset(mapped), ism_config, m.grid), ism_config)
    save_map(prefix, m.grid, ism.labels, m.observed, probabilities=ism.marginals, result=ism,
             extra={"poses": poses[mapped]})


def _report(out: Path, updates: list[dict], update_every: int, cpu: float, m, poses_report: dict,
            method: str) -> None:
    """OUT/report.json (the updates' CPU, the final map's energy, the trajectory's figures) and its summary."""
    cpu_updates = [u["cpu_seconds"] for u in updates]
    report = {"online": {"updates": len(updates), "update_every": update_every, "cpu_seconds": cpu,
                         "update_cpu_median": float(np.median(cpu_updates)),
                         "update_cpu_p95": float(np.percentile(cpu_updates, 95)),
                         "energy": m.energy, "bound": m.bound},
              "poses": poses_report}
    write_json(out / "report.json", report)
    pr = report["poses"]
    print(f"online trajectory: ATE RMSE {pr['ate_rmse_online_m']:.3f} m, {pr['key_scans']} key scans, "
          f"{pr['loop_closures']} loop closures kept, {pr['loop_closures_rejected']} rejected")
    print(f"{len(updates)} map updates, median {report['online']['update_cpu_median']:.2f} s, "
          f"p95 {report['online']['update_cpu_p95']:.2f} s CPU; whole run {cpu:.1f} s CPU; final energy "
          f"{m.energy:.6g}" + ("" if math.isnan(m.bound) else f", bound {m.bound:.6g}"))
    print(f"wrote {out}/: online.json, online/*.png, online.gif, trajectory_estimated.txt, "
          f"{method}_estimated.* (and its mapper's {method}_estimated.session/), ism_estimated.*, report.json")
