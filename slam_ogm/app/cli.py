"""`slam-ogm`: a thin command-line layer over the Python API.

Every user mistake ends as one line on stderr and exit status 2; nothing half-written is left behind.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import sys
from pathlib import Path

from ..core import limits
from ..core.errors import UserError
from ..solvers import DEFAULT_METHOD, METHODS, available_methods
from ..solvers.base import describe_range, in_range


def _number_type(kind, problem):
    """An argparse type: a number of `kind` for which problem(value) is None, else its message."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a {'whole ' if kind is int else ''}number, got {text!r}") \
                from None
        why = problem(value)
        if why is not None:  # echo the number as the user typed it
            raise argparse.ArgumentTypeError(why.rsplit(", got ", 1)[0] + f", got {text}")
        return value
    parse.__name__ = kind.__name__
    return parse


def _bounded(bounds, kind=float):
    """An argparse type: a number within `bounds` (slam_ogm.core.limits), whose range --help shows."""
    parse = _number_type(kind, bounds.problem)
    parse.bounds = bounds
    return parse


_RESOLUTION = _bounded(limits.RESOLUTION)
_MARGIN = _bounded(limits.MARGIN)
_RANGE = _bounded(limits.RANGE)
_SIGMA = _bounded(limits.SIGMA)
_NOISE = _bounded(limits.NOISE)
_WORLD_SIZE = _bounded(limits.WORLD_SIZE)
_LASER_OFFSET = _bounded(limits.LASER_OFFSET)
_CPU_SECONDS = _bounded(limits.CPU_SECONDS)
_SIM_SECONDS = _bounded(limits.SIM_SECONDS)
_GAP = _bounded(limits.GAP)
_ITERATIONS = _bounded(limits.ITERATIONS, int)
_MAX_CELLS = _bounded(limits.MAX_CELLS, int)
_REPEATS = _bounded(limits.REPEATS, int)
_SEED = _bounded(limits.SEED, int)
_MIN_CHORD = _bounded(limits.MIN_CHORD)
_FRACTION = _bounded(limits.NOISE_FRACTION)
_BEAMS = _bounded(limits.BEAMS, int)
_ROUNDS = _bounded(limits.ROUNDS, int)

_OPTION_ERROR = re.compile(r"^argument ([^:]+): (.*)$", re.DOTALL)


_hold_out = _number_type(int, lambda v: None if v >= 2 else f"must be >= 2 (every K-th scan is held out), got {v}")


def one_line_option_error(prog: str, message: str) -> str:
    """argparse's 'argument --x/-y: invalid choice: ...' as 'PROG: error: --x ...' on one line."""
    m = _OPTION_ERROR.match(message)
    if m:
        flag = m.group(1).split("/")[0]
        why = m.group(2)
        choice = re.match(r"invalid choice: (.*) \(choose from (.*)\)$", why, re.DOTALL)
        if choice:
            why = f"must be one of {choice.group(2).replace(chr(39), '')}, got {choice.group(1)}"
        elif why.startswith("expected "):
            why = why.replace("expected one argument", "needs a value")
        else:  # argparse's own type conversion ("invalid float value: 'abc'")
            why = re.sub(r"^invalid (float|int) value: (.*)$",
                         lambda v: f"must be a {'whole ' if v.group(1) == 'int' else ''}number, got {v.group(2)}", why)
        message = f"{flag} {why}"
    message = " ".join(message.split())
    return f"{prog}: error: {message} (see '{prog} --help')"


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other user error
        self.exit(2, one_line_option_error(self.prog, message) + "\n")

    def add_argument(self, *args, **kwargs):
        """Options typed by `_bounded` show their allowed range in --help."""
        bounds = getattr(kwargs.get("type"), "bounds", None)
        if bounds is not None and kwargs.get("help") not in (None, argparse.SUPPRESS) and math.isfinite(bounds.hi):
            kwargs["help"] += f" [{bounds.describe()}]"
        return super().add_argument(*args, **kwargs)


def _online_logs(text: str) -> tuple[str, ...]:
    from .bench.online import ONLINE_LOGS

    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in ONLINE_LOGS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"must be a comma-separated list of {', '.join(ONLINE_LOGS)}, got {text!r}")
    return names


