"""Bodies of the `slam-ogm` sub-commands: argument objects in, API calls, files and a summary out."""

from __future__ import annotations

import json
import math

from ..core.errors import UserError


def method_options(args) -> dict:
    """The per-method flags given on the command line, as option overrides of `args.method`.

    A flag of an option the method lacks is a UserError (one line, exit 2).
    """
    from ..solvers import get_method
    from .cli import method_option_flags

    method = get_method(args.method)
    mine = {f.name for f in method.free_fields()}
    options = {}
    for name, entry in method_option_flags().items():
        value = getattr(args, "opt_" + name, None)
        if value is None:
            continue
        if name not in mine:
            raise UserError(f"{entry['flag']} does not apply to method {method.name} "
                            f"(it is an option of {', '.join(entry['methods'])})")
        options[name] = value
    return options


def model_arg(args):
    """The sensor model of --model, --hit-shape, --sigma and --model-params (a file's parameters as they are;
    a beam model without one is calibrated on the log by the command, `maprun.calibrates`)."""
    if args.model_params is not None and args.model != "beam":
        raise UserError(f"--model-params holds beam model parameters: it does not apply to --model {args.model}")
    if args.model_params is None:
        return sensor_model_arg(args.model, args.hit_shape, sigma=args.sigma)
    from ..mapping.calibrate import read_model_params

    model = read_model_params(args.model_params)
    if args.hit_shape is not None and args.hit_shape != model.hit_shape:
        raise UserError(f"--hit-shape {args.hit_shape}: {args.model_params} was calibrated for the "
                        f"{model.hit_shape} shape; calibrate again with --hit-shape {args.hit_shape}")
    return model


def mapping_config(args):
    """The MappingConfig of a `map`-like command, checked before any data is read."""
    from ..mapping.config import MappingConfig
    from ..solvers import bounded_methods, get_method

    if args.gap is not None and not get_method(args.method).bounded:
        raise UserError(f"--gap does not apply to method {args.method}: it has no lower bound "
                        f"(methods with one: {', '.join(bounded_methods())})")
    model = model_arg(args)
    config = MappingConfig(resolution=args.resolution, margin=args.margin, usable_range=args.usable_range,
                           max_cells=args.max_cells, min_chord=args.min_chord, method=args.method,
                           model=model, max_iters=args.iters,
                           max_seconds=args.seconds, seed=args.seed, gap_tol=args.gap or 0.0,
                           converge_tol=args.converge, converge_window=args.window, options=method_options(args))
    config.solver_options()  # bad values fail here, before the log is read
    config.stop()
    return config


def load_world_arg(args_world, size):
    from ..sim.worlds import load_world

    return load_world(args_world, size=None if size is None else tuple(size))


def write_recording(path, scans, mount=(0.0, 0.0, 0.0)) -> str:
    """Write scans as a ROS bag or a CARMEN log, told by the path; returns a note for the user ('' if none)."""
    from ..io.ros.common import is_bag

    if is_bag(path) or path.suffix.lower() in (".mcap", ".db3", ".bag"):
        from ..io.ros.writer import write_bag

        info = write_bag(path, scans, mount=mount)
        return (f"; {info['stamps']}" if info["stamps"] else "") + \
            " (topics " + ", ".join(f"{t} {n}" for t, n in info["topics"].items()) + ")"
    from ..io.carmen.writer import write_carmen

    write_carmen(path, scans, mount=mount)
    return ""


def cmd_simulate(args) -> int:
    from ..sim.simulator import LaserConfig, simulate

    world = load_world_arg(args.world, args.world_size)
    multiplicative = args.noise_model == "multiplicative"
    if multiplicative and not args.noise < 1:
        raise UserError(f"--noise {args.noise:g} with --noise-model multiplicative is a fraction of the range: "
                        "use a value below 1 (e.g. 0.05 for 5 %)")
    laser = LaserConfig(n_beams=args.beams, noise_sigma=0.0 if multiplicative else args.noise,
                        noise_frac=args.noise if multiplicative else 0.0)
    scans = simulate(world, seconds=args.seconds, seed=args.seed, laser=laser, pose_noise=tuple(args.pose_noise))
    note = write_recording(args.out, scans)
    print(f"wrote {args.out}: {scans.n_scans} scans, {scans.n_rays} readings of world {world.name!r} "
          f"({world.size[0]:g} x {world.size[1]:g} m){note}")
    return 0


