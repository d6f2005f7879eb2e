"""The command line's options: argparse types that check their bounds, the parser that says every
mistake in one line, and the option groups the sub-commands share.

The mapping options (`add_mapping_args`) are every field of `MappingConfig` a user may set. None of
them has an argparse default: a value not given comes from --config, else from the command's own
`MappingConfig` (its defaults, which --help shows); `configure.mapping_config` reads them back.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from ..core import limits
from ..mapping.config import MappingConfig
from ..mapping.online import online_config
from ..model.sensor import HIT_SHAPES, SensorModel
from ..sim.worlds import DEFAULT_PIXEL_M
from ..solvers import METHODS, available_methods
from ..solvers.base import describe_range, in_range

# Each command's mapping defaults: `MappingConfig()`'s, but for the time budget of each map
MAP_DEFAULTS = MappingConfig()
RUN_DEFAULTS = online_config()  # offline and --online alike
DEMO_DEFAULTS = MappingConfig(max_seconds=8.0)  # per method: the seven take about a minute
MODEL_CHOICES = ("beam", "pcsm", "gsm")
MODEL_HELP = {"beam": "beam (a mixture fitted to the log, see 'calibrate')",
              "pcsm": "pcsm (piecewise constant, paper eq. 26)", "gsm": "gsm (Gaussian, eq. 25)"}


def number_type(kind, problem):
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


def bounded(bounds, kind=float):
    """An argparse type: a number within `bounds` (slam_ogm.core.limits), whose range --help shows."""
    parse = number_type(kind, bounds.problem)
    parse.bounds = bounds
    return parse


RESOLUTION = bounded(limits.RESOLUTION)
MARGIN = bounded(limits.MARGIN)
RANGE = bounded(limits.RANGE)
SIGMA = bounded(limits.SIGMA)
NOISE = bounded(limits.NOISE)
WORLD_SIZE = bounded(limits.WORLD_SIZE)
LASER_OFFSET = bounded(limits.LASER_OFFSET)
CPU_SECONDS = bounded(limits.CPU_SECONDS)
SIM_SECONDS = bounded(limits.SIM_SECONDS)
GAP = bounded(limits.GAP)
ITERATIONS = bounded(limits.ITERATIONS, int)
MAX_CELLS = bounded(limits.MAX_CELLS, int)
REPEATS = bounded(limits.REPEATS, int)
SEED = bounded(limits.SEED, int)
MIN_CHORD = bounded(limits.MIN_CHORD)
FRACTION = bounded(limits.NOISE_FRACTION)
BEAMS = bounded(limits.BEAMS, int)
ROUNDS = bounded(limits.ROUNDS, int)
HOLD_OUT = number_type(int, lambda v: None if v >= 2 else f"must be >= 2 (every K-th scan is held out), got {v}")
HOLD_OUT_BLOCKS = number_type(int, lambda v: None if 1 <= v <= 10**9 else
                              f"must be a whole number of scans from 1 to 1e9 (blocks of B scans are held out), "
                              f"got {v}")
VALUE_CHOICES = ("trinary", "probability")

_OPTION_ERROR = re.compile(r"^argument ([^:]+): (.*)$", re.DOTALL)


def one_line_option_error(prog: str, message: str) -> str:
    """argparse's 'argument --x/-y: invalid choice: ...' as 'PROG: error: --x ...' on one line."""
    m = _OPTION_ERROR.match(message)
    if m:
        flag = m.group(1).split("/")[0]
        why = m.group(2)
        choice = re.match(r"invalid choice: (.*) \(choose from (.*)\)$", why, re.DOTALL)
        if choice:
            why = f"must be one of {choice.group(2).replace(chr(39), '')}, got {choice.group(1)}"
        elif why.startswith("not allowed with argument "):  # a mutually exclusive group's
            why = f"and {why.removeprefix('not allowed with argument ').split('/')[0]} are one or the other: give one"
        elif why.startswith("expected "):
            why = why.replace("expected one argument", "needs a value")
        else:  # argparse's own type conversion ("invalid float value: 'abc'")
            why = re.sub(r"^invalid (float|int) value: (.*)$",
                         lambda v: f"must be a {'whole ' if v.group(1) == 'int' else ''}number, got {v.group(2)}", why)
        message = f"{flag} {why}"
    message = " ".join(message.split())
    return f"{prog}: error: {message} (see '{prog} --help')"


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other user error
        self.exit(2, one_line_option_error(self.prog, message) + "\n")

    def add_argument(self, *args, **kwargs):
        """Options typed by `bounded` show their allowed range in --help."""
        bounds = getattr(kwargs.get("type"), "bounds", None)
        if bounds is not None and kwargs.get("help") not in (None, argparse.SUPPRESS) and math.isfinite(bounds.hi):
            kwargs["help"] += f" [{bounds.describe()}]"
        return super().add_argument(*args, **kwargs)