def add_world_args(p):
    p.add_argument("--world", default="cave",
                   help="a black/white bitmap (black = obstacle) or a built-in world: cave, office (default cave)")
    p.add_argument("--world-size", nargs=2, type=_WORLD_SIZE, metavar=("W", "H"),
                   help="physical size of the bitmap in metres (default: known Stage worlds' sizes, else 0.05 m/px)")


def _option_value(kind, meta: dict):
    """An argparse type for a solver option: a number of `kind` within the option's declared range."""
    def problem(value):
        if math.isfinite(value) and in_range(value, meta):
            return None
        return f"must be {describe_range(meta) or 'a finite number'}, got {value}"
    return _number_type(kind, problem)


def method_option_flags() -> dict[str, dict]:
    """Every method option a user may set, by field name: its CLI flag, argparse keywords and methods.

    Built from the registry: a field of several methods (same name, same meaning) is one flag.
    `seed` is left out: --seed sets it (it is also the mapping run's seed).
    """
    flags: dict[str, dict] = {}
    for method in METHODS.values():
        for f in method.free_fields():
            if f.name == "seed":
                continue
            entry = flags.get(f.name)
            if entry is None:
                meta = f.metadata
                kind = type(f.default)
                kwargs = {"dest": "opt_" + f.name, "default": None}
                if kind is bool:
                    kwargs["action"] = argparse.BooleanOptionalAction
                elif meta.get("choices"):
                    kwargs["choices"] = meta["choices"]
                else:
                    kwargs["type"] = _option_value(kind, meta)
                    kwargs["metavar"] = "N" if kind is int else "X"
                entry = flags[f.name] = {"flag": "--" + (meta.get("flag") or f.name.replace("_", "-")),
                                         "kwargs": kwargs, "help": meta["help"], "default": f.default,
                                         "range": "" if meta.get("choices") else describe_range(meta),
                                         "methods": []}
            entry["methods"].append(method.name)
    return flags


def add_min_chord_arg(p):
    p.add_argument("--min-chord", type=_MIN_CHORD, default=0.5, metavar="CELLS",
                   help="a ray crossing a cell for less than this many cells (clipping its corner) says nothing "
                   "about it; the cell a ray ends in always counts (default 0.5; 0 keeps every crossing)")


def add_hit_shape_arg(p):
    from ..model.sensor import HIT_SHAPES

    p.add_argument("--hit-shape", choices=HIT_SHAPES, default=None,
                   help="beam model's hit term: normal (about the middle of the cell, rays end at their reading; "
                   "default, the best floor-plan F1) or chord (the cell's own chord blurred by the sensor's noise, "
                   "rays traced 3 sigma past their reading; predicts new scans of real logs best)")


def _method_converge_defaults() -> str:
    """'1e-3 over 5 (bp-sum, bp-max), 1e-5 over 10 (the others)' from the registry."""
    by_rule: dict[tuple, list[str]] = {}
    for method in METHODS.values():
        by_rule.setdefault(method.options_class.default_converge, []).append(method.name)
    common = max(by_rule, key=lambda rule: len(by_rule[rule]))
    parts = [f"{tol:g} over {window} ({', '.join(names)})" for (tol, window), names in by_rule.items()
             if (tol, window) != common]
    return ", ".join(parts + [f"{common[0]:g} over {common[1]} (the others)"])


def add_model_args(p):
    p.add_argument("--model", choices=("beam", "pcsm", "gsm"), default="beam",
                   help="forward sensor model: beam (a mixture fitted to the log, see 'calibrate'; default), "
                   "pcsm (piecewise constant, paper eq. 26) or gsm (Gaussian, eq. 25)")
    p.add_argument("--model-params", type=Path, metavar="FILE",
                   help="beam model parameters from 'slam-ogm calibrate' (default: calibrate on the log first)")
    add_hit_shape_arg(p)
    p.add_argument("--sigma", type=_SIGMA, default=0.05, help="GSM range noise in metres (default 0.05)")