def read_recording_arg(args, path):
    """The Recording (CARMEN log or ROS bag) at `path`, read with the command's options."""
    from ..io.recorded import read_recording

    rec = read_recording(path, strict=getattr(args, "strict", False), max_range=getattr(args, "max_range", None),
                         laser_offset=getattr(args, "laser_offset", None), scan_topic=getattr(args, "scan_topic", None),
                         odom_topic=getattr(args, "odom_topic", None), pose_topic=getattr(args, "pose_topic", None))
    print(rec.summary.headline())
    if rec.problems:
        print(rec.summary.describe())
    return rec


def load_scans(args, rec=None):
    """The log's scans, with the poses that --poses asks for."""
    rec = read_recording_arg(args, args.log) if rec is None else rec
    scans = rec.scans
    if args.poses == "log":
        if rec.is_bag and not rec.summary.pose_source:
            raise UserError(f"{args.log}: the bag has no odometry or pose topic, so it has no poses to map with: "
                            "use --poses estimate, --poses FILE or --pose-topic")
        return scans
    if args.poses == "estimate":
        from ..poses.estimate import estimate_poses

        if scans.odometry is not None and not scans.has_independent_odometry and not rec.poses_are_odometry:
            raise UserError(f"{args.log}: its odometry fields repeat its (corrected) poses, so there is no "
                            "independent motion prior to estimate from: use --poses log, or 'slam-ogm run LOG "
                            "--odometry synthetic' to estimate from noisy odometry and score against these poses")
        est = estimate_poses(scans)
        print(f"estimated {scans.n_scans} poses with kiss-icp + gtsam "
              f"({est.n_loop_closures} loop closures)")
        return scans.with_poses(est.poses)
    from ..io.trajectory import read_trajectory

    poses, _ = read_trajectory(args.poses, n_scans=scans.n_scans)
    return scans.with_poses(poses)


def summarise(result, graph) -> str:
    parts = [f"{result.method}: energy {result.energy:.6g}"]
    if not math.isnan(result.bound):
        parts.append(f"bound {result.bound:.6g}")
        parts.append(f"gap {100 * result.gap:.4g} %")
    wall = float(result.trace[-1, 1]) if len(result.trace) else 0.0
    stopped = result.info.get("stopped_by")
    parts.append(f"{graph.n_rays} rays, {graph.n_edges} edges, {wall:.2f} s ({result.cpu_seconds:.2f} CPU s)"
                 + (f", stopped by {stopped}" if stopped else ""))
    return ", ".join(parts)


def publish_map(prefix, *args, **kwargs) -> dict:
    """save_map as a command's last act: an interrupt that arrives while the map is published
    (held until the set is whole) or after it does not turn a complete map into a failure."""
    import sys

    from ..io.atomic import published
    from ..maps.files import save_map

    try:
        paths = save_map(prefix, *args, **kwargs)
    except KeyboardInterrupt as exc:
        if published(exc) is None:
            raise  # came before the commit: nothing was published, the temp files are gone
        print(f"note: the interrupt came after {prefix}.* had been written whole; kept it", file=sys.stderr)
        paths = {p.suffix[1:]: p for p in published(exc)}
    return paths