def add_hold_out_args(p, *, hold_out_help: str, evaluating: bool = False):
    """--hold-out K and --hold-out-blocks B, one or the other ('map' and 'evaluate'); 'evaluate' adds --auc."""
    group = p.add_mutually_exclusive_group()
    group.add_argument("--hold-out", type=HOLD_OUT, metavar="K", help=hold_out_help)
    group.add_argument("--hold-out-blocks", type=HOLD_OUT_BLOCKS, metavar="B",
                       help="score the scans 'map --hold-out-blocks B' left out (default: what the map recorded)"
                       if evaluating else
                       "leave blocks of B consecutive scans out of the map, about 10 %% of the log: the log cut "
                       "into max(1, round(T / 10B)) equal parts, the last B scans of each, for 'slam-ogm evaluate' "
                       "(--auc: the Hilbert-maps protocol holds out blocks of 40); not with --hold-out")
    if evaluating:
        add_auc_arg(p)


def add_auc_arg(p):
    p.add_argument("--auc", action="store_true",
                   help="also score the map's occupancy probabilities on the held-out scans by ROC AUC (Hilbert maps, "
                   "Ramos & Ott 2015): each returning beam's end point is occupied, points every cell size along "
                   "it from the sensor to 0.1 m short of its end free, no-return beams are left out; a point in a "
                   "cell the map never observed (or off the grid) scores 0.5. The probabilities are the map's "
                   ".npz 'probabilities' (ISM: from log-odds, bp-sum: marginals, bp-max: max-marginals, mh: sample "
                   "frequencies), else "
                   "those of a scale-mode image, else its labels (occupied 1, free 0: a coarse AUC); "
                   "'probability_source' says which (npz, image, labels)")


def add_values_arg(p):
    p.add_argument("--values", choices=VALUE_CHOICES, default="trinary",
                   help="what the map_server files and the --out-bag OccupancyGrid hold: trinary (occupied, free, "
                   "unknown: PREFIX.pgm in map_server's trinary mode, the grid 0/100/-1) or probability (P(occupied): "
                   "the YAML names PREFIX.png in map_server's scale mode, grey (255 - v)/255 = P, unknown cells "
                   "transparent, thresholds 0.001/0.999 so that map_server reads 0-100 %%; the grid 0-100, -1 "
                   "unknown; PREFIX.pgm stays trinary). ism, bp-sum, bp-max and mh give probabilities (bp-max: its "
                   "max-marginals); dd and srmp compute none and give their labels as 1 and 0, with a note "
                   "(default trinary)")


def add_resume_arg(p, command: str):
    """--resume of 'map' (PREFIX, a map) and 'run' (DIR, a run's folder): go on from its saved session (resume.py)."""
    if command == "map":
        p.add_argument("--resume", type=Path, metavar="PREFIX",
                       help="go on from the map PREFIX: map its saved scans (PREFIX.session/, which every map leaves "
                       "beside its files) followed by LOG's, as one log, with the config PREFIX was given (options "
                       "given here override it; its hold-out and max range too); --out must be another prefix. A "
                       "session cut at any file, or of another save than PREFIX's map, is refused")
    else:
        p.add_argument("--resume", type=Path, metavar="DIR",
                       help="go on from the run that wrote DIR: its saved scans (DIR/session/, which every run "
                       "leaves) followed by LOG's are run as one log, poses estimated over both, with the config "
                       "DIR's run was given (options given here override it; its hold-out and odometry too), "
                       "offline or --online as DIR's run was; --out must be another folder. A session cut at any "
                       "file is refused")


def add_world_args(p):
    p.add_argument("--world", default="cave",
                   help="a black/white bitmap (black = obstacle) or a built-in world: cave, office (default cave)")
    p.add_argument("--world-size", nargs=2, type=WORLD_SIZE, metavar=("W", "H"),
                   help="physical size of the bitmap in metres (default: known Stage worlds' sizes, "
                   f"else {DEFAULT_PIXEL_M:g} m/px)")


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
                   "also work) for Foxglove or RViz" + (" (its cells as --values says)" if p.prog.endswith(" map")
                                                        else ""))


# ----------------------------------------------------------------------------------------------
# The mapping options
# ----------------------------------------------------------------------------------------------

def _option_value(kind, meta: dict):
    """An argparse type for a solver option: a number of `kind` within the option's declared range."""
    def problem(value):
        if math.isfinite(value) and in_range(value, meta):
            return None
        return f"must be {describe_range(meta) or 'a finite number'}, got {value}"
    return number_type(kind, problem)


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


def _method_converge_defaults() -> str:
    """'1e-3 over 5 (bp-sum, bp-max), 1e-5 over 10 (the others)' from the registry."""
    by_rule: dict[tuple, list[str]] = {}
    for method in METHODS.values():
        by_rule.setdefault(method.options_class.default_converge, []).append(method.name)
    common = max(by_rule, key=lambda rule: len(by_rule[rule]))
    parts = [f"{tol:g} over {window} ({', '.join(names)})" for (tol, window), names in by_rule.items()
             if (tol, window) != common]
    return ", ".join(parts + [f"{common[0]:g} over {common[1]} (the others)"])