def add_solver_args(p, *, default_method=DEFAULT_METHOD):
    p.add_argument("--method", choices=available_methods(), default=default_method,
                   help=f"inference method (default {default_method})")
    add_model_args(p)
    p.add_argument("--resolution", type=_RESOLUTION, default=0.05, help="cell size in metres (default 0.05)")
    add_min_chord_arg(p)
    p.add_argument("--usable-range", type=_RANGE,
                   help="trace free space this far for no-return beams; farther hits count as no return "
                   "(default: 1.25 x the range of 99.9 %% of the hits, at most the max range)")
    p.add_argument("--max-cells", type=_MAX_CELLS, default=50_000_000, help="refuse larger grids (default 50 M)")
    p.add_argument("--margin", type=_MARGIN, default=1.0, help="metres of grid around the data (default 1)")
    p.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")
    stop = p.add_argument_group("stopping (every method; the first rule that holds stops it)")
    stop.add_argument("--iters", type=_ITERATIONS, help="iteration limit (default: the method's own)")
    stop.add_argument("--seconds", type=_CPU_SECONDS, default=60.0, help="time budget of the solver in seconds of wall-clock time, "
                      "however many cores it uses; compiling its kernels comes before it (default 60)")
    stop.add_argument("--gap", type=_GAP, help="stop once the relative gap (energy - bound)/|energy| is at most this "
                      "(methods with a bound: " + ", ".join(m for m in METHODS if METHODS[m].bounded) + ")")
    converge = _method_converge_defaults()
    stop.add_argument("--converge", type=_GAP, metavar="REL",
                      help="stop once the best energy (and bound) moved by at most REL (relative) over the last "
                      f"--window iterations; 0 = run to the limits (default: the method's own, {converge})")
    stop.add_argument("--window", type=_ITERATIONS, metavar="N",
                      help="iterations the convergence rule looks back (default: the method's own, see --converge)")
    group = p.add_argument_group("method options (each applies only to the methods named)")
    for entry in method_option_flags().values():
        rng = f"{entry['range']}; " if entry["range"] else ""
        group.add_argument(entry["flag"], **entry["kwargs"],
                           help=f"{entry['help']} ({rng}default {entry['default']}) [{', '.join(entry['methods'])}]")


def add_bag_args(p, *, poses=True):
    """Topic options of ROS bag input (topics are found by type when there is one of each)."""
    g = p.add_argument_group("ROS bag input (.bag, .db3, .mcap or a bag folder)")
    g.add_argument("--scan-topic", metavar="TOPIC", help="sensor_msgs/LaserScan topic (default: the only one)")
    g.add_argument("--odom-topic", metavar="TOPIC", help="nav_msgs/Odometry topic (default: the only one)")
    if poses:
        g.add_argument("--pose-topic", metavar="TOPIC", help="the log's poses for --poses log: geometry_msgs/"
                       "PoseStamped or nav_msgs/Odometry, e.g. from another SLAM system (default: /slam_ogm/poses "
                       "in bags slam_ogm wrote, else the odometry)")