def cmd_map(args) -> int:
    from ..io.atomic import deferred_signals
    from ..mapping.pipeline import build_graph, grid_for
    from ..mapping.record import map_record
    from ..maps.files import grid_from_yaml
    from ..solvers.warmup import compiling_ahead
    from .maprun import calibrates, describe_model, run_calibration, solve, solver_jobs

    config = mapping_config(args)
    # on a first run after an install, a child compiles the solver while the log is read and the sample traced
    with compiling_ahead(solver_jobs(config, calibrating=args.model_params is None)):
        truth_world = load_world_arg(args.truth, args.world_size) if args.truth else None
        rec = read_recording_arg(args, args.log)
        scans = load_scans(args, rec)
        if args.hold_out:
            from ..eval.scan_prediction import split_hold_out

            scans, held = split_hold_out(scans, args.hold_out)
            print(f"holding out every {args.hold_out}th scan: mapping {scans.n_scans}, {held.n_scans} held out "
                  f"(score them with 'slam-ogm evaluate {args.out}.yaml --log {args.log}')")
        grid = grid_from_yaml(args.grid) if args.grid else grid_for(scans, config)
        if calibrates(config) and args.model_params is None:
            config.model = run_calibration(scans, config, grid).model
            print("calibrated the beam model on this log: " + describe_model(config.model))
        graph = build_graph(scans, config, grid)
        result = solve(graph, config)
    metrics = None
    if truth_world is not None:
        from ..eval.map_metrics import quality_metrics

        metrics = quality_metrics(result.labels, truth_world.rasterise(graph.grid), graph.observed,
                                  shape=graph.grid.shape)
    paths = publish_map(args.out, graph.grid, result.labels, graph.observed, probabilities=result.marginals,
                        result=result, extra={"poses": scans.poses},
                        record=map_record(config, graph.grid, log=args.log, poses=args.poses, grid_from=args.grid,
                                          max_range=args.max_range, laser_offset=args.laser_offset,
                                          hold_out=args.hold_out, scan_topic=args.scan_topic,
                                          odom_topic=args.odom_topic, pose_topic=args.pose_topic))
    if args.out_bag is not None:
        write_map_bag_arg(args.out_bag, (graph.grid, result.labels, result.marginals, graph.observed), scans,
                          rec.mount)
    with deferred_signals(deliver=False):  # the map is complete: an interrupt now has nothing left to stop
        print(summarise(result, graph))
        if metrics is not None:
            print(f"against {truth_world.name}: accuracy {metrics['accuracy']:.4f}, occupied F1 {metrics['f1']:.4f} "
                  f"(within 1 cell {metrics['f1_tol1']:.4f}, 2 cells {metrics['f1_tol2']:.4f})")
        print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def cmd_calibrate(args) -> int:
    from ..io.atomic import write_json
    from ..mapping.config import MappingConfig
    from ..mapping.pipeline import grid_for
    from .maprun import describe_model, run_calibration

    scans = load_scans(args)
    config = MappingConfig(resolution=args.resolution, margin=args.margin, usable_range=args.usable_range,
                           max_cells=args.max_cells, min_chord=args.min_chord, seed=args.seed,
                           model=sensor_model_arg("beam", args.hit_shape))
    cal = run_calibration(scans, config, grid_for(scans, config), rounds=args.rounds)
    write_json(args.out, cal.to_json(log=str(args.log), resolution=args.resolution, min_chord=args.min_chord,
                                     cell_sigma=cal.model.cell_sigma, hit_scale=cal.model.hit_scale,
                                     hit_shape=cal.model.hit_shape))
    print(f"beam model of {args.log} at {args.resolution:g} m: {describe_model(cal.model)}")
    print(f"wrote {args.out}")
    return 0


def cmd_evaluate(args) -> int:
    import json

    from ..io.recorded import read_recording
    from .evaluate import evaluate_map, format_figures

    truth_world = None
    if args.truth:
        truth_world = load_world_arg(args.truth, args.world_size)
    elif args.world_size:
        raise UserError("--world-size is the size of the --truth bitmap: give --truth too")
    log = read_recording(args.log, max_range=args.max_range, laser_offset=args.laser_offset)
    figures = evaluate_map(args.map, log.scans, hold_out=args.hold_out, truth_world=truth_world,
                           poses=args.poses)
    if args.json is not None:
        text = json.dumps(figures, sort_keys=False, allow_nan=True)
        if args.json == "-":
            print(text)
            return 0
        from ..io.atomic import write_json

        write_json(args.json, figures)
    print(format_figures(figures))
    return 0


