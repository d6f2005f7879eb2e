"""`slam-ogm`: a thin command-line layer over the Python API.

This module builds the parser (one function a sub-command, the shared option groups from
`options`) and runs the command's module (`commands.NAME.execute`), which never imports it back.
Every user mistake ends as one line on stderr and exit status 2; nothing half-written is left behind.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import math
import signal
import sys
from pathlib import Path

from ..core.errors import UserError
from ..core.limits import COORDINATE, Bounds
from ..mapping.config import DEFAULT_RESOLUTION
from ..solvers import DEFAULT_METHOD, METHODS, available_methods
from .distributed_map import WORKERS, add_workers_arg
from .options import (
    BEAMS,
    CPU_SECONDS,
    DEMO_DEFAULTS,
    HOLD_OUT,
    ITERATIONS,
    LASER_OFFSET,
    NOISE,
    RANGE,
    REPEATS,
    RESOLUTION,
    ROUNDS,
    RUN_DEFAULTS,
    SEED,
    SIM_SECONDS,
    WORLD_SIZE,
    Parser,
    add_bag_args,
    add_budget_arg,
    add_grid_args,
    add_hit_shape_arg,
    add_hold_out_args,
    add_mapping_args,
    add_out_bag_arg,
    add_resolution_arg,
    add_resume_arg,
    add_seed_arg,
    add_values_arg,
    add_world_args,
)

HEADING_DEGREES = Bounds(-360.0, 360.0, "deg")  # an initial guess's heading


def _names_of(text: str, known) -> tuple[str, ...]:
    """A comma-separated list of names of `known`, each once, in the order given."""
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"must be a comma-separated list of {', '.join(known)}, got {text!r}")
    return names


def _online_logs(text: str) -> tuple[str, ...]:
    from .bench.online import ONLINE_LOGS  # the bench's modules load only when one of its options is read

    return _names_of(text, ONLINE_LOGS)


def _worker_counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(dict.fromkeys(WORKERS(n.strip()) for n in text.split(",") if n.strip()))
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"must be a comma-separated list of worker counts ({e}), got {text!r}") from None
    if not counts:
        raise argparse.ArgumentTypeError(f"must be a comma-separated list of worker counts, got {text!r}")
    return counts


def _add_log_reading_args(p, *, strict=True):
    """How a log is read: its poses, max range and laser offset ('map' and 'calibrate')."""
    p.add_argument("--poses", default="log",
                   help="'log' (poses written in the log), 'estimate' (kiss-icp + gtsam pose graph), or a "
                   "trajectory file (TUM 't x y z qx qy qz qw' or 'x y theta' per scan)")
    p.add_argument("--max-range", type=RANGE, help="readings at or beyond this are no-returns (default: the log's "
                   "max_range field or PARAM, or the no-return cluster at the top of its readings)")
    if strict:
        p.add_argument("--strict", action="store_true", help="abort on the first malformed log line")
    p.add_argument("--laser-offset", type=LASER_OFFSET, metavar="M",
                   help="laser mounted this far ahead of the robot (default: the log's robot_frontlaser_offset, "
                   "or 0 for a corrected log - odometry fields equal to its poses, as Radish's - whose poses "
                   "are laser poses)")


def _add_simulate(sub):
    p = sub.add_parser("simulate", help="simulate a robot wandering in a world; write a CARMEN log or a ROS bag",
                       description="Drive a simulated robot with a Stage-like wander controller and a SICK-like "
                       "laser; write the scans as CARMEN FLASER lines (poses are ground truth), or, for --out "
                       "RUN.mcap (.db3, .bag), as a ROS bag: /scan, /odom (noisy odometry), /ground_truth, "
                       "/tf_static.")
    add_world_args(p)
    p.add_argument("--seconds", type=SIM_SECONDS, default=120.0, help="simulated time (default 120)")
    p.add_argument("--seed", type=SEED, default=0, help="random seed (default 0)")
    p.add_argument("--noise", type=NOISE, default=0.0,
                   help="range noise sigma: metres (additive) or a fraction of the range (multiplicative)")
    p.add_argument("--noise-model", choices=("additive", "multiplicative"), default="additive",
                   help="additive: reading + N(0, noise); multiplicative: Stage's lasernoise, every reading and "
                   "no-return times N(1, noise), e.g. --noise 0.05 (default additive)")
    p.add_argument("--beams", type=BEAMS, default=181,
                   help="beams per scan over 180 degrees (default 181; the paper's SICK has 361)")
    p.add_argument("--pose-noise", nargs=2, type=NOISE, default=(0.0, 0.0), metavar=("SIGMA_M", "SIGMA_DEG"),
                   help="error of the logged poses (per scan, x/y in metres and heading in degrees); the scans "
                   "are taken from the true poses, as from an imperfect SLAM front end")
    p.add_argument("--out", required=True, type=Path, help="log file to write (.log, or .gz to compress), or a ROS "
                   "bag (.mcap, .db3, .bag)")


def _add_map(sub):
    p = sub.add_parser("map", help="build a map from a log",
                       description="Trace a log's scans into the forward-model factor graph and solve it; "
                       "write PREFIX.pgm/.yaml (ROS map_server), PREFIX.png and PREFIX.npz.")
    p.add_argument("log", type=Path, help="CARMEN log (plain or gzip), e.g. from 'slam-ogm simulate', or a ROS bag")
    add_mapping_args(p)
    add_workers_arg(p)
    p.add_argument("--out", required=True, help="output prefix")
    _add_log_reading_args(p)
    p.add_argument("--grid", type=Path, help="reuse the grid (origin, resolution, size) of another map's .yaml")
    p.add_argument("--truth", help="world of a simulated log (bitmap or built-in name): report map metrics")
    p.add_argument("--world-size", nargs=2, type=WORLD_SIZE, metavar=("W", "H"), help="size of --truth bitmap")
    add_bag_args(p)
    add_out_bag_arg(p)
    add_values_arg(p)
    add_hold_out_args(p, hold_out_help="leave every K-th scan (the K-th, 2K-th, ...) out of the map, for "
                      "'slam-ogm evaluate'; not with --hold-out-blocks")
    add_resume_arg(p, "map")


def _add_calibrate(sub):
    p = sub.add_parser("calibrate", help="fit the beam sensor model to a log; write its parameters as JSON",
                       description="Alternate mapping and fitting (Thrun 2003): a map (the ISM's first, then "
                       "BP-max's), then the beam mixture's weights, noise sigma(r) = sigma0 + sigma1 r and "
                       "short-reading rate by EM; repeated. 'map --model-params FILE' reads the result. "
                       "Calibrate at the resolution you will map at.")
    p.add_argument("log", type=Path, help="CARMEN log (plain or gzip) or a ROS bag")
    _add_log_reading_args(p)
    add_grid_args(p)
    add_hit_shape_arg(p)
    p.add_argument("--rounds", type=ROUNDS, default=2, help="map-and-fit rounds (default 2)")
    add_seed_arg(p)
    add_bag_args(p)
    p.add_argument("--out", required=True, type=Path, help="JSON file to write")


def _add_evaluate(sub):
    p = sub.add_parser("evaluate", help="score a map: energy, held-out scan prediction, F1 against a floor plan",
                       description="Recompute a map's energy for LOG under the model recorded with the map; with "
                       "--hold-out K or --hold-out-blocks B (default: what the map recorded), march every returning "
                       "beam of the held-out scans (every K-th, or blocks of B, about 10 % of the log) through the map "
                       "(unknown = free) and report the share predicted within 1 and 2 cells and the median error "
                       "(m); with --auc, also the ROC AUC of the map's occupancy probabilities on those scans; with "
                       "--truth, the occupied F1 with 0, 1 and 2 cells of tolerance. Prints key=value "
                       "figures on one line.")
    p.add_argument("map", type=Path, help="the map's .yaml (its .npz beside it records the model and hold-out)")
    p.add_argument("--log", required=True, type=Path, help="the CARMEN log or ROS bag the map was built from")
    add_hold_out_args(p, hold_out_help="score the scans 'map --hold-out K' left out (default: what the map "
                      "recorded)", evaluating=True)
    p.add_argument("--truth", help="ground-truth floor plan (bitmap or built-in name) in the log's frame")
    p.add_argument("--world-size", nargs=2, type=WORLD_SIZE, metavar=("W", "H"), help="size of --truth bitmap")
    p.add_argument("--poses", default="log", help="'log' or a trajectory file, as the map was made with")
    p.add_argument("--max-range", type=RANGE, help="as for 'map'")
    p.add_argument("--laser-offset", type=LASER_OFFSET, metavar="M", help="as for 'map'")
    p.add_argument("--json", nargs="?", const="-", metavar="FILE",
                   help="print the figures as JSON instead (or, with FILE, also write them there)")


def _initial_guess(text: str) -> tuple[float, float, float]:
    """'x,y,deg' as (x m, y m, heading rad), each number within its bounds."""
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"must be X,Y,DEG (three numbers: metres, metres, degrees), got {text!r}")
    values = []
    for part, bounds in zip(parts, (COORDINATE, COORDINATE, HEADING_DEGREES)):
        try:
            value = float(part)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be X,Y,DEG (three numbers), got {text!r}") from None
        why = bounds.problem(value)
        if why is not None:
            raise argparse.ArgumentTypeError(f"{why} in {text!r}")
        values.append(value)
    return values[0], values[1], math.radians(values[2])


def _add_run(sub):
    p = sub.add_parser("run", help="end to end: estimate poses (kiss-icp + gtsam), then map",
                       description="Estimate the trajectory from the scans (kiss-icp odometry with the wheel "
                       "odometry as motion prior, gtsam pose graph with loop closures), build the forward-model "
                       "map and the ISM map, and score poses and maps against the reference where there is one. "
                       "The beam model is calibrated on the scans at their estimated poses first (online: on the "
                       "scans of the first map update, and again as they grow tenfold), as 'map' calibrates on "
                       "its log. The mapping options are 'map's; --budget is --seconds, per map.")
    p.add_argument("logs", nargs="*", type=Path, metavar="LOG",
                   help="CARMEN log or ROS bag; several: sessions of one place, joined in one pose graph and one map "
                   "(each later one placed against the map so far, see --initial); omit to simulate --world instead")
    add_world_args(p)
    p.add_argument("--sim-seconds", type=SIM_SECONDS, default=120.0, help="simulated time (default 120)")
    p.add_argument("--initial", type=_initial_guess, action="append", metavar="X,Y,DEG",
                   help="with several logs, once for each log after the first, in order: where that log's frame lies "
                   "in the first log's (x and y in metres, heading in degrees; write --initial=-1,0,5 when it starts "
                   "with a minus), the guess it is placed from by scan matching (default 0,0,0: the same frame)")
    add_mapping_args(p, RUN_DEFAULTS, seconds_flags=("--seconds", "--budget"))
    p.add_argument("--odometry", choices=("auto", "log", "synthetic"), default="auto",
                   help="motion prior: the log's odometry, or the reference motions with seeded noise "
                   "(auto: the log's when it is real odometry)")
    p.add_argument("--laser-offset", type=LASER_OFFSET, metavar="M", help="as for 'map'")
    p.add_argument("--out", type=Path, default=Path("run_output"), help="output folder (default run_output)")
    p.add_argument("--online", action="store_true",
                   help="grow the pose graph scan by scan and keep the map up to date beside it (OnlineMapper): "
                   "writes online.json, a PNG per map update, online.gif, the trajectory and the final maps")
    p.add_argument("--update-every", type=ITERATIONS, default=10, metavar="N",
                   help="with --online: update the map every N key scans (default 10)")
    p.add_argument("--hold-out", type=HOLD_OUT, metavar="K",
                   help="with --online: keep every K-th scan out of the map and score every update on them "
                   "(held-out scan prediction, 'held_out' in online.json)")
    add_resume_arg(p, "run")
    add_bag_args(p)
    add_out_bag_arg(p)


def _add_convert(sub):
    p = sub.add_parser("convert", help="convert between CARMEN logs and ROS bags",
                       description="Read a CARMEN log or a ROS bag and write it as the other (or as another bag "
                       "format), told by OUT's name: .log/.gz = CARMEN; .mcap, .db3, .bag or a folder = ROS bag. "
                       "Every reading and pose is kept.")
    p.add_argument("input", type=Path, metavar="IN", help="CARMEN log (plain or gzip) or ROS bag")
    p.add_argument("output", type=Path, metavar="OUT", help="file to write")
    p.add_argument("--max-range", type=RANGE, help="no-return value of the sensor (default: from the input)")
    p.add_argument("--laser-offset", type=LASER_OFFSET, metavar="M", help="CARMEN input: as for 'map'")
    p.add_argument("--strict", action="store_true", help="abort on the first malformed line or skipped scan")
    add_bag_args(p)


def _add_demo(sub):
    p = sub.add_parser("demo", help="simulate the built-in world and map it with every method",
                       description="Simulate the built-in cave world, map it with every method, and write the maps, "
                       "a side-by-side figure and a metrics table.")
    p.add_argument("--out", type=Path, default=Path("demo_output"), help="output folder (default demo_output)")
    add_world_args(p)
    p.add_argument("--sim-seconds", type=SIM_SECONDS, default=120.0, help="simulated time (default 120)")
    add_budget_arg(p, DEMO_DEFAULTS, what="per method")
    add_resolution_arg(p, DEMO_DEFAULTS)
    add_seed_arg(p, DEMO_DEFAULTS)


def _add_experiment(sub):
    p = sub.add_parser("experiment", help="reproduce the paper's Figures 2-4 and a results table",
                       description="Run every method on the cave and hospital-section worlds (simulated, and the "
                       "paper's own recordings at its 16/111 m cells) and on Radish logs (pose-fixed, every 10th scan "
                       "held out); write traces (CSV), Figures 2, 3, 4, the paper comparison and energy against F1 "
                       "(PNG) and results/REPORT.md.")
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results)")
    p.add_argument("--budget", type=CPU_SECONDS, default=60.0, help="seconds (wall clock) per method and dataset "
                   "(default 60; the paper gave 400)")
    p.add_argument("--quick", action="store_true", help="a short run on coarse grids (for CI)")
    p.add_argument("--datasets", help="comma-separated subset of: cave, hospital (simulated), cave-noise5 (5 %% "
                   "multiplicative range noise), cave-noise2cm (0.02 m additive range noise), cave-posenoise (pose "
                   "noise 0.02 m, 0.5 deg), paper-cave, "
                   "paper-hospital (the paper's recordings), intel, aces, csail, freiburg (Radish)")
    p.add_argument("--methods", help="comma-separated subset of the methods (default all)")
    p.add_argument("--resolution", type=RESOLUTION, help=f"cell size (default {DEFAULT_RESOLUTION:g}, quick 0.1)")
    p.add_argument("--model", default="paper", help="sensor model of every run: 'paper' (PCSM 1/900/1000, the "
                   "paper's settings; default) or a model name as for 'map --model', with its defaults; 'beam' is fitted to "
                   "each dataset's log, the model chosen per log as 'map' chooses it unless --hit-shape forces one")
    add_hit_shape_arg(p)
    p.add_argument("--seed", type=SEED, default=0, help="random seed (default 0)")


def _add_bench(sub):
    p = sub.add_parser("bench", help="benchmark ray tracing, the ISM, the solvers and OctoMap",
                       description="Speed and memory figures on the cave world; prints a table, writes JSON.")
    p.add_argument("--json", type=Path, default=Path("bench.json"), help="where to write the figures")
    p.add_argument("--repeats", type=REPEATS, default=5, help="runs per figure; medians are reported")
    p.add_argument("--quick", action="store_true", help="a short run (30 s of simulation, fewer repeats)")
    p.add_argument("--solvers", action=argparse.BooleanOptionalAction, default=True, help="include the solvers")
    p.add_argument("--poses", action=argparse.BooleanOptionalAction, default=True,
                   help="include pose estimation (kiss-icp + gtsam) on the cave run and intel")
    p.add_argument("--bags", action=argparse.BooleanOptionalAction, default=True,
                   help="include reading 100 k scans from an MCAP bag against the same CARMEN log")
    p.add_argument("--budget", type=CPU_SECONDS, default=30.0, help="seconds (wall clock) per solver (default 30)")
    p.add_argument("--online", action=argparse.BooleanOptionalAction, default=True,
                   help="include online mapping (run --online against the offline run, loop-closure updates "
                   "against cold rebuilds) on the cave run and intel")
    p.add_argument("--online-only", action="store_true", help="run the online section alone")
    p.add_argument("--online-logs", type=_online_logs, metavar="LIST",
                   help="with --online-only: the logs to run, comma-separated, of cave, intel, cave_20min (default "
                   "all; the 20-minute run takes hours); the others keep their figures in --json")
    p.add_argument("--large", action="store_true",
                   help="run the large-log section alone (the default map of a 1.7 M-ray log: wall, peak memory, "
                   "held-out quality, cold start; per-iteration kernels on 1 thread and on all) and write it under "
                   "'large_log' of --json, keeping the file's other keys. The log is simulated once into "
                   "~/.cache/slam_ogm/bench (a few minutes)")
    p.add_argument("--distributed", action="store_true",
                   help="run the distributed section alone (the large log's map across 1, 2 and 4 Dask workers "
                   "against one process, one thread each: wall and CPU an iteration, bytes exchanged, the exchange's "
                   "share, each worker's peak RSS; --quick: the Stage cave) and write it under 'distributed' of --json")
    p.add_argument("--distributed-log", type=Path, metavar="LOG",
                   help="with --distributed: map this log instead (e.g. a simulated log of 600 M edges), its poses "
                   "as logged")
    p.add_argument("--distributed-resolution", type=RESOLUTION, metavar="M",
                   help=f"with --distributed: cell size in metres (default {DEFAULT_RESOLUTION:g})")
    p.add_argument("--distributed-workers", type=_worker_counts, metavar="LIST",
                   help="with --distributed: the worker counts to run, comma-separated (default 1,2,4)")
    p.add_argument("--distributed-sweeps", type=ITERATIONS, metavar="N",
                   help="with --distributed: BP sweeps of every run, convergence off (default 6)")
    p.add_argument("--distributed-one-process", choices=("run", "fit"),
                   help="with --distributed: 'run' (the default) measures the one process's peak RSS on the whole "
                   "graph; 'fit' estimates it where the whole graph would not fit in memory, from one process's peaks on the "
                   "first 1/8, 1/4 and 1/2 of the scans (a line in the edges), and compares no labels")
    p.add_argument("--model-cost", action="store_true",
                   help="run the sensor-model section alone (every solver's CPU per iteration under the beam model's "
                   "two hit shapes against PCSM's, one thread, the Stage cave) and write it under 'model_cost' of --json")
    p.add_argument("--cold-start", action=argparse.BooleanOptionalAction, default=True,
                   help="with --large: include the default map with an empty numba cache against a warm one")
    p.add_argument("--online-method", choices=available_methods(), default=RUN_DEFAULTS.method,
                   help=f"method of the online section (default {RUN_DEFAULTS.method}, what `run --online` maps with)")


def _method_names(text: str) -> tuple[str, ...]:
    return _names_of(text, METHODS)


def _add_warmup(sub):
    p = sub.add_parser("warmup", help="compile a first map's kernels ahead, once after an install",
                       description="Map a small simulated log with each method in a child process, so that numba's "
                       "cache holds every kernel a map runs: the first real map after an install (or an upgrade) "
                       "then runs at a warm map's speed instead of compiling for about 25 CPU s.")
    p.add_argument("--methods", type=_method_names, default=(DEFAULT_METHOD,), metavar="LIST",
                   help=f"comma-separated methods to compile (default {DEFAULT_METHOD}, the default map's)")


COMMANDS = (_add_simulate, _add_map, _add_calibrate, _add_evaluate, _add_run, _add_convert, _add_demo,
            _add_experiment, _add_bench, _add_warmup)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="slam-ogm", description="Occupancy grid mapping from 2-D laser scans with forward-sensor-"
                    "model factor graphs and modern MAP inference (Dhiman et al., ICRA 2014).")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for add in COMMANDS:
        add(sub)
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised like Ctrl-C so that every cleanup (temp files, half-published sets) runs."""


def _raise_terminated(signum, _frame):
    raise Terminated(signum)


def _handle_termination() -> dict:
    """Make SIGTERM/SIGHUP raise `Terminated` (main thread only); returns the handlers to put back."""
    previous = {}
    for name in ("SIGTERM", "SIGHUP"):
        signum = getattr(signal, name, None)
        if signum is None or signal.getsignal(signum) is signal.SIG_IGN:
            continue  # nohup and friends: keep ignoring
        try:
            previous[signum] = signal.signal(signum, _raise_terminated)
        except ValueError:  # not the main thread
            break
    return previous


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s: %(message)s")
    previous = _handle_termination()
    try:
        # the module of the command that runs, imported now: one command's imports (gtsam, matplotlib,
        # rosbags) do not slow down the others or --help
        command = importlib.import_module(f".commands.{args.command}", __package__)
        return command.execute(args) or 0
    except UserError as e:
        print(f"slam-ogm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        signum = e.args[0] if isinstance(e, Terminated) and e.args else signal.SIGINT
        what = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
        print(f"slam-ogm {args.command}: {what}; no partial output was left", file=sys.stderr)
        return 128 + int(signum)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


if __name__ == "__main__":
    raise SystemExit(main())
