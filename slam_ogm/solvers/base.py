"""What every solver shares: one call signature, typed options, one stop rule, one result and trace.

    solve(graph: RayGraph, model: SensorModel, options: XOptions | None = None, stop: Stop | None = None,
          *, callback: Callback = None, init_state: SolverState | None = None) -> Result

- `options`: the solver's own frozen dataclass (a subclass of `Options`), built with defaults when
  None. Every field is declared with `option(...)`: a default, a valid range or set of choices and
  a help text, which the registry (`slam_ogm.solvers.registry`) and the CLI read; values outside
  the range are a one-line `UserError` when the dataclass is built. Class attributes say what the
  solver is: `solver` (its name in messages), `bounded` (it computes a lower bound, so a gap
  tolerance applies), `default_iters` (its iteration limit when `Stop.max_iters` is None) and
  `default_converge` (its convergence tolerance and window when `Stop` leaves them None).
- `stop`: the rule every solver stops by (`Stop`): an iteration limit, a time budget (wall clock), a gap
  tolerance (solvers with a bound only; any other rejects a gap tolerance rather than ignoring
  it), and convergence: the best energy (and the best bound, where there is one) moving by at most
  `converge_tol` * |best energy| over the last `converge_window` iterations. Solvers may also
  stop on their own certificate (BP's messages settle; DD's slaves agree).
- `callback(iteration, energy, bound)` is called at every trace row; returning False stops the solver.
- `init_state`: `Result.state` of an earlier run of the same solver (warm start), where supported: a
  `SolverState`, each solver family's own subclass (BP's messages, DD's multipliers, SRMP's
  reparametrisation, MH's sample), whose fields say how an `OnlineMapper` carries them through a
  change of graph (`carried`).

`Tracer` implements the stop rule; a solver records one row per iteration (or per trace row)
and goes on while `record` returns True. `Result.info["stopped_by"]` says which rule ended it.
"""

from __future__ import annotations

import math
import time
from dataclasses import Field, asdict, dataclass, field, fields
from typing import Any, Callable, ClassVar, Optional

import numpy as np

from ..core.errors import UserError
from ..model.factors import EdgeSignature

Callback = Optional[Callable[[int, float, float], Optional[bool]]]

TRACE_COLUMNS = ("cpu_seconds", "wall_seconds", "iteration", "energy", "bound")

# Convergence default. One wall cell a solver gets right or wrong moves a PCSM map's energy by
# ~50 units; a 0.05 m cave map's energy is ~8e7, so 1e-5 of it is ~15 cells. Measured on the
# simulated cave (120 s, 0.05 m, 18 M edges, 20 CPU s per method): BP-max stops at iteration 26
# (5 s), BP-sum at 19 (5 s), both at the energy of the full 20 s run; DD and SRMP, whose bounds
# still climb, run to the budget (README "Stopping").
DEFAULT_CONVERGE_TOL = 1e-5
DEFAULT_CONVERGE_WINDOW = 10


# ----------------------------------------------------------------------------------------------
# options
# ----------------------------------------------------------------------------------------------

def option(default: Any, help: str, *, low: float | None = None, high: float | None = None,
           low_open: bool = False, high_open: bool = False, choices: tuple | None = None,
           flag: str | None = None) -> Any:
    """A solver option: its default, valid range ([low, high], open ends with low_open/high_open)
    or `choices`, and help text; `flag` names its CLI flag when not the field name."""
    return field(default=default, metadata={"help": help, "low": low, "high": high, "low_open": low_open,
                                            "high_open": high_open, "choices": choices, "flag": flag})


def describe_range(meta: dict) -> str:
    """'in (0, 1]', '>= 1', 'one of a, b' or '' (for help texts and messages)."""
    if meta.get("choices"):
        return "one of " + ", ".join(map(str, meta["choices"]))
    low, high = meta.get("low"), meta.get("high")
    if low is not None and high is not None:
        return f"in {'(' if meta['low_open'] else '['}{low:g}, {high:g}{')' if meta['high_open'] else ']'}"
    if low is not None:
        return f"{'>' if meta['low_open'] else '>='} {low:g}"
    if high is not None:
        return f"{'<' if meta['high_open'] else '<='} {high:g}"
    return ""