def add_hit_shape_arg(p):
    default = SensorModel.hit_shape
    p.add_argument("--hit-shape", choices=HIT_SHAPES, default=None,
                   help=f"beam model's hit term (default {default}): normal (about the middle of the cell, rays end "
                   "at their reading; the best floor-plan F1) or chord (the cell's own chord blurred by the "
                   "sensor's noise, rays traced 3 sigma past their reading; predicts new scans of real logs best)")


def add_model_args(p, base: MappingConfig = MAP_DEFAULTS):
    kinds = ", ".join(MODEL_HELP[k] + ("; default" if k == base.model.kind else "") for k in MODEL_CHOICES)
    p.add_argument("--model", choices=MODEL_CHOICES, help=f"forward sensor model: {kinds}")
    p.add_argument("--model-params", type=Path, metavar="FILE",
                   help="beam model parameters from 'slam-ogm calibrate' (default: calibrate on the log first)")
    add_hit_shape_arg(p)
    p.add_argument("--sigma", type=SIGMA, help=f"GSM range noise in metres (default {SensorModel.sigma:g})")


def add_resolution_arg(p, base: MappingConfig = MAP_DEFAULTS):
    p.add_argument("--resolution", type=RESOLUTION, help=f"cell size in metres (default {base.resolution:g})")


def add_grid_args(p, base: MappingConfig = MAP_DEFAULTS):
    """The grid's options and how rays are traced into it."""
    add_resolution_arg(p, base)
    p.add_argument("--min-chord", type=MIN_CHORD, metavar="CELLS",
                   help="a ray crossing a cell for less than this many cells (clipping its corner) says nothing "
                   f"about it; the cell a ray ends in always counts (default {base.min_chord:g}; 0 keeps every "
                   "crossing)")
    p.add_argument("--usable-range", type=RANGE,
                   help="trace free space this far for no-return beams; farther hits count as no return "
                   "(default: 1.25 x the range of 99.9 %% of the hits, at most the max range)")
    p.add_argument("--max-cells", type=MAX_CELLS, help=f"refuse larger grids (default {base.max_cells / 1e6:g} M)")
    p.add_argument("--margin", type=MARGIN, help=f"metres of grid around the data (default {base.margin:g})")


def add_seed_arg(p, base: MappingConfig = MAP_DEFAULTS):
    p.add_argument("--seed", type=SEED, help=f"random seed (default {base.seed})")


def add_budget_arg(p, base: MappingConfig, flags=("--budget",), what="per map"):
    """A command's time budget of each map: MappingConfig.max_seconds (dest 'seconds', as map's --seconds)."""
    p.add_argument(*flags, dest="seconds", type=CPU_SECONDS, metavar="SECONDS",
                   help=f"seconds (wall clock) {what} (default {base.max_seconds:g})")


def add_stop_args(p, base: MappingConfig = MAP_DEFAULTS, *, seconds_flags=("--seconds",)):
    stop = p.add_argument_group("stopping (every method; the first rule that holds stops it)")
    stop.add_argument("--iters", type=ITERATIONS, help="iteration limit (default: the method's own)")
    stop.add_argument(*seconds_flags, dest="seconds", type=CPU_SECONDS, metavar="SECONDS",
                      help="time budget of the solver in seconds of wall-clock time, however many cores it uses; "
                      f"compiling its kernels comes before it (default {base.max_seconds:g})")
    stop.add_argument("--gap", type=GAP, help="stop once the relative gap (energy - bound)/|energy| is at most this "
                      "(methods with a bound: " + ", ".join(m for m in METHODS if METHODS[m].bounded) + ")")
    stop.add_argument("--converge", type=GAP, metavar="REL",
                      help="stop once the best energy (and bound) moved by at most REL (relative) over the last "
                      f"--window iterations; 0 = run to the limits (default: the method's own, "
                      f"{_method_converge_defaults()})")
    stop.add_argument("--window", type=ITERATIONS, metavar="N",
                      help="iterations the convergence rule looks back (default: the method's own, see --converge)")


def add_method_option_args(p):
    group = p.add_argument_group("method options (each applies only to the methods named)")
    for entry in method_option_flags().values():
        rng = f"{entry['range']}; " if entry["range"] else ""
        group.add_argument(entry["flag"], **entry["kwargs"],
                           help=f"{entry['help']} ({rng}default {entry['default']}) [{', '.join(entry['methods'])}]")


def add_mapping_args(p, base: MappingConfig = MAP_DEFAULTS, *, seconds_flags=("--seconds",)):
    """Every mapping option, 'map' and 'run' alike; `base` is the command's defaults (shown in --help)."""
    p.add_argument("--config", type=Path, metavar="FILE",
                   help="start from this mapping config: a map's record (its .yaml or .npz: the map is made again "
                   "as it was), or a JSON object of MappingConfig fields (e.g. {\"method\": \"srmp\", \"model\": "
                   "{\"kind\": \"pcsm\"}}); the options given here override it, and a model option replaces "
                   "its model")
    p.add_argument("--method", choices=available_methods(), help=f"inference method (default {base.method})")
    add_model_args(p, base)
    add_grid_args(p, base)
    add_seed_arg(p, base)
    add_stop_args(p, base, seconds_flags=seconds_flags)
    add_method_option_args(p)