def add_out_bag_arg(p):
    p.add_argument("--out-bag", type=Path, metavar="FILE", help="also write the map (nav_msgs/OccupancyGrid), the "
                   "trajectory (nav_msgs/Path) and the scans as a ROS 2 bag (FILE.mcap; .db3, .bag or a folder "
                   "also work) for Foxglove or RViz")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="slam-ogm", description="Occupancy grid mapping from 2-D laser scans with forward-sensor-"
                     "model factor graphs and modern MAP inference (Dhiman et al., ICRA 2014).")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate a robot wandering in a world; write a CARMEN log or a ROS bag",
                       description="Drive a simulated robot with a Stage-like wander controller and a SICK-like "
                       "laser; write the scans as CARMEN FLASER lines (poses are ground truth), or, for --out "
                       "RUN.mcap (.db3, .bag), as a ROS bag: /scan, /odom (noisy odometry), /ground_truth, "
                       "/tf_static.")
    add_world_args(p)
    p.add_argument("--seconds", type=_SIM_SECONDS, default=120.0, help="simulated time (default 120)")
    p.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")
    p.add_argument("--noise", type=_NOISE, default=0.0,
                   help="range noise sigma: metres (additive) or a fraction of the range (multiplicative)")
    p.add_argument("--noise-model", choices=("additive", "multiplicative"), default="additive",
                   help="additive: reading + N(0, noise); multiplicative: Stage's lasernoise, every reading and "
                   "no-return times N(1, noise), e.g. --noise 0.05 (default additive)")
    p.add_argument("--beams", type=_BEAMS, default=181,
                   help="beams per scan over 180 degrees (default 181; the paper's SICK has 361)")
    p.add_argument("--pose-noise", nargs=2, type=_NOISE, default=(0.0, 0.0), metavar=("SIGMA_M", "SIGMA_DEG"),
                   help="error of the logged poses (per scan, x/y in metres and heading in degrees); the scans "
                   "are taken from the true poses, as from an imperfect SLAM front end")
    p.add_argument("--out", required=True, type=Path, help="log file to write (.log, or .gz to compress), or a ROS "
                   "bag (.mcap, .db3, .bag)")

    p = sub.add_parser("map", help="build a map from a log",
                       description="Trace a log's scans into the forward-model factor graph and solve it; "
                       "write PREFIX.pgm/.yaml (ROS map_server), PREFIX.png and PREFIX.npz.")
    p.add_argument("log", type=Path, help="CARMEN log (plain or gzip), e.g. from 'slam-ogm simulate', or a ROS bag")
    add_solver_args(p)
    p.add_argument("--out", required=True, help="output prefix")
    p.add_argument("--poses", default="log",
                   help="'log' (poses written in the log), 'estimate' (kiss-icp + gtsam pose graph), or a "
                   "trajectory file (TUM 't x y z qx qy qz qw' or 'x y theta' per scan)")
    p.add_argument("--grid", type=Path, help="reuse the grid (origin, resolution, size) of another map's .yaml")
    p.add_argument("--max-range", type=_RANGE, help="readings at or beyond this are no-returns (default: the log's "
                   "max_range field or PARAM, or the no-return cluster at the top of its readings)")
    p.add_argument("--strict", action="store_true", help="abort on the first malformed log line")
    p.add_argument("--laser-offset", type=_LASER_OFFSET, metavar="M",
                   help="laser mounted this far ahead of the robot (default: the log's robot_frontlaser_offset, "
                   "or 0 for a corrected log - odometry fields equal to its poses, as Radish's - whose poses "
                   "are laser poses)")
    p.add_argument("--truth", help="world of a simulated log (bitmap or built-in name): report map metrics")
    p.add_argument("--world-size", nargs=2, type=_WORLD_SIZE, metavar=("W", "H"), help="size of --truth bitmap")
    add_bag_args(p)
    add_out_bag_arg(p)
    p.add_argument("--hold-out", type=_hold_out, metavar="K",
                   help="leave every K-th scan (the K-th, 2K-th, ...) out of the map, for 'slam-ogm evaluate'")

    p = sub.add_parser("calibrate", help="fit the beam sensor model to a log; write its parameters as JSON",
                       description="Alternate mapping and fitting (Thrun 2003): a map (the ISM's first, then "
                       "BP-max's), then the beam mixture's weights, noise sigma(r) = sigma0 + sigma1 r and "
                       "short-reading rate by EM; repeated. 'map --model-params FILE' reads the result.")
    p.add_argument("log", type=Path, help="CARMEN log (plain or gzip) or a ROS bag")
    p.add_argument("--poses", default="log", help="as for 'map'")
    p.add_argument("--max-range", type=_RANGE, help="as for 'map'")
    p.add_argument("--strict", action="store_true", help="abort on the first malformed log line")
    p.add_argument("--laser-offset", type=_LASER_OFFSET, metavar="M", help="as for 'map'")
    p.add_argument("--resolution", type=_RESOLUTION, default=0.05, help="cell size in metres (default 0.05; "
                   "calibrate at the resolution you will map at)")
    add_min_chord_arg(p)
    p.add_argument("--usable-range", type=_RANGE, help="as for 'map'")
    p.add_argument("--max-cells", type=_MAX_CELLS, default=50_000_000, help="refuse larger grids (default 50 M)")
    p.add_argument("--margin", type=_MARGIN, default=1.0, help="metres of grid around the data (default 1)")
    add_hit_shape_arg(p)
    p.add_argument("--rounds", type=_ROUNDS, default=2, help="map-and-fit rounds (default 2)")
    p.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")
    add_bag_args(p)
    p.add_argument("--out", required=True, type=Path, help="JSON file to write")

    p = sub.add_parser("evaluate", help="score a map: energy, held-out scan prediction, F1 against a floor plan",
                       description="Recompute a map's energy for LOG under the model recorded with the map; with "
                       "--hold-out K, march every returning beam of the held-out scans (every K-th) through the map "
                       "(unknown = free) and report the share predicted within 1 and 2 cells and the median error "
                       "(m); with --truth, the occupied F1 with 0, 1 and 2 cells of tolerance. Prints key=value "
                       "figures on one line.")
    p.add_argument("map", type=Path, help="the map's .yaml (its .npz beside it records the model and hold-out)")
    p.add_argument("--log", required=True, type=Path, help="the CARMEN log or ROS bag the map was built from")
    p.add_argument("--hold-out", type=_hold_out, metavar="K",
                   help="score the scans 'map --hold-out K' left out (default: what the map recorded)")
    p.add_argument("--truth", help="ground-truth floor plan (bitmap or built-in name) in the log's frame")
    p.add_argument("--world-size", nargs=2, type=_WORLD_SIZE, metavar=("W", "H"), help="size of --truth bitmap")
    p.add_argument("--poses", default="log", help="'log' or a trajectory file, as the map was made with")
    p.add_argument("--max-range", type=_RANGE, help="as for 'map'")
    p.add_argument("--laser-offset", type=_LASER_OFFSET, metavar="M", help="as for 'map'")
    p.add_argument("--json", nargs="?", const="-", metavar="FILE",
                   help="print the figures as JSON instead (or, with FILE, also write them there)")

    p = sub.add_parser("run", help="end to end: estimate poses (kiss-icp + gtsam), then map",
                       description="Estimate the trajectory from the scans (kiss-icp odometry with the wheel "
                       "odometry as motion prior, gtsam pose graph with loop closures), build the forward-model "
                       "map and the ISM map, and score poses and maps against the reference where there is one. "
                       "The beam model is calibrated on the scans at their estimated poses first (online: on the "
                       "scans of the first map update, and again as they grow tenfold), as 'map' calibrates on "
                       "its log.")
    p.add_argument("log", nargs="?", type=Path, help="CARMEN log or ROS bag; omit to simulate --world instead")
    add_world_args(p)
    p.add_argument("--sim-seconds", type=_SIM_SECONDS, default=120.0, help="simulated time (default 120)")
    p.add_argument("--method", choices=available_methods(), default=DEFAULT_METHOD,
                   help=f"forward-model method (default {DEFAULT_METHOD})")
    add_model_args(p)
    p.add_argument("--resolution", type=_RESOLUTION, default=0.05, help="cell size (default 0.05)")
    p.add_argument("--budget", type=_CPU_SECONDS, default=30.0, help="seconds (wall clock) per map (default 30)")
    p.add_argument("--odometry", choices=("auto", "log", "synthetic"), default="auto",
                   help="motion prior: the log's odometry, or the reference motions with seeded noise "
                   "(auto: the log's when it is real odometry)")
    p.add_argument("--laser-offset", type=_LASER_OFFSET, metavar="M", help="as for 'map'")
    p.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")
    p.add_argument("--out", type=Path, default=Path("run_output"), help="output folder (default run_output)")
    p.add_argument("--online", action="store_true",
                   help="grow the pose graph scan by scan and keep the map up to date beside it (OnlineMapper): "
                   "writes online.json, a PNG per map update, online.gif, the trajectory and the final maps")
    p.add_argument("--update-every", type=_ITERATIONS, default=10, metavar="N",
                   help="with --online: update the map every N key scans (default 10)")
    p.add_argument("--hold-out", type=_hold_out, metavar="K",
                   help="with --online: keep every K-th scan out of the map and score every update on them "
                   "(held-out scan prediction, 'held_out' in online.json)")
    add_bag_args(p)
    add_out_bag_arg(p)

    p = sub.add_parser("convert", help="convert between CARMEN logs and ROS bags",
                       description="Read a CARMEN log or a ROS bag and write it as the other (or as another bag "
                       "format), told by OUT's name: .log/.gz = CARMEN; .mcap, .db3, .bag or a folder = ROS bag. "
                       "Every reading and pose is kept.")
    p.add_argument("input", type=Path, metavar="IN", help="CARMEN log (plain or gzip) or ROS bag")
    p.add_argument("output", type=Path, metavar="OUT", help="file to write")
    p.add_argument("--max-range", type=_RANGE, help="no-return value of the sensor (default: from the input)")
    p.add_argument("--laser-offset", type=_LASER_OFFSET, metavar="M", help="CARMEN input: as for 'map'")
    p.add_argument("--strict", action="store_true", help="abort on the first malformed line or skipped scan")
    add_bag_args(p)

    p = sub.add_parser("demo", help="simulate the built-in world and map it with every method",
                       description="Simulate the built-in cave world, map it with every method, and write the maps, "
                       "a side-by-side figure and a metrics table.")
    p.add_argument("--out", type=Path, default=Path("demo_output"), help="output folder (default demo_output)")
    add_world_args(p)
    p.add_argument("--sim-seconds", type=_SIM_SECONDS, default=120.0, help="simulated time (default 120)")
    p.add_argument("--budget", type=_CPU_SECONDS, default=8.0, help="seconds (wall clock) per method (default 8)")
    p.add_argument("--resolution", type=_RESOLUTION, default=0.05, help="cell size (default 0.05)")
    p.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")

    p = sub.add_parser("experiment", help="reproduce the paper's Figures 2-4 and a results table",
                       description="Run every method on the cave and hospital-section worlds (simulated, and the "
                       "paper's own recordings at its 16/111 m cells) and on Radish logs (pose-fixed, every 10th scan "
                       "held out); write traces (CSV), Figures 2, 3, 4, the paper comparison and energy against F1 "
                       "(PNG) and results/REPORT.md.")
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results)")
    p.add_argument("--budget", type=_CPU_SECONDS, default=60.0, help="seconds (wall clock) per method and dataset "
                   "(default 60; the paper gave 400)")
    p.add_argument("--quick", action="store_true", help="a short run on coarse grids (for CI)")
    p.add_argument("--datasets", help="comma-separated subset of: cave, hospital (simulated), cave-noise5 (5 %% "
                   "multiplicative range noise), cave-posenoise (pose noise 0.02 m, 0.5 deg), paper-cave, "
                   "paper-hospital (the paper's recordings), intel, aces, csail, freiburg (Radish)")
    p.add_argument("--methods", help="comma-separated subset of the methods (default all)")
    p.add_argument("--resolution", type=_RESOLUTION, help="cell size (default 0.05, quick 0.1)")
    p.add_argument("--model", default="paper", help="sensor model of every run: 'paper' (PCSM 1/900/1000, the "
                   "paper's settings; default) or a model name as for 'map --model', with its defaults")
    add_hit_shape_arg(p)
    p.add_argument("--seed", type=_SEED, default=0, help="random seed (default 0)")

    p = sub.add_parser("bench", help="benchmark ray tracing, the ISM, the solvers and OctoMap",
                       description="Speed and memory figures on the cave world; prints a table, writes JSON.")
    p.add_argument("--json", type=Path, default=Path("bench.json"), help="where to write the figures")
    p.add_argument("--repeats", type=_REPEATS, default=5, help="runs per figure; medians are reported")
    p.add_argument("--quick", action="store_true", help="a short run (30 s of simulation, fewer repeats)")
    p.add_argument("--solvers", action=argparse.BooleanOptionalAction, default=True, help="include the solvers")
    p.add_argument("--poses", action=argparse.BooleanOptionalAction, default=True,
                   help="include pose estimation (kiss-icp + gtsam) on the cave run and intel")
    p.add_argument("--bags", action=argparse.BooleanOptionalAction, default=True,
                   help="include reading 100 k scans from an MCAP bag against the same CARMEN log")
    p.add_argument("--budget", type=_CPU_SECONDS, default=30.0, help="seconds (wall clock) per solver (default 30)")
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
    p.add_argument("--model-cost", action="store_true",
                   help="run the sensor-model section alone (every solver's CPU per iteration under the beam model's "
                   "two hit shapes against PCSM's, one thread, the Stage cave) and write it under 'model_cost' of --json")
    p.add_argument("--cold-start", action=argparse.BooleanOptionalAction, default=True,
                   help="with --large: include the default map with an empty numba cache against a warm one")
    p.add_argument("--online-method", choices=available_methods(), default=DEFAULT_METHOD,
                   help=f"method of the online section (default {DEFAULT_METHOD}, what `run --online` maps with)")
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
    from . import commands

    previous = _handle_termination()
    try:
        return getattr(commands, "cmd_" + args.command)(args) or 0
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
