"""Bodies of the `slam-ogm` sub-commands: argument objects in, API calls, files and a summary out."""

from __future__ import annotations

import math


from ..errors import UserError
from .progress import SolverProgress


def mapping_config(args):
    from ..config import MappingConfig
    from ..models import SensorModel

    options = {}
    if getattr(args, "step", None) is not None:
        options["alpha"] = args.step
    return MappingConfig(resolution=args.resolution, margin=args.margin, usable_range=args.usable_range,
                         max_cells=args.max_cells, method=args.method,
                         model=SensorModel(kind=args.model, sigma=args.sigma), max_iters=args.iters,
                         max_seconds=args.seconds, seed=args.seed, gap_tol=args.gap, options=options)


def load_world_arg(args_world, size):
    from ..datasets.worlds import load_world

    return load_world(args_world, size=None if size is None else tuple(size))


def cmd_simulate(args) -> int:
    from ..datasets.carmen_writer import write_carmen
    from ..datasets.simulated import LaserConfig, simulate

    world = load_world_arg(args.world, args.world_size)
    scans = simulate(world, seconds=args.seconds, seed=args.seed, laser=LaserConfig(noise_sigma=args.noise))
    write_carmen(args.out, scans)
    print(f"wrote {args.out}: {scans.n_scans} scans, {scans.n_rays} readings of world {world.name!r} "
          f"({world.size[0]:g} x {world.size[1]:g} m)")
    return 0


def load_scans(args):
    """The log's scans, with the poses that --poses asks for."""
    from ..datasets.carmen import read_carmen

    log = read_carmen(args.log, strict=args.strict, max_range=args.max_range, laser_offset=args.laser_offset)
    scans = log.scans
    if log.summary.n_malformed or log.summary.n_unknown or log.summary.truncated:
        print(log.summary.describe())
    if args.poses == "log":
        return scans
    if args.poses == "estimate":
        from ..poses.estimate import estimate_poses

        if scans.odometry is not None and not scans.has_independent_odometry:
            raise UserError(f"{args.log}: its odometry fields repeat its (corrected) poses, so there is no "
                            "independent motion prior to estimate from: use --poses log, or 'slam-ogm run LOG "
                            "--odometry synthetic' to estimate from noisy odometry and score against these poses")
        est = estimate_poses(scans)
        print(f"estimated {scans.n_scans} poses with kiss-icp + gtsam "
              f"({est.n_loop_closures} loop closures)")
        return scans.with_poses(est.poses)
    from ..datasets.trajectory import read_trajectory

    poses, _ = read_trajectory(args.poses, n_scans=scans.n_scans)
    return scans.with_poses(poses)


def summarise(result, graph, seconds: float) -> str:
    parts = [f"{result.method}: energy {result.energy:.6g}"]
    if not math.isnan(result.bound):
        parts.append(f"bound {result.bound:.6g}")
        parts.append(f"gap {100 * result.gap:.4g} %")
    parts.append(f"{graph.n_rays} rays, {graph.n_edges} edges, {seconds:.2f} s")
    return ", ".join(parts)


def cmd_map(args) -> int:
    from ..mapio import grid_from_yaml, save_map
    from ..pipeline import build_graph, run_solver

    config = mapping_config(args)
    truth_world = load_world_arg(args.truth, args.world_size) if args.truth else None
    scans = load_scans(args)
    grid = grid_from_yaml(args.grid) if args.grid else None
    graph = build_graph(scans, config, grid)
    with SolverProgress(config.method, config.max_seconds) as bar:
        result = run_solver(graph, config, callback=bar.update)
    metrics = None
    if truth_world is not None:
        from ..metrics import map_metrics

        metrics = map_metrics(result.labels, truth_world.rasterise(graph.grid), graph.observed)
    paths = save_map(args.out, graph.grid, result.labels, graph.observed, probabilities=result.marginals,
                     result=result, extra={"poses": scans.poses})
    print(summarise(result, graph, result.cpu_seconds))
    if metrics is not None:
        print(f"against {truth_world.name}: accuracy {metrics['accuracy']:.4f}, occupied F1 {metrics['f1']:.4f}")
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return 0


def cmd_run(args) -> int:
    from .scan_to_map import scan_to_map

    truth_world = None
    if args.log is None:
        from ..datasets.simulated import simulate

        truth_world = load_world_arg(args.world, args.world_size)
        scans = simulate(truth_world, seconds=args.sim_seconds, seed=args.seed)
    else:
        from ..datasets.carmen import read_carmen

        scans = read_carmen(args.log, laser_offset=args.laser_offset).scans
    if args.online:
        from .online_run import online_scan_to_map

        online_scan_to_map(scans, out=args.out, method=args.method, resolution=args.resolution, budget=args.budget,
                           seed=args.seed, odometry=args.odometry, update_every=args.update_every)
        return 0
    scan_to_map(scans, out=args.out, method=args.method, resolution=args.resolution, budget=args.budget,
                seed=args.seed, odometry=args.odometry, truth_world=truth_world)
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    run_demo(out=args.out, world=load_world_arg(args.world, args.world_size), sim_seconds=args.sim_seconds,
             budget=args.budget, resolution=args.resolution, seed=args.seed)
    return 0


def cmd_experiment(args) -> int:
    from .experiment import run_experiment

    split = lambda text: None if text is None else [t.strip() for t in text.split(",") if t.strip()]  # noqa: E731
    run_experiment(out=args.out, budget=args.budget, quick=args.quick, datasets=split(args.datasets),
                   methods=split(args.methods), resolution=args.resolution, seed=args.seed)
    return 0


def cmd_bench(args) -> int:
    from ..atomic import ensure_dir, write_json
    from .bench import run_bench

    ensure_dir(args.json.parent)  # fail before the benchmark, not after it
    if args.online_only:
        from .bench_online import bench_online, format_online

        figures = {"online": bench_online(quick=args.quick, method=args.online_method, budget=args.budget)}
        print("\n".join(["| figure | value | target |", "|---|---|---|"] + format_online(figures["online"])))
    else:
        figures = run_bench(repeats=args.repeats, quick=args.quick, solvers=args.solvers, budget=args.budget,
                            poses=args.poses, online=args.online, online_method=args.online_method)
    write_json(args.json, figures)
    print(f"wrote {args.json}")
    return 0