def write_map_bag_arg(path, maps, scans, mount, trajectory=None) -> None:
    """Maps (MapUpdates, or one (grid, labels, marginals, observed) stamped at the last scan), their trajectory
    (default the scan poses) and the scans as a ROS bag."""
    from ..maps.bag import MapUpdate, write_map_bag

    updates = maps if isinstance(maps, list) else [MapUpdate(None, *maps)]
    counts = write_map_bag(path, updates, trajectory=trajectory, scans=scans, mount=mount)
    print(f"wrote {path}: " + ", ".join(f"{t} {n}" for t, n in counts.items()))


def cmd_convert(args) -> int:
    if args.output.resolve() == args.input.resolve():
        raise UserError(f"{args.output}: is the input; write the conversion elsewhere")
    rec = read_recording_arg(args, args.input)
    note = write_recording(args.output, rec.scans, rec.mount)
    scans = rec.scans
    print(f"wrote {args.output}: {scans.n_scans} scans of {scans.n_beams} beams, {scans.n_rays} readings"
          f"{', odometry' if scans.odometry is not None else ''}{', ground truth' if scans.truth is not None else ''}"
          f"{note}")
    return 0


def cmd_run(args) -> int:
    from ..mapping.online import online_config
    from ..solvers.warmup import compiling_ahead
    from .maprun import solver_jobs

    if args.hold_out and not args.online:
        raise UserError("--hold-out applies to 'run --online' (use 'slam-ogm map --hold-out K' for one map)")
    model = model_arg(args)  # bad model options fail here, before the log is read
    # the mapping settings of either run (online_config: the method, the beam model unless one is given)
    jobs = solver_jobs(online_config(args.method, model=model), calibrating=args.model_params is None)
    with compiling_ahead(jobs):  # on a first run after an install: while the poses are estimated
        return _run(args, model)


def _run(args, model) -> int:
    from .scan_to_map import scan_to_map

    truth_world = None
    odometry, mount = args.odometry, (0.0, 0.0, 0.0)
    if args.log is None:
        from ..sim.simulator import simulate

        truth_world = load_world_arg(args.world, args.world_size)
        scans = simulate(truth_world, seconds=args.sim_seconds, seed=args.seed)
    else:
        rec = read_recording_arg(args, args.log)
        scans = rec.scans
        if rec.is_bag and not rec.summary.pose_source:
            raise UserError(f"{args.log}: the bag has no odometry or pose topic to start the estimate from or "
                            "score it against (--pose-topic, --odom-topic)")
        if rec.poses_are_odometry and args.odometry == "auto":
            odometry = "log"  # a robot's bag: its wheel odometry is the prior, and the only reference
        mount = rec.mount
    if args.online:
        from ..maps.bag import snapshot
        from .online_run import online_scan_to_map

        updates = []  # one OccupancyGrid per map update, one byte per cell each

        def keep(row, mapper, _held_out):
            m = mapper.map()
            updates.append(snapshot(m.grid, m.labels, m.marginals, m.observed, n_scans=row["scans"]))

        online = online_scan_to_map(scans, out=args.out, method=args.method, resolution=args.resolution,
                                    budget=args.budget, seed=args.seed, odometry=odometry, model=model,
                                    calibrate=args.model_params is None,
                                    update_every=args.update_every, hold_out=args.hold_out or 0,
                                    on_update=keep if args.out_bag else None)
        if args.out_bag is not None:
            write_map_bag_arg(args.out_bag, updates, scans, mount, trajectory=online.poses)
        return 0
    result = scan_to_map(scans, out=args.out, method=args.method, resolution=args.resolution, budget=args.budget,
                         seed=args.seed, odometry=odometry, truth_world=truth_world, model=model,
                         calibrate=args.model_params is None)
    if args.out_bag is not None:
        write_map_bag_arg(args.out_bag, result.map_arrays[f"{args.method}_estimated"], scans, mount,
                          trajectory=result.poses)
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(out=args.out, world=load_world_arg(args.world, args.world_size), sim_seconds=args.sim_seconds,
             budget=args.budget, resolution=args.resolution, seed=args.seed)
    return 0