def in_range(value, meta: dict) -> bool:
    """Whether `value` lies in the range an `option` declares."""
    low, high = meta.get("low"), meta.get("high")
    if low is not None and not (value > low if meta["low_open"] else value >= low):
        return False
    if high is not None and not (value < high if meta["high_open"] else value <= high):
        return False
    return True


def check_value(owner: str, f: Field, value):
    """`value` for option `f`, converted to the option's type, or a UserError naming owner and option."""
    meta = f.metadata
    kind = type(f.default)
    where = f"{owner} option {f.name}"
    if kind is bool:
        if not isinstance(value, (bool, np.bool_)):
            raise UserError(f"{where} must be true or false, got {value!r}")
        return bool(value)
    if kind is int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer, float, np.floating)) \
                or not float(value).is_integer():
            raise UserError(f"{where} must be a whole number, got {value!r}")
        value = int(value)
    elif kind is float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise UserError(f"{where} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise UserError(f"{where} must be a finite number, got {value}")
    elif kind is str and not isinstance(value, str):
        raise UserError(f"{where} must be a string, got {value!r}")
    if meta.get("choices") and value not in meta["choices"]:
        raise UserError(f"{where} must be {describe_range(meta)}, got {value!r}")
    if not in_range(value, meta):
        raise UserError(f"{where} must be {describe_range(meta)}, got {value}")
    return value


@dataclass(frozen=True)
class Options:
    """Base of every solver's options dataclass (fields declared with `option`)."""

    solver: ClassVar[str] = "solver"
    bounded: ClassVar[bool] = False     # computes a lower bound: Stop.gap_tol applies
    default_iters: ClassVar[int] = 100  # iteration limit when Stop.max_iters is None
    # (converge_tol, converge_window) when Stop leaves them None
    default_converge: ClassVar[tuple[float, int]] = (DEFAULT_CONVERGE_TOL, DEFAULT_CONVERGE_WINDOW)

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name, check_value(self.solver, f, getattr(self, f.name)))

    @classmethod
    def from_dict(cls, values: dict, *, owner: str | None = None):
        """Build from a {field: value} mapping; a key that is no field is a UserError."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise UserError(f"option {unknown[0]!r} does not apply to method {owner or cls.solver} "
                            f"(its options: {', '.join(sorted(names)) or 'none'})")
        return cls(**values)

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------------------------
# warm-start state
# ----------------------------------------------------------------------------------------------

CARRIED_KINDS = ("edge", "ray", "cell")


def carried(per: str, *, fresh: Any = None, sum_of: str | None = None) -> dict:
    """The metadata of a `SolverState` field that outlives a change of graph (`OnlineMapper`'s splices): an
    array with one value per "edge" (carried by ray and position along it), per "ray" (by ray; `fresh`: what a
    re-traced ray's value starts at) or per "cell" (by cell; `sum_of`: the per-edge field whose sum over each
    cell's edges it is, which the carrier keeps so)."""
    if per not in CARRIED_KINDS:
        raise ValueError(f"per must be one of {CARRIED_KINDS}, got {per!r}")
    return {"per": per, "fresh": fresh, "sum_of": sum_of}


@dataclass(kw_only=True, slots=True)
class SolverState:
    """What a solver leaves in `Result.state` for a warm start (`init_state`); each family has its own subclass.

    signature: `factors.edge_signature` of the graph its per-edge arrays belong to (a warm start checks that
    its graph extends that one). in_place: the caller hands the arrays over, to be updated where they are
    (no copy; `OnlineMapper`'s updates). The other fields are the solver's, declared with `carried` when
    they outlive a change of graph (`field(metadata=carried(...))`); a field without is an input of one
    solve only.
    """

    signature: EdgeSignature | None = None
    in_place: bool = False

    @classmethod
    def carried_fields(cls, per: str) -> tuple[str, ...]:
        """The names of the fields carried `per` "edge", "ray" or "cell"."""
        return tuple(f.name for f in fields(cls) if f.metadata.get("per") == per)

    @classmethod
    def fresh_value(cls, name: str) -> Any:
        """What a re-traced ray's value of per-ray field `name` starts at."""
        return next(f.metadata["fresh"] for f in fields(cls) if f.name == name)

    @classmethod
    def cell_sums(cls) -> dict[str, str]:
        """{per-cell field: the per-edge field it is the cell sums of}."""
        return {f.name: f.metadata["sum_of"] for f in fields(cls) if f.metadata.get("sum_of")}

    def arrays(self, per: str) -> dict[str, np.ndarray]:
        """The fields carried `per` "edge", "ray" or "cell" that hold an array, by name."""
        return {name: getattr(self, name) for name in self.carried_fields(per) if getattr(self, name) is not None}


def expect_state(init_state: SolverState | None, kind: type[SolverState], solver: str) -> None:
    """A warm start from another solver's state is a UserError (a state of `kind` or None passes)."""
    if init_state is not None and not isinstance(init_state, kind):
        raise UserError(f"{solver} takes a {kind.__name__} as init_state, got a {type(init_state).__name__}: "
                        "it comes from another solver")


# ----------------------------------------------------------------------------------------------
# the stop rule
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Stop:
    """When a solver stops: the first of these that holds.

    max_iters        iterations (sweeps, passes); None: the solver's `Options.default_iters`
    max_seconds      seconds of wall-clock time from the solver's start (kernels are compiled before
                     it): what a user waiting for a map expects, whatever the number of cores. The
                     trace keeps the process's CPU time beside it (the paper's measure, which adds
                     up over threads: two cores spend 2 CPU s a second)
    gap_tol          relative gap (best energy - best bound) / |best energy| at or below this
                     (solvers with a bound only; 0 = off)
    converge_tol     the best energy, and the best bound where the solver has one, moved by at most
    converge_window  converge_tol * |best energy| over the last converge_window iterations (0 = off):
                     a dual solver whose bound still climbs has not converged, even when its
                     primal stalls (DD's and SRMP's best energies plateau for 10-20 iterations
                     and then drop again on the cave). None: the solver's `Options.default_converge`.
    """

    max_iters: int | None = None
    max_seconds: float = math.inf
    gap_tol: float = 0.0
    converge_tol: float | None = None
    converge_window: int | None = None

    def __post_init__(self) -> None:
        if self.max_iters is not None:
            if isinstance(self.max_iters, bool) or not float(self.max_iters).is_integer() or self.max_iters < 1:
                raise UserError(f"max_iters must be a whole number >= 1, got {self.max_iters}")
            object.__setattr__(self, "max_iters", int(self.max_iters))
        if not (self.max_seconds > 0):
            raise UserError(f"max_seconds must be positive, got {self.max_seconds}")
        if not (self.gap_tol >= 0):
            raise UserError(f"gap tolerance must be >= 0, got {self.gap_tol}")
        if self.converge_tol is not None and not (self.converge_tol >= 0):
            raise UserError(f"convergence tolerance must be >= 0, got {self.converge_tol}")
        if self.converge_window is not None:
            if isinstance(self.converge_window, bool) or not float(self.converge_window).is_integer() \
                    or self.converge_window < 1:
                raise UserError(f"convergence window must be a whole number >= 1, got {self.converge_window}")
            object.__setattr__(self, "converge_window", int(self.converge_window))

    def converge_for(self, options: "Options") -> tuple[float, int]:
        """(tolerance, window) of the convergence rule for a solver with `options`."""
        tol, window = options.default_converge
        return (tol if self.converge_tol is None else self.converge_tol,
                window if self.converge_window is None else self.converge_window)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Result:
    method: str
    labels: np.ndarray                      # (N,) uint8, 1 = occupied
    energy: float                           # forward-model energy of `labels`
    bound: float = math.nan                 # best lower bound on the minimum energy (dual solvers)
    marginals: np.ndarray | None = None     # (N,) float32 P(occupied) where the solver computes it
    trace: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # rows of TRACE_COLUMNS
    info: dict = field(default_factory=dict)
    state: SolverState | None = None        # what a warm start needs (multipliers, messages); None: no warm start

    @property
    def cpu_seconds(self) -> float:
        """CPU seconds at the last trace row (0 without a trace)."""
        return float(self.trace[-1, 0]) if len(self.trace) else 0.0

    @property
    def gap(self) -> float:
        """Relative optimality gap (energy - bound) / |energy|; NaN without a bound."""
        if math.isnan(self.bound) or self.energy == 0:
            return math.nan
        return (self.energy - self.bound) / abs(self.energy)


def require_bound_for_gap(name: str, options_class: type[Options], stop: Stop | None) -> None:
    """A gap tolerance on a solver with no lower bound is a UserError, not a rule silently ignored."""
    if stop is not None and stop.gap_tol > 0 and not options_class.bounded:
        raise UserError(f"{name} computes no lower bound, so a gap tolerance does not apply "
                        f"(got {stop.gap_tol:g})")


class Tracer:
    """Records (cpu s, wall s, iteration, energy, bound) and applies the `Stop` rule.

    The budget is wall-clock time (`elapsed`); CPU time is process time, as the paper measured, and is
    what the trace's first column and `Result.cpu_seconds` hold. `converging`
    may be switched off by a solver while its energies do not yet mean convergence (MH's burn-in).
    """

    def __init__(self, stop: Stop | None, options: Options, *, callback: Callback = None):
        stop = Stop() if stop is None else stop
        require_bound_for_gap(options.solver, type(options), stop)
        self.stop = stop
        self.converge_tol, self.converge_window = stop.converge_for(options)
        self.max_iters = options.default_iters if stop.max_iters is None else stop.max_iters
        self.max_seconds = stop.max_seconds
        self.callback = callback
        self.converging = True
        self.rows: list[tuple[float, float, int, float, float]] = []
        self.best_energy = math.inf
        self.best_bound = -math.inf
        self._history: list[tuple[float, float, float]] = []  # (iteration, best energy, best bound) per row
        self._cpu0 = time.process_time()
        self._wall0 = time.perf_counter()
        self.stopped_by: str | None = None

    def elapsed(self) -> float:
        """Wall-clock seconds since the solver started: what the time budget counts."""
        return time.perf_counter() - self._wall0

    def out_of_budget(self, iteration: float) -> bool:
        """The iteration limit or the time budget is reached (for solvers deciding on a last pass)."""
        return iteration >= self.max_iters or self.elapsed() >= self.max_seconds

    def _stop(self, reason: str) -> None:
        if self.stopped_by is None:
            self.stopped_by = reason

    def _converged(self, iteration: float) -> bool:
        """Neither the best energy nor (where there is one) the best bound moved by more than
        converge_tol * |best energy| since the last row at least converge_window iterations ago."""
        if not (self.converge_tol > 0 and self.converging and math.isfinite(self.best_energy)):
            return False
        for it, best, bound in reversed(self._history):
            if it <= iteration - self.converge_window:
                tol = self.converge_tol * abs(self.best_energy)
                bound_rise = self.best_bound - bound if bound > -math.inf else 0.0  # -inf: no bound yet
                return best - self.best_energy <= tol and bound_rise <= tol
        return False

    def record(self, iteration: float, energy: float, bound: float = math.nan) -> bool:
        """Add a row; return True while the solver should go on."""
        self.rows.append((time.process_time() - self._cpu0, self.elapsed(), iteration, energy, bound))
        self.best_energy = min(self.best_energy, energy)
        if not math.isnan(bound):
            self.best_bound = max(self.best_bound, bound)
        self._history.append((iteration, self.best_energy, self.best_bound))
        if self.callback is not None and self.callback(iteration, energy, bound) is False:
            self._stop("callback")
        if iteration >= self.max_iters:
            self._stop("max_iters")
        if self.elapsed() >= self.max_seconds:
            self._stop("max_seconds")
        gap_tol = self.stop.gap_tol
        if gap_tol > 0 and self.best_bound > -math.inf and math.isfinite(self.best_energy):
            if self.best_energy - self.best_bound <= gap_tol * abs(self.best_energy):
                self._stop("gap")
        if self._converged(iteration):
            self._stop("converged")
        return self.stopped_by is None

    def array(self) -> np.ndarray:
        return np.array(self.rows, dtype=np.float64).reshape(-1, 5)

    @property
    def bound(self) -> float:
        return self.best_bound if self.best_bound > -math.inf else math.nan
