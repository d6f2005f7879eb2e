"""`slam-ogm run`: poses estimated from the scans (kiss-icp + gtsam), then mapped, offline or online; its session."""

from __future__ import annotations

from ...core.errors import UserError
from ...mapping.session import join_scans
from ...sim.simulator import simulate
from ...solvers.warmup import compiling_ahead
from ..configure import mapping_config
from ..maprun import solver_jobs
from ..online_run import online_scan_to_map
from ..options import RUN_DEFAULTS
from ..resume import resume_run, save_run_session
from ..scan_to_map import scan_to_map, sessions_to_map
from .common import load_world_arg, read_recording_arg, write_map_bag_arg


def execute(args) -> int:
    if len(args.logs) > 1:
        return _run_sessions(args)
    if args.initial:
        raise UserError("--initial places the logs after the first in the first one's frame: give two logs or more")
    args.log = args.logs[0] if args.logs else None
    if args.hold_out and not args.online:
        raise UserError("--hold-out applies to 'run --online' (use 'slam-ogm map --hold-out K' for one map)")
    resumed = _resumed(args)
    # bad mapping options fail here, before the log is read
    config = mapping_config(args, resumed.config if resumed else RUN_DEFAULTS)
    with compiling_ahead(solver_jobs(config)):  # on a first run after an install: while the poses are estimated
        scans, truth_world, odometry, mount = _scans(args, config.seed)
        if resumed:
            scans = join_scans(resumed.scans, scans, what=str(args.log))
            print(f"resuming {resumed.path}: {resumed.scans.n_scans} scans saved, {scans.n_scans} in all")
            odometry = resumed.settings.get("odometry", odometry) if args.odometry == "auto" else odometry
        if args.online:
            _run_online(args, config, scans, odometry, mount)
        else:
            result = scan_to_map(scans, out=args.out, config=config, odometry=odometry, truth_world=truth_world)
            if args.out_bag is not None:
                write_map_bag_arg(args.out_bag, result.map_arrays[f"{config.method}_estimated"], scans, mount,
                                  trajectory=result.poses)
    logs = ([] if resumed is None else list(resumed.settings.get("logs", []))) + \
        [str(args.log) if args.log is not None else f"simulated {args.world}"]
    path = save_run_session(args.out, scans, config, {"logs": logs, "odometry": odometry, "online": args.online,
                                                      "update_every": args.update_every, "hold_out": args.hold_out})
    print(f"wrote {path}/ (for --resume)")
    return 0


def _run_sessions(args) -> int:
    """`run A B ...`: the logs joined in one pose graph and mapped as one (`scan_to_map.sessions_to_map`)."""
    for flag, given in (("--online", args.online), ("--resume", args.resume is not None),
                        ("--hold-out", args.hold_out is not None)):
        if given:
            raise UserError(f"{flag} runs one log: several logs are joined offline, in one pose graph")
    if args.initial and len(args.initial) != len(args.logs) - 1:
        raise UserError(f"--initial is given {len(args.initial)} times for {len(args.logs)} logs: give it once for "
                        f"each log after the first ({len(args.logs) - 1}), in order, or not at all")
    config = mapping_config(args, RUN_DEFAULTS)  # bad mapping options fail here, before any log is read
    with compiling_ahead(solver_jobs(config)):
        read = [_scans(args, config.seed, log) for log in args.logs]
        sessions = [scans for scans, _, _, _ in read]
        _name_sessions(sessions, args.logs)
        result = sessions_to_map(sessions, args.initial or None, out=args.out, config=config,
                                 odometry=[odometry for _, _, odometry, _ in read])
        if args.out_bag is not None:
            write_map_bag_arg(args.out_bag, result.map_arrays[f"{config.method}_estimated"], result.scans,
                              read[0][3], trajectory=result.scans.poses)
    return 0


def _name_sessions(sessions, logs) -> None:
    """Each session by its log's name, or by its path where two logs have one name."""
    names = [s.name or str(log) for s, log in zip(sessions, logs)]
    for s, log, name in zip(sessions, logs, names):
        s.name = str(log) if names.count(name) > 1 else name


def _resumed(args):
    """The session `--resume DIR` names (None without)."""
    if args.resume is None:
        return None
    if args.log is None:
        raise UserError("--resume goes on with a log: give LOG (a simulated run has nothing to go on with)")
    if args.config is not None:
        raise UserError("--resume maps with the saved session's config (give options beside it to override it); "
                        "not with --config")
    resumed = resume_run(args.resume, args.out)
    if bool(resumed.settings.get("online")) != bool(args.online):
        raise UserError(f"{resumed.path}: saved by an {'online' if resumed.settings.get('online') else 'offline'} "
                        f"run: resume it {'with' if resumed.settings.get('online') else 'without'} --online")
    args.max_range = resumed.scans.max_range  # the saved laser's (run has no --max-range), not one guessed anew
    if args.hold_out is None:
        args.hold_out = resumed.settings.get("hold_out")
    return resumed


def _scans(args, seed: int, log=None):
    """(scans, the world they were simulated in or None, the odometry rule, the laser's mount) of the run (of `log`
    rather than args.log, when given)."""
    log = args.log if log is None else log
    if log is None:
        world = load_world_arg(args.world, args.world_size)
        return simulate(world, seconds=args.sim_seconds, seed=seed), world, args.odometry, (0.0, 0.0, 0.0)
    rec = read_recording_arg(args, log)
    if rec.is_bag and not rec.summary.pose_source:
        raise UserError(f"{log}: the bag has no odometry or pose topic to start the estimate from or "
                        "score it against (--pose-topic, --odom-topic)")
    odometry = args.odometry
    if rec.poses_are_odometry and args.odometry == "auto":
        odometry = "log"  # a robot's bag: its wheel odometry is the prior, and the only reference
    return rec.scans, None, odometry, rec.mount


def _run_online(args, config, scans, odometry, mount) -> None:
    updates = [] if args.out_bag is not None else None  # one OccupancyGrid (one byte a cell) and Path an update
    online = online_scan_to_map(scans, out=args.out, config=config, odometry=odometry,
                                update_every=args.update_every, hold_out=args.hold_out or 0, map_updates=updates)
    if args.out_bag is not None:
        write_map_bag_arg(args.out_bag, updates, scans, mount, trajectory=online.poses)
