"""`slam-ogm`: a thin command-line layer over the Python API.

Every user mistake ends as one line on stderr and exit status 2; nothing half-written is left behind.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from ..errors import UserError

METHOD_CHOICES = ("ism", "mh", "mh-heat", "bp-sum", "bp-max", "dd", "srmp")


def _positive(kind):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        return v
    parse.__name__ = kind.__name__
    return parse


def _seed(text):
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _nonneg_float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if v < 0 or math.isnan(v):
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other user error
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def add_world_args(p):
    p.add_argument("--world", default="cave",
                   help="a black/white bitmap (black = obstacle) or a built-in world: cave, office (default cave)")
    p.add_argument("--world-size", nargs=2, type=_positive(float), metavar=("W", "H"),
                   help="physical size of the bitmap in metres (default: known Stage worlds' sizes, else 0.05 m/px)")


def add_solver_args(p, *, default_method="ism"):
    p.add_argument("--method", choices=METHOD_CHOICES, default=default_method, help=f"inference method "
                   f"(default {default_method})")
    p.add_argument("--model", choices=("pcsm", "gsm"), default="pcsm",
                   help="forward sensor model: piecewise constant (paper eq. 26) or Gaussian (eq. 25)")
    p.add_argument("--resolution", type=_positive(float), default=0.05, help="cell size in metres (default 0.05)")
    p.add_argument("--iters", type=_positive(int), help="iteration limit (default: the method's own)")
    p.add_argument("--seconds", type=_positive(float), default=60.0, help="CPU-time budget of the solver (default 60)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    p.add_argument("--gap", type=_nonneg_float, default=0.0,
                   help="stop once the relative gap (energy - bound)/|energy| is below this (dual methods)")
    p.add_argument("--step", type=_positive(float), help="DD step size (default 50, the paper's)")
    p.add_argument("--sigma", type=_positive(float), default=0.05, help="GSM range noise in metres (default 0.05)")
    p.add_argument("--usable-range", type=_positive(float),
                   help="trace free space this far for no-return beams; farther hits count as no return")
    p.add_argument("--max-cells", type=_positive(int), default=50_000_000, help="refuse larger grids (default 50 M)")
    p.add_argument("--margin", type=_nonneg_float, default=1.0, help="metres of grid around the data (default 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="slam-ogm", description="Occupancy grid mapping from 2-D laser scans with forward-sensor-"
                     "model factor graphs and modern MAP inference (Dhiman et al., ICRA 2014).")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate a robot wandering in a world; write a CARMEN log",
                       description="Drive a simulated robot with a Stage-like wander controller and a SICK-like "
                       "laser; write the scans as CARMEN FLASER lines (poses are ground truth).")
    add_world_args(p)
    p.add_argument("--seconds", type=_positive(float), default=120.0, help="simulated time (default 120)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    p.add_argument("--noise", type=_nonneg_float, default=0.0, help="Gaussian range noise sigma in metres")
    p.add_argument("--out", required=True, type=Path, help="log file to write (.log, or .gz to compress)")

    p = sub.add_parser("map", help="build a map from a log",
                       description="Trace a log's scans into the forward-model factor graph and solve it; "
                       "write PREFIX.pgm/.yaml (ROS map_server), PREFIX.png and PREFIX.npz.")
    p.add_argument("log", type=Path, help="CARMEN log (plain or gzip), e.g. from 'slam-ogm simulate'")
    add_solver_args(p)
    p.add_argument("--out", required=True, help="output prefix")
    p.add_argument("--poses", default="log",
                   help="'log' (poses written in the log), 'estimate' (kiss-icp + gtsam pose graph), or a "
                   "trajectory file (TUM 't x y z qx qy qz qw' or 'x y theta' per scan)")
    p.add_argument("--grid", type=Path, help="reuse the grid (origin, resolution, size) of another map's .yaml")
    p.add_argument("--max-range", type=_positive(float), help="no-return value of the sensor (default: from the log)")
    p.add_argument("--strict", action="store_true", help="abort on the first malformed log line")
    p.add_argument("--laser-offset", type=float, metavar="M",
                   help="laser mounted this far ahead of the robot (default: the log's robot_frontlaser_offset; "
                   "use 0 for Radish corrected logs, whose poses are already laser poses)")
    p.add_argument("--truth", help="world of a simulated log (bitmap or built-in name): report map metrics")
    p.add_argument("--world-size", nargs=2, type=_positive(float), metavar=("W", "H"), help="size of --truth bitmap")

    p = sub.add_parser("run", help="end to end: estimate poses (kiss-icp + gtsam), then map",
                       description="Estimate the trajectory from the scans (kiss-icp odometry with the wheel "
                       "odometry as motion prior, gtsam pose graph with loop closures), build the forward-model "
                       "map and the ISM map, and score poses and maps against the reference where there is one.")
    p.add_argument("log", nargs="?", type=Path, help="CARMEN log; omit to simulate --world instead")
    add_world_args(p)
    p.add_argument("--sim-seconds", type=_positive(float), default=120.0, help="simulated time (default 120)")
    p.add_argument("--method", choices=METHOD_CHOICES, default="dd", help="forward-model method (default dd)")
    p.add_argument("--resolution", type=_positive(float), default=0.05, help="cell size (default 0.05)")
    p.add_argument("--budget", type=_positive(float), default=30.0, help="CPU seconds per map (default 30)")
    p.add_argument("--odometry", choices=("auto", "log", "synthetic"), default="auto",
                   help="motion prior: the log's odometry, or the reference motions with seeded noise "
                   "(auto: the log's when it is real odometry)")
    p.add_argument("--laser-offset", type=float, metavar="M", help="as for 'map'")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")
    p.add_argument("--out", type=Path, default=Path("run_output"), help="output folder (default run_output)")
    p.add_argument("--online", action="store_true",
                   help="grow the pose graph scan by scan and keep the map up to date beside it (OnlineMapper): "
                   "writes online.json, a PNG per map update, online.gif, the trajectory and the final maps")
    p.add_argument("--update-every", type=_positive(int), default=10, metavar="N",
                   help="with --online: update the map every N key scans (default 10)")

    p = sub.add_parser("demo", help="simulate the built-in world and map it with every method",
                       description="Simulate the built-in cave world, map it with every method, and write the maps, "
                       "a side-by-side figure and a metrics table.")
    p.add_argument("--out", type=Path, default=Path("demo_output"), help="output folder (default demo_output)")
    add_world_args(p)
    p.add_argument("--sim-seconds", type=_positive(float), default=120.0, help="simulated time (default 120)")
    p.add_argument("--budget", type=_positive(float), default=8.0, help="CPU seconds per method (default 8)")
    p.add_argument("--resolution", type=_positive(float), default=0.05, help="cell size (default 0.05)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")

    p = sub.add_parser("experiment", help="reproduce the paper's Figures 2-4 and a results table",
                       description="Run every method on the cave and hospital-section worlds and on Radish logs "
                       "(pose-fixed); write traces (CSV), Figures 2, 3, 4 (PNG) and results/REPORT.md.")
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results)")
    p.add_argument("--budget", type=_positive(float), default=60.0, help="CPU seconds per method and dataset "
                   "(default 60; the paper gave 400)")
    p.add_argument("--quick", action="store_true", help="a short run on coarse grids (for CI)")
    p.add_argument("--datasets", help="comma-separated subset of: cave, hospital, freiburg, intel")
    p.add_argument("--methods", help="comma-separated subset of the methods (default all)")
    p.add_argument("--resolution", type=_positive(float), help="cell size (default 0.05, quick 0.1)")
    p.add_argument("--seed", type=_seed, default=0, help="random seed (default 0)")

    p = sub.add_parser("bench", help="benchmark ray tracing, the ISM, the solvers and OctoMap",
                       description="Speed and memory figures on the cave world; prints a table, writes JSON.")
    p.add_argument("--json", type=Path, default=Path("bench.json"), help="where to write the figures")
    p.add_argument("--repeats", type=_positive(int), default=5, help="runs per figure; medians are reported")
    p.add_argument("--quick", action="store_true", help="a short run (30 s of simulation, fewer repeats)")
    p.add_argument("--solvers", action=argparse.BooleanOptionalAction, default=True, help="include the solvers")
    p.add_argument("--poses", action=argparse.BooleanOptionalAction, default=True,
                   help="include pose estimation (kiss-icp + gtsam) on the cave run and intel")
    p.add_argument("--budget", type=_positive(float), default=30.0, help="CPU seconds per solver (default 30)")
    p.add_argument("--online", action=argparse.BooleanOptionalAction, default=True,
                   help="include online mapping (run --online against the offline run, loop-closure updates "
                   "against cold rebuilds) on the cave run and intel")
    p.add_argument("--online-only", action="store_true", help="run the online section alone")
    p.add_argument("--online-method", choices=METHOD_CHOICES, default="srmp",
                   help="method of the online section (default srmp: monotone, certified bound, warm-startable)")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s: %(message)s")
    from . import commands

    try:
        return getattr(commands, "cmd_" + args.command)(args) or 0
    except UserError as e:
        print(f"slam-ogm {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("slam-ogm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
