"""`slam-ogm map`: a log's scans traced into the ray graph and solved; the map's four files, its session (and a bag)."""

from __future__ import annotations

import sys

from ...core.errors import UserError
from ...eval.map_metrics import quality_metrics
from ...eval.scan_prediction import BLOCKS_PER_PERIOD, split_hold_out
from ...io.signals import deferred_signals
from ...mapping.pipeline import build_graph, grid_for, noisy_no_returns_note
from ...mapping.record import map_record
from ...mapping.session import join_scans
from ...maps.files import grid_from_yaml
from ...solvers.warmup import compiling_ahead
from ..configure import mapping_config
from ..distributed_map import as_run_on_workers, check_distributable, distributed_arg, solve_on_workers
from ..maprun import describe_calibration, run_calibration, solve, solver_jobs
from ..options import MAP_DEFAULTS
from ..resume import resume_map, save_map_session
from .common import load_scans, load_world_arg, publish_map, read_recording_arg, summarise, write_map_bag_arg


def execute(args) -> int:
    resumed = _resumed(args)
    config = mapping_config(args, resumed.config if resumed else MAP_DEFAULTS)
    if distributed_arg(args):  # refused before the log is read and the model calibrated
        check_distributable(config.method, config.solver_options())
    given = config  # what the session keeps: a resume fits the model to every scan again, as one log would
    # on a first run after an install, a child compiles the solver while the log is read and the sample traced
    with compiling_ahead(solver_jobs(config)):
        truth_world = load_world_arg(args.truth, args.world_size) if args.truth else None
        rec = read_recording_arg(args, args.log)
        scans = load_scans(args, rec)
        if resumed:
            scans = join_scans(resumed.scans, scans, what=str(args.log))
            print(f"resuming {resumed.path}: {resumed.scans.n_scans} scans saved, {scans.n_scans} in all")
        every_scan = scans
        if args.hold_out or args.hold_out_blocks:
            scans, held = split_hold_out(scans, args.hold_out, blocks=args.hold_out_blocks)
            what = (f"every {args.hold_out}th scan" if args.hold_out else
                    f"blocks of {args.hold_out_blocks} scans (about 1 in {BLOCKS_PER_PERIOD})")
            print(f"holding out {what}: mapping {scans.n_scans}, {held.n_scans} held out "
                  f"(score them with 'slam-ogm evaluate {args.out}.yaml --log {args.log}')")
        if note := noisy_no_returns_note(scans, config):
            print(note)
        grid = grid_from_yaml(args.grid) if args.grid else grid_for(scans, config)
        start_map = None
        if config.calibrates():
            calibration = run_calibration(scans, config, grid)
            config = config.with_fitted_model(calibration.model, calibration.summary())
            print(describe_calibration(calibration))
            start_map, calibration.start_map = calibration.start_map, None
        if args.workers or args.scheduler:  # the graph only ever in pieces, one a worker: `graph` is a DistributedMap
            config = as_run_on_workers(config)
            graph, result = solve_on_workers(scans, config, grid, args.workers, args.scheduler)
        else:
            graph = build_graph(scans, config, grid)
            result = solve(graph, config, start_map=start_map)
            del start_map
    metrics = None
    if truth_world is not None:
        metrics = quality_metrics(result.labels, truth_world.rasterise(graph.grid), graph.observed,
                                  shape=graph.grid.shape)
    if args.values == "probability" and result.marginals is None:
        print(f"note: {result.method} gave no occupancy probabilities: --values probability writes its labels as "
              "P = 1 (occupied) and 0 (free) (ism, bp-sum, bp-max and mh always give them; dd and srmp with a model "
              "calibrated on the log)", file=sys.stderr)
    paths = publish_map(args.out, graph.grid, result.labels, graph.observed, probabilities=result.marginals,
                        result=result, extra={"poses": scans.poses}, values=args.values,
                        record=map_record(config, graph.grid, log=args.log, poses=args.poses, grid_from=args.grid,
                                          max_range=args.max_range, laser_offset=args.laser_offset,
                                          hold_out=args.hold_out, hold_out_blocks=args.hold_out_blocks,
                                          scan_topic=args.scan_topic, odom_topic=args.odom_topic,
                                          pose_topic=args.pose_topic,
                                          resumed_from=None if resumed is None else str(resumed.path)))
    session = save_map_session(args.out, every_scan, given, _settings(args, resumed), paths["npz"])
    if args.out_bag is not None:
        write_map_bag_arg(args.out_bag, (graph.grid, result.labels, result.marginals, graph.observed), scans,
                          rec.mount, values=args.values)
    with deferred_signals(deliver=False):  # the map is complete: an interrupt now has nothing left to stop
        print(summarise(result, graph))
        if metrics is not None:
            print(f"against {truth_world.name}: accuracy {metrics['accuracy']:.4f}, occupied F1 {metrics['f1']:.4f} "
                  f"(within 1 cell {metrics['f1_tol1']:.4f}, 2 cells {metrics['f1_tol2']:.4f})")
        print("wrote " + ", ".join(str(p) for p in paths.values()) + f" and {session}/ (for --resume)")
    return 0


def _resumed(args):
    """The session `--resume PREFIX` names (None without), its reading options and hold-out taken where the
    command line gives none."""
    if args.resume is None:
        return None
    if args.config is not None:
        raise UserError("--resume maps with the saved session's config (give options beside it to override it); "
                        "not with --config")
    if args.poses == "estimate":
        raise UserError("--resume with --poses estimate would estimate the new log's poses alone, in a frame of "
                        "their own: give --poses log or a trajectory, or resume a 'slam-ogm run' (run --resume)")
    resumed = resume_map(args.resume, args.out)
    saved = resumed.settings
    if args.max_range is None:
        args.max_range = resumed.scans.max_range  # the saved laser's, not one guessed from the new log alone
    if args.hold_out is None and args.hold_out_blocks is None:
        args.hold_out, args.hold_out_blocks = saved.get("hold_out"), saved.get("hold_out_blocks")
    return resumed


def _settings(args, resumed) -> dict:
    logs = ([] if resumed is None else list(resumed.settings.get("logs", []))) + [str(args.log)]
    return {"logs": logs, "poses": str(args.poses), "hold_out": args.hold_out, "hold_out_blocks": args.hold_out_blocks}