def cmd_experiment(args) -> int:
    import shlex
    import sys

    from .experiment import run_experiment

    split = lambda text: None if text is None else [t.strip() for t in text.split(",") if t.strip()]  # noqa: E731
    command = "slam-ogm " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["experiment"] else None
    run_experiment(out=args.out, budget=args.budget, quick=args.quick, datasets=split(args.datasets),
                   methods=split(args.methods), resolution=args.resolution, seed=args.seed, command=command,
                   model=experiment_model(args.model, args.hit_shape))
    return 0


def sensor_model_arg(kind: str, hit_shape: str | None, *, sigma: float | None = None):
    """--model and --hit-shape (and GSM's --sigma) as a SensorModel; --hit-shape is the beam model's alone."""
    from ..model.sensor import SensorModel, hit_shape_fields

    if hit_shape is not None and kind != "beam":
        raise UserError(f"--hit-shape is a beam model option: it does not apply to --model {kind}")
    if kind == "beam":
        return SensorModel(kind="beam", **hit_shape_fields(hit_shape or "normal"))
    return SensorModel(kind=kind) if sigma is None else SensorModel(kind=kind, sigma=sigma)


def experiment_model(name: str, hit_shape: str | None):
    """The experiment's --model and --hit-shape as a SensorModel (None: 'paper', the paper's PCSM)."""
    if name == "paper":
        if hit_shape is not None:
            raise UserError("--hit-shape is a beam model option: it does not apply to --model paper")
        return None
    return sensor_model_arg(name, hit_shape)


def cmd_bench(args) -> int:
    from ..io.atomic import ensure_dir, write_json
    from .bench.core import run_bench

    ensure_dir(args.json.parent)  # fail before the benchmark, not after it
    if args.online_logs is not None and not args.online_only:
        raise UserError("--online-logs applies to --online-only (the full bench runs every online log)")
    if args.large:
        from .bench.large import bench_large, format_large, merge_into

        section = bench_large(repeats=args.repeats, cold_start=args.cold_start)
        print("\n".join(["| figure | value | target |", "|---|---|---|"] + format_large(section)))
        merge_into(args.json, section)
        print(f"wrote 'large_log' into {args.json}")
        return 0
    if args.model_cost:
        from .bench.large import merge_into
        from .bench.models import bench_model_cost, format_model_cost

        section = bench_model_cost(repeats=min(args.repeats, 3) if args.quick else args.repeats)
        print("\n".join(["| figure | value | target |", "|---|---|---|"] + format_model_cost(section)))
        merge_into(args.json, section, key="model_cost")
        print(f"wrote 'model_cost' into {args.json}")
        return 0
    if args.online_only:
        from .bench.online import ONLINE_LOGS, bench_online, format_online

        online = bench_online(quick=args.quick, method=args.online_method, budget=args.budget,
                              logs=args.online_logs or ONLINE_LOGS)
        print("\n".join(["| figure | value | target |", "|---|---|---|"] + format_online(online)))
        from .bench.large import merge_into

        try:  # the logs not run this time keep their figures, as the file's other sections do
            kept = json.loads(args.json.read_text()).get("online", {})
        except (OSError, ValueError):
            kept = {}
        merge_into(args.json, {**kept, **online} if args.online_logs else online, key="online")
        print(f"wrote {args.json}")
        return 0
    else:
        figures = run_bench(repeats=args.repeats, quick=args.quick, solvers=args.solvers, budget=args.budget,
                            poses=args.poses, bags=args.bags, online=args.online, online_method=args.online_method)
    write_json(args.json, figures)
    print(f"wrote {args.json}")
    return 0
