"""`OnlineMapper`: a forward-model map that follows a gtsam estimate, loop closures included.

A gtsam user registers each scan under the key of its Pose2 variable (`add_scan`) and hands
the mapper the current estimate whenever it likes (`update(isam.calculateEstimate())`). The
map is the solution of an inference problem over rays, so following the estimate is:

1. re-trace the scans whose pose moved by more than `tolerance` since they were traced (and
   the new ones), on a grid grown when the robot leaves it;
2. splice the ray graph: the moved scans' old rays out, their new rays in (slam_ogm.graph.splice,
   CSR-level numpy/numba; the graph is kept in (key, beam) order, so it is the graph a batch
   trace of the same poses would give, ray for ray);
3. warm-start the solver from its previous state for a bounded budget: every per-edge array of
   `Result.state` (SRMP's reparametrisation, DD's multipliers, BP's messages) is carried by ray
   identity (scan key, beam). Kept rays keep theirs; new rays start at 0, and so do re-traced ones
   unless `transfer` (BP's default) gives them their old values by distance from the sensor: its range
   does not change, so free space stays free space and the hit stays the hit. Dual bounds stay
   valid whatever the carried values (SRMP recomputes its unaries from them, DD removes their
   residual on its first pass). The previous labels are the solver's first primal candidate.

An update costs what changed, not the size of the map: besides the splice (see splice.py), the
mapper keeps through it what would otherwise take a pass over every edge: BP's beliefs as the
cell sums of its messages (handed to the solver in place), every ray's energy under the labels it
was summed at, each cell's observing edges, and fill_shadows' tally (factors.ShadowTally). The
20-minute simulated cave run (15,000 scans, 158 updates, 173 M edges at the end, bp-max): median
update 0.58-0.61 CPU s, the whole online run 2.4-2.7x the offline run's CPU over three runs of the bench
(9.9x when every update summed, copied and sorted every edge), and updates trace in memory the mapper
keeps (`reserve`).

Tolerance: a scan is re-traced when some point it traced may have moved more than
`tolerance` metres, bounded by |delta t| + reach |delta theta| (reach = its longest traced ray).
The default, a quarter of a cell, keeps every stale ray within a quarter cell of where it should
be, below what the map can show, while an iSAM2 relinearisation that nudges far poses by
micrometres re-traces nothing. `tolerance=0` re-traces every scan that moved at all.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from ..core.errors import UserError
from ..core.grid import GridSpec, check_cell_budget
from ..core.scans import LaserScans
from ..core.se2 import se2_compose, wrap_angle
from ..core.workspace import Workspace, empty, zeros
from ..graph.parallel import add_ray_sums
from ..graph.raygraph import RayGraph, reserve_transpose
from ..graph.splice import RayTable, match_rays, shift_cell_values, shift_cells, splice, transfer_edge_values
from ..graph.tracing import dist_scale_for, reserve_tracing, trace_rays
from ..maps.files import save_map
from ..model.factors import edge_signature
from ..model.tables import graph_args, has_tables, reserve_tables, tables_pay
from ..solvers import get_method
from ..solvers.base import Result, SolverState
from ..solvers.shadows import ShadowTally
from .config import MappingConfig
from .pipeline import calibrate_model, grid_for
from .selection import HOLD_OUT
from .session import (
    MANIFEST,
    config_from_meta,
    config_meta,
    map_generation,
    map_of_session,
    read_session,
    session_path,
    write_session,
)
from .solve import compile_solver, run_solver

DEFAULT_UPDATE_ITERS = 10
# BP's warm-started messages settle in a few sweeps: re-traced rays keep theirs by distance (transfer) and
# take their first update undamped (bp.BPState.undamped_rays). Measured with `run --online`,
# bp-max, the beam model, an update every 10 key scans, 3 / 2 sweeps an update: intel (every 10th scan
# held out), held-out beams within one cell averaged over the updates 0.7293 / 0.7264, for 20.3 / 19.0 CPU s
# of the whole run; the simulated cave (300 s), F1 against the floor plan averaged over the updates
# 0.8678 / 0.8661. Before (5 damped sweeps, re-traced rays from 0): 0.7269 for 26.5 CPU s, and 0.8650.
UPDATE_ITERS = {"bp-max": 3, "bp-sum": 3}
# Room kept for a loop closure's trace (OnlineMapper's reserve): the share of the graph, and the cells a trace
# plans over those it keeps (min_chord drops corner clips: 1.31 on the hospital world at 5 cm)
RESERVE = 0.6
RESERVE_WHOLE_EDGES = 20_000_000  # up to this many edges (~0.5 GB of room), room for re-tracing every scan
PLANNED_OVER_KEPT = 1.35
CALIBRATE_GROWTH = 10  # with calibrate: the model is fitted again once the scans have grown this many times
# the usable range (config.usable_range None) is decided again on every scan once they have grown this many times:
# the no-returns' noise, or the sensor's reach, may show only in later scans, and the offline map decides it on the
# whole log
USABLE_RANGE_GROWTH = CALIBRATE_GROWTH
# with calibrate and config.choose_model: the model is chosen among selection's candidates by the fits of at least
# this many scans, a choice judged on at least ten held-out scans (every HOLD_OUT-th of the sample); the fits of fewer
# fit config's beam model alone (a choice on one or two held-out scans, as intel's first update of 9 scans made, is a
# toss)
CHOOSE_MIN_SCANS = 10 * HOLD_OUT


SESSION_KIND = "online mapper"  # what OnlineMapper.save writes (session.py)

ONLINE_BUDGET = 30.0  # seconds of the first solve (each later one: a tenth), `slam-ogm run --online`'s default --budget


def online_config(**fields) -> MappingConfig:
    """The mapping settings of `slam-ogm run` (offline and --online) and of an OnlineMapper given none:
    `MappingConfig()`'s, what `slam-ogm map` makes (the default method with the beam model, to be calibrated
    on the scans), with an ONLINE_BUDGET first solve; `fields` override them."""
    return MappingConfig(**{"max_seconds": ONLINE_BUDGET, **fields})


def default_update_iters(method: str) -> int:
    """Sweeps of a warm-started update by default: UPDATE_ITERS, else DEFAULT_UPDATE_ITERS (10; see OnlineMapper)."""
    return UPDATE_ITERS.get(method, DEFAULT_UPDATE_ITERS)


def describe_key(key: int) -> str:
    """A gtsam key as gtsam prints it: 'x5' for symbol('x', 5), '5' for a plain integer."""
    import gtsam

    return gtsam.DefaultKeyFormatter(int(key))


@dataclass
class UpdateReport:
    """What one `update` did and cost."""

    scans: int                 # scans registered
    scans_retraced: int
    rays_retraced: int
    rays: int                  # rays in the graph after the update
    edges: int
    grid_grown: bool
    cpu_seconds: float         # the whole update (trace, splice, solve)
    trace_seconds: float       # CPU seconds of tracing and splicing
    solve_seconds: float
    energy: float
    bound: float
    warm: bool
    refit: bool = False        # the model was fitted (calibrate) at this update: every ray swept under it


@dataclass
class OnlineMap:
    """The mapper's current map: flat (N,) arrays on `grid` (row iy, column ix at iy * nx + ix)."""

    grid: GridSpec
    labels: np.ndarray               # uint8, 1 = occupied
    marginals: np.ndarray | None     # float32 P(occupied), where the method has them
    observed: np.ndarray             # bool, cells some ray crosses
    energy: float
    bound: float
    result: Result | None = field(default=None, repr=False)


def _in_use(buffer: str) -> property:
    """The first n_scans slots of the per-slot array `buffer`, as a view (writes go through)."""
    return property(lambda self: getattr(self, buffer)[:self.n_scans])

class OnlineMapper:
    """A map beside a user's gtsam estimate; see the module docstring.

    config: the mapping settings (method, model, resolution, margin, usable range, budget of
        the first solve: max_iters / max_seconds). Default: `online_config()`, what `slam-ogm run --online`
        maps with: `slam-ogm map`'s defaults (the default method with the beam model, calibrated: see
        calibrate) and an ONLINE_BUDGET first solve.
    update_iters / update_seconds: budget of every later, warm-started solve (default
        `default_update_iters(method)`: 3 sweeps for BP, 10 iterations for the others; and config.max_seconds / 10
        seconds). update_seconds is CPU time, update_seconds on each core the kernels run on (numba's threads),
        not wall-clock time as the first solve's budget: on an idle machine about the same, but on a loaded one
        a wall-clock budget stopped loop closures' updates one or two sweeps short (on 2 cores at load 8, 3 s of
        wall time stopped the 20-minute cave run's 54 % closure after one of its three sweeps, 15 % above
        the cold rebuild's energy against 0.01 %), so that an update's map depended on the machine's load
        rather than on what changed. Fixed rather than by convergence: at loop
        closures of the cave that re-trace 40-80 % of the scans, SRMP's energy falls in steps 5-17
        sweeps apart, warm or cold, and its bound after the first warm sweep is the cold one's, so
        no stall rule tried stopped at a better energy per CPU second than 10 sweeps.
    tolerance: metres a scan may move before it is re-traced (default resolution / 4).
    sensor_pose: (x, y, theta) of the laser in the frame of the Pose2 variables (default the
        identity: the variables are the laser's poses).
    grow: metres added beyond what is needed when the grid must grow (at least a quarter of
        its extent), so that a robot exploring new ground re-grows it rarely.
    transfer: carry a re-traced ray's solver state by distance along the ray instead of restarting it
        at 0. "auto" (default): for BP, whose warm updates also take a re-traced ray's first update whole
        (undamped: `bp.BPState.undamped_rays`), and not for the others: on the cave world
        (SRMP, 40 % of the scans moved by a few cm) restarting gave lower energies and maps closer to a
        cold solve's (occupied F1 0.97 against 0.96). For BP, at the loop closures of the 20-minute cave
        run that re-trace 44 % and 54 % of the scans, 3 sweeps end 0.26 % and 0.01 % above the cold
        rebuild's energy (occupied F1 0.991 and 0.9997 against it), against 3.3 % and 3.2 % (0.985 and
        0.991) without transfer; two of intel's (69 % and 95 % re-traced): 0.01 % and 0.35 % against 0.21 % and
        6.9 %.
    calibrate: fit the model to the scans at their current poses as `slam-ogm map` fits it to its log
        (`pipeline.calibrate_model`: chosen among the candidates of selection.py when config.choose_model, then
        fitted; the map's probabilities at the scales the fit found): at the first update, and again whenever the
        scans have grown CALIBRATE_GROWTH-fold since the last fit (10, 100, 1000 scans...), so that a model fitted
        to a run's first few scans does not stay. The model is chosen by the fits of at least CHOOSE_MIN_SCANS
        scans (those of fewer fit config's beam model alone: intel's first update has 9 scans, and chooses at
        its 91st). `calibration` holds the last fit. A new fit changes
        the energies, not the graph (warm starts carry over), unless it moves how far hit rays are
        traced past their readings (the chord shape): then every scan is re-traced. "auto" (default): on
        when no config is given (the default beam model is a starting point, not a fit), else off: a
        given config's model is used as given.
    local: BP's warm updates sweep the rays re-traced since the last update (new scans, moved ones),
        and from each sweep on the rays through the cells it flipped; the other rays keep their messages
        (`bp.BPState.active_rays`), so that an update's sweeps cost what changed. Measured
        (intel, `run --online`, bp-max): 20 % less CPU in the updates, held-out beams within one cell
        averaged over the updates 0.7266 against 0.7282 with every ray swept; the simulated cave: 11 %
        less, the same F1. The other methods sweep every ray.
    settle: local BP updates also sweep the rays whose messages were still settling at their last update
        (bp.SETTLING_TOL), e.g. those a loop closure re-traced, so that they go on until they settle instead
        of keeping what one update's few sweeps gave them. Off by default: on the 20-minute simulated cave run
        it cost 31 % more CPU in the updates (the whole run 3.10x the offline run's against 2.76x) for a mean
        F1 over the updates of 0.9300 against 0.9267; without it, the update at its largest loop closure (54 %
        of the scans moved) comes within 0.0023 F1 of a cold rebuild.
    reserve: share of the scans an update can re-trace into memory the mapper already holds (default
        RESERVE; every scan on graphs of at most RESERVE_WHOLE_EDGES edges, where that costs little). Such an
        update traces, and fills its rays' tables and carried state, in a `Workspace` kept from one update
        to the next, grown (and touched) as the graph grows so that it holds that share of the graph's rays
        and edges: a loop closure that moves up to that share asks for no new memory. A re-trace of more
        scans (e.g. the first update) works in new memory and gives it back; 0: every update does.
        What it saves is first touches: on the project's machine, memory left free for 2 s costs ~4 ms a
        MB to touch again (the host takes back free guest memory), and the update at the 20-minute run's
        largest loop closure (54 % of the scans) asked for 1.1 GB; replayed with 3 s idle before it, that
        update cost 0.22-0.28 of a cold rebuild against 0.31-0.38 in new memory, the same map. What it
        costs: about 14 bytes an edge held beside the graph's 23 and its transpose's 5 (1.4 GB at that
        closure's 100 M edges; the replay's peak RSS 4.8 GB against 3.7 with reserve 0).
    """

    def __init__(self, config: MappingConfig | None = None, *, update_iters: int | None | str = "auto",
                 update_seconds: float | None = None, tolerance: float | None = None,
                 sensor_pose=(0.0, 0.0, 0.0), grow: float = 5.0, transfer: bool | str = "auto",
                 calibrate: bool | str = "auto", local: bool = True, settle: bool = False,
                 reserve: float | None = None):
        if calibrate not in (True, False, "auto"):
            raise UserError(f"calibrate must be True, False or 'auto', got {calibrate!r}")
        if calibrate == "auto":
            calibrate = config is None
        self.config = config if config is not None else online_config()
        if calibrate and self.config.model.kind != "beam":
            raise UserError(f"calibrate fits the beam model; config's model is {self.config.model.kind}")
        self.calibrate = bool(calibrate)
        self.reserve = RESERVE if reserve is None else float(reserve)
        if not 0.0 <= self.reserve <= 1.0:
            raise UserError(f"reserve must be a share of the graph between 0 and 1, got {reserve}")
        self.local = bool(local)
        self.settle = bool(settle)
        self.calibration = None  # calibrate.Calibration of the last fit, with calibrate
        self._calibrated_scans = 0  # scans the last fit saw
        res = self.config.resolution
        self.tolerance = res / 4.0 if tolerance is None else float(tolerance)
        if not (self.tolerance >= 0 and math.isfinite(self.tolerance)):
            raise UserError(f"tolerance must be a non-negative number of metres, got {tolerance}")
        if update_iters == "auto":
            update_iters = default_update_iters(self.config.method)
        if update_iters is not None and update_iters < 1:
            raise UserError(f"update_iters must be at least 1, got {update_iters}")
        self.update_iters = update_iters
        self.update_seconds = self.config.max_seconds / 10.0 if update_seconds is None else float(update_seconds)
        self.sensor_pose = np.asarray(sensor_pose, dtype=np.float64).reshape(3)
        self.grow = float(grow)
        self.transfer = self._method.local_updates if transfer == "auto" else bool(transfer)
        # the scans, in registration order (their slot)
        self._keys: list[int] = []            # gtsam key of every slot
        self._variables: dict[int, int] = {}  # key -> index of the variable (first registration order)
        self._variable_of: list[int] = []     # slot -> its variable's index
        # per-slot arrays, grown by doubling (amortised O(1) per add_scan); only [:n_scans] is in use
        self._relative_buf = np.zeros((0, 3))      # scan pose in its variable's frame
        self._traced_buf = np.zeros((0, 3))        # sensor pose each scan was traced at (NaN: not yet)
        self._reach_buf = np.zeros(0)              # longest traced ray of each scan
        self._clipped_buf = np.zeros(0, dtype=bool)  # some ray of the scan left the grid
        self._ranges = np.zeros((0, 0), dtype=np.float32)
        self._angles: np.ndarray | None = None
        self._max_range = math.nan
        self._min_range = 0.0
        self._table: RayTable | None = None
        # the solver's state (Result.state) between updates: its class, and its arrays per edge, cell and ray
        self._state_class: type[SolverState] | None = None
        self._edge_state: dict[str, np.ndarray] = {}
        self._cell_state: dict[str, np.ndarray] = {}
        self._ray_state: dict[str, np.ndarray] = {}
        self._observations: np.ndarray | None = None  # (N,) observing edges of each cell (RayGraph.observation_counts)
        # fill_shadows kept up to date: the tally, the labels it counted (the solver's), each ray's first occupied cell
        self._shadows: ShadowTally | None = None
        self._counted_labels: np.ndarray | None = None
        self._shadow_first = np.zeros(0, dtype=np.int32)
        self._result: Result | None = None
        # what an update traces, and the transposes, are made in memory kept from one update to the next
        self._workspace = Workspace()
        self._usable = math.nan  # usable range: config's, else decided on the scans (_decide_usable_range)
        self._ranged_scans = 0  # the scans it was last decided on
        self.history: list[UpdateReport] = []

    # ------------------------------------------------------------------------------------------
    # Registering scans
    # ------------------------------------------------------------------------------------------

    @property
    def n_scans(self) -> int:
        return len(self._keys)

    @property
    def keys(self) -> list[int]:
        return list(self._keys)

    def add_scan(self, key: int, ranges, angles, *, max_range: float, min_range: float = 0.0,
                 relative=None) -> None:
        """Register a scan taken at the pose of gtsam variable `key` (a Pose2 key, e.g. X(i), or an int).

        ranges (K,) metres, readings >= max_range mean no return, NaN/inf/below min_range are dropped;
        angles (K,) beam angles in the sensor frame. Every scan shares the first scan's beam layout.
        relative: (x, y, theta) of this scan in the frame of `key`'s pose, for scans between key
        frames: several scans can follow one variable that way (without it a key is taken once).
        The scan is traced at the next `update`.
        """
        try:
            key = int(key)
        except (TypeError, ValueError):
            raise UserError(f"scan key must be a gtsam key (an integer such as X(5)), got {key!r}") from None
        if not 0 <= key < 2**64:
            raise UserError(f"scan key {key} is not a gtsam key (0 <= key < 2^64)")
        if key in self._variables and relative is None:
            raise UserError(f"scan key {describe_key(key)} is already registered (give relative= to attach "
                            "more scans to one variable)")
        rel = np.zeros(3) if relative is None else np.asarray(relative, dtype=np.float64).reshape(-1)
        if rel.shape != (3,) or not np.all(np.isfinite(rel)):
            raise UserError(f"scan {describe_key(key)}: relative pose must be 3 finite numbers (x, y, theta)")
        ranges = np.asarray(ranges, dtype=np.float32).reshape(-1)
        angles = np.asarray(angles, dtype=np.float64).reshape(-1)
        if self._angles is None:
            probe = LaserScans(poses=np.zeros((1, 3)), ranges=ranges[None], angles=angles, max_range=float(max_range),
                               min_range=float(min_range), name=f"scan {describe_key(key)}")  # checks them
            self._angles, self._max_range, self._min_range = probe.angles, probe.max_range, probe.min_range
            self._ranges = np.zeros((0, ranges.shape[0]), dtype=np.float32)
        elif (angles.shape != self._angles.shape or not np.allclose(angles, self._angles)
              or float(max_range) != self._max_range or float(min_range) != self._min_range):
            raise UserError(f"scan {describe_key(key)}: beam angles / range limits differ from the first scan's; "
                            "an OnlineMapper takes one laser")
        if ranges.shape[0] != self._angles.shape[0]:
            raise UserError(f"scan {describe_key(key)}: {ranges.shape[0]} ranges for {self._angles.shape[0]} beams")
        slot = len(self._keys)
        if slot == self._ranges.shape[0]:
            self._ranges = _with_room(self._ranges, 0.0)
            self._relative_buf = _with_room(self._relative_buf, 0.0)
            self._traced_buf = _with_room(self._traced_buf, np.nan)
            self._reach_buf = _with_room(self._reach_buf, 0.0)
            self._clipped_buf = _with_room(self._clipped_buf, False)
        self._ranges[slot] = ranges
        self._relative_buf[slot] = rel
        self._keys.append(key)
        self._variable_of.append(self._variables.setdefault(key, len(self._variables)))

    # views of the per-slot arrays in use (writes go through to the buffers)
    _relative = _in_use("_relative_buf")
    _traced_pose = _in_use("_traced_buf")
    _reach = _in_use("_reach_buf")
    _clipped = _in_use("_clipped_buf")

    # ------------------------------------------------------------------------------------------
    # Following the estimate
    # ------------------------------------------------------------------------------------------

    def sensor_poses(self, values) -> np.ndarray:
        """(T, 3) sensor poses of the registered scans (registration order) from a gtsam.Values."""
        if not self._keys:
            raise UserError("no scan registered: call add_scan before update")
        poses = np.empty((len(self._variables), 3))
        for slot, key in enumerate(self._variables):
            if not values.exists(key):
                raise UserError(f"the Values has no pose for scan key {describe_key(key)} (registered by add_scan)")
            try:
                p = values.atPose2(key)
            except RuntimeError:
                raise UserError(f"the Values holds a non-Pose2 under scan key {describe_key(key)}") from None
            poses[slot] = (p.x(), p.y(), p.theta())
        if not np.all(np.isfinite(poses)):
            bad = list(self._variables)[int(np.flatnonzero(~np.isfinite(poses).all(axis=1))[0])]
            raise UserError(f"the pose of scan key {describe_key(bad)} is not finite")
        poses = poses[np.asarray(self._variable_of)]
        if np.any(self._relative != 0):
            poses = se2_compose(poses, self._relative)
        if np.any(self.sensor_pose != 0):
            poses = se2_compose(poses, self.sensor_pose)
        return poses

    def moved(self, poses: np.ndarray, tolerance: float | None = None) -> np.ndarray:
        """(T,) bool: scans never traced, or whose traced points may have moved more than
        `tolerance` (default self.tolerance; 0: moved at all)."""
        tolerance = self.tolerance if tolerance is None else tolerance
        old = self._traced_pose
        shift = np.hypot(poses[:, 0] - old[:, 0], poses[:, 1] - old[:, 1])
        turn = np.abs(wrap_angle(poses[:, 2] - old[:, 2]))
        with np.errstate(invalid="ignore"):
            return ~(shift + self._reach * turn <= tolerance)  # NaN (never traced) counts as moved

    def update(self, values, *, full: bool = False) -> UpdateReport:
        """Follow the estimate `values` (e.g. iSAM2's calculateEstimate()): re-trace, splice, solve.

        The first update solves cold with the config's budget, later ones warm-start with the
        update budget. full=True re-traces every scan that moved at all (tolerance 0), so the graph
        is ray for ray the one a batch trace of these poses gives, and solves it from scratch with
        the config's budget: the map an offline run makes from these poses (e.g. the last map of
        a run). Why not warm: on the simulated cave and
        intel, warm solves settle 0.01-2 % above the cold energy in maps whose occupied cells
        differ by 8-20 % (F1 0.78-0.94), while the cold solve on the spliced graph gives the
        offline map (F1 1.0); its state warm-starts the updates after it. When nothing moved and
        not full, the map is left as it is.
        """
        cpu0 = time.process_time()
        poses = self.sensor_poses(values)
        retrace_all = self._decide_usable_range(poses)
        refit = self.calibrate and self.n_scans >= CALIBRATE_GROWTH * self._calibrated_scans
        if refit and self._fit_model(poses):
            retrace_all = True
        moved = self.moved(poses, 0.0 if full else None)
        if retrace_all:
            moved[:] = True
        grid, grown = self._fitted_grid(poses, moved)
        if grown:
            moved |= self._clipped  # rays cut at the old edge reach further now
        if not moved.any() and not full and not refit and self._result is not None:
            report = self._report(0, 0, False, time.process_time() - cpu0, 0.0, 0.0, False)
            self.history.append(report)
            return report
        retraced_scans = np.flatnonzero(moved)
        if retraced_scans.size:
            table, n_new = self._retrace(poses, retraced_scans, grid)
        else:  # a full re-solve of an unchanged graph
            table, n_new = self._table, 0
        trace_cpu = time.process_time() - cpu0
        method = self._method
        warm = self._result is not None and method.warm_startable and not full
        config, budget = self.config, None
        if self._result is not None and not full:
            config = dataclasses.replace(self.config, max_iters=self.update_iters, max_seconds=math.inf)
        init_state = self._init_state(table.graph) if warm else None
        retraced_rays = np.isin(table.slot, retraced_scans)
        if init_state is not None and method.local_updates:
            init_state.undamped_rays = retraced_rays  # their messages are a guess: BP takes their first update whole
        if init_state is not None and self.local and not refit and method.local_updates:
            # (after a new fit every ray's energies changed: every ray is swept)
            init_state.active_rays = retraced_rays  # the others keep their messages
            if self.settle:  # but for those still settling at their last update: they go on until they settle
                unsettled = init_state.unsettled_rays
                init_state.active_rays = retraced_rays | (False if unsettled is None else unsettled)
        shadows = config.fill_shadows and method.forward_model
        if config is not self.config:  # counted from the solve's start, as a wall-clock budget is: after its kernels
            compile_solver(config, init_state)
            budget = _CPUBudget(self.update_seconds * numba.get_num_threads())
        t_solve = time.process_time()
        result = run_solver(table.graph, dataclasses.replace(config, fill_shadows=False) if shadows else config,
                            callback=budget, **({"init_state": init_state} if init_state is not None else {}))
        if budget is not None and budget.spent:
            result.info["stopped_by"] = "update_seconds (CPU)"
        solve_cpu = time.process_time() - t_solve
        if shadows:
            result.labels = self._fill_shadows(table.graph, result.labels, retraced_rays)
        self._keep_state(result)
        self._reserve()
        self._result = result
        report = self._report(len(retraced_scans), n_new, grown, time.process_time() - cpu0, trace_cpu, solve_cpu,
                              warm, refit)
        self.history.append(report)
        return report

    def _report(self, scans, rays, grown, cpu, trace_cpu, solve_cpu, warm, refit=False) -> UpdateReport:
        g = self._table.graph
        r = self._result
        return UpdateReport(scans=self.n_scans, scans_retraced=int(scans), rays_retraced=int(rays), rays=g.n_rays,
                            edges=g.n_edges, grid_grown=bool(grown), cpu_seconds=cpu, trace_seconds=trace_cpu,
                            solve_seconds=solve_cpu, energy=float(r.energy), bound=float(r.bound), warm=bool(warm),
                            refit=bool(refit))

    # ------------------------------------------------------------------------------------------
    # Grid, tracing, splicing
    # ------------------------------------------------------------------------------------------

    def _scans_at(self, poses: np.ndarray, slots: np.ndarray) -> LaserScans:
        ranges = self._ranges[slots]
        return LaserScans(poses=poses[slots], ranges=ranges, angles=self._angles, max_range=self._max_range,
                          min_range=self._min_range, _derived=True)

    @property
    def usable_range(self) -> float:
        """How far free space is traced (metres): config.usable_range, else what the scans show
        (LaserScans.default_usable_range, as the offline mapping stage chooses it on the whole log), decided
        at the first update and again once the scans have grown USABLE_RANGE_GROWTH times. Every ray of the
        graph is traced to it. NaN before the first update."""
        return self._usable

    def _decide_usable_range(self, poses: np.ndarray) -> bool:
        """The usable range decided on every scan at `poses`, at the first update and after USABLE_RANGE_GROWTH
        times the scans it was last decided on; True when it moved (every scan is then re-traced, on the
        distance scale that follows). A first update that sees no open space cannot tell noisy no-returns
        (LaserScans.no_return_spread) from walls, and would keep tracing them as walls."""
        if not math.isnan(self._usable) and self.n_scans < USABLE_RANGE_GROWTH * self._ranged_scans:
            return False
        usable = self.config.usable_range_for(self._scans_at(poses, np.arange(self.n_scans)))
        moved = not math.isnan(self._usable) and usable != self._usable
        self._usable, self._ranged_scans = usable, self.n_scans
        return moved

    def _fit_model(self, poses: np.ndarray) -> bool:
        """Calibrate the model on every scan at `poses`; True when hit rays must now be traced to another
        length past their readings (then every scan is re-traced, on the distance scale that follows)."""
        scans = self._scans_at(poses, np.arange(self.n_scans))
        config = dataclasses.replace(self.config, usable_range=self._usable,
                                     choose_model=self.config.choose_model and self.n_scans >= CHOOSE_MIN_SCANS)
        before = self.config.model.overshoot() if self._calibrated_scans else None
        self.calibration = calibrate_model(scans, config, grid_for(scans, config))
        self.calibration.start_map = None  # a map on the calibration's own grid: the updates start from their state
        # as `slam-ogm map` maps after its fit: the fitted model, and the fit's record (its probability scales)
        self.config = self.config.with_fitted_model(self.calibration.model, self.calibration.summary())
        self._calibrated_scans = self.n_scans
        return before is not None and self.config.model.overshoot() != before

    @property
    def _dist_scale(self) -> float:
        """Metres per unit of the graph's ray_dist: what holds the usable range and the model's overshoot."""
        a, b = self.config.model.overshoot()  # a hit ray reaches this far past its reading
        return dist_scale_for(self._usable + a + b * self._usable)

    def _fitted_grid(self, poses: np.ndarray, moved: np.ndarray) -> tuple[GridSpec, bool]:
        """The current grid, grown (cell-aligned, with slack) if the moved scans do not fit it."""
        cfg = self.config
        old = self._table.graph.grid if self._table is not None else None
        if not moved.any():
            return old, False
        scans = self._scans_at(poses, np.flatnonzero(moved))
        ends = scans.endpoints(self._usable, hits_only=True)
        pts = np.concatenate([scans.poses[:, :2], ends], axis=0)
        lo = pts.min(axis=0) - cfg.margin
        hi = pts.max(axis=0) + cfg.margin
        res = cfg.resolution
        if old is None:
            lo = np.floor(lo / res) * res  # snapped, as GridSpec.from_scans does: grids line up cell for cell
            return GridSpec.from_bounds(lo[0], lo[1], hi[0], hi[1], res, max_cells=cfg.max_cells), False
        x0, y0, = old.origin
        x1, y1 = x0 + old.nx * res, y0 + old.ny * res
        if lo[0] >= x0 and lo[1] >= y0 and hi[0] <= x1 and hi[1] <= y1:
            return old, False
        slack_x = max(self.grow, 0.25 * (x1 - x0))
        slack_y = max(self.grow, 0.25 * (y1 - y0))
        left = int(np.ceil((x0 - lo[0] + slack_x) / res)) if lo[0] < x0 else 0
        down = int(np.ceil((y0 - lo[1] + slack_y) / res)) if lo[1] < y0 else 0
        right = int(np.ceil((hi[0] - x1 + slack_x) / res)) if hi[0] > x1 else 0
        up = int(np.ceil((hi[1] - y1 + slack_y) / res)) if hi[1] > y1 else 0
        nx, ny = old.nx + left + right, old.ny + down + up
        check_cell_budget(nx, ny, res, cfg.max_cells)
        return GridSpec(origin=(x0 - left * res, y0 - down * res), resolution=res, shape=(ny, nx)), True

    def _retrace(self, poses: np.ndarray, slots: np.ndarray, grid: GridSpec) -> tuple[RayTable, int]:
        """Trace `slots` at `poses` on `grid` and splice them into the graph; returns (table, new rays)."""
        scans = self._scans_at(poses, slots)
        reach = self._usable
        # a re-trace within the reserve works in the workspace; one of more scans (e.g. the first update)
        # in new memory, given back after
        ws = self._workspace if slots.shape[0] <= self._reserve_share() * self.n_scans else None
        fresh_graph = trace_rays(scans, grid, usable_range=reach, dist_scale=self._dist_scale,
                                 min_chord=self.config.min_chord, overshoot=self.config.model.overshoot(),
                                 workspace=ws)  # spliced in below, then done with
        t_idx, beam = np.nonzero(scans.valid)
        if fresh_graph.n_rays != t_idx.shape[0]:  # the grid holds every pose, so no ray can fall outside it
            raise AssertionError("a ray of a scan inside the grid was dropped")
        fresh = RayTable(fresh_graph, slots[t_idx].astype(np.int32), beam.astype(np.int32))
        if self._table is not None and has_tables(self._table.graph, self.config.model):
            graph_args(fresh_graph, self.config.model, tables=True, workspace=ws)  # its rays', for the splice
        # what the splice needs to know about these scans from now on
        self._traced_pose[slots] = poses[slots]
        over_a, over_b = fresh_graph.overshoot  # a hit ray is traced that far past its reading
        self._reach[slots] = _per_scan_max(fresh_graph.ray_range, fresh_graph.scan_ptr) * (1.0 + over_b) + over_a
        ends = scans.endpoints(reach, overshoot=fresh_graph.overshoot)  # where each traced ray ends
        iy, ix = grid.world_to_cell(ends)
        outside = ~grid.contains(iy, ix)
        self._clipped[slots] = np.bincount(t_idx, weights=outside, minlength=slots.shape[0]) > 0
        rank = np.empty(self.n_scans, dtype=np.int64)
        rank[np.argsort(np.asarray(self._keys, dtype=np.uint64), kind="stable")] = np.arange(self.n_scans)
        n_beams = self._angles.shape[0]
        old = self._table
        if old is None:
            kept = RayTable(_empty_graph(grid, self._dist_scale), np.zeros(0, np.int32), np.zeros(0, np.int32))
            kept.graph._workspace = self._workspace  # the splices pass it on
            kept_edges = {}
        else:
            kept, kept_edges = self._on_grid(old, grid)
        is_retraced = np.zeros(self.n_scans, dtype=bool)
        is_retraced[slots] = True
        keep_ray = ~is_retraced[kept.slot]
        if kept_edges and self.transfer:
            # a fresh ray's namesake is among the rays it replaces (not a sort of every ray)
            replaced = np.flatnonzero(~keep_ray)
            found = match_rays(kept.identity(n_beams)[replaced], fresh.identity(n_beams))
            match = np.full(fresh.graph.n_rays, -1, dtype=np.int64)
            match[found >= 0] = replaced[found[found >= 0]]
            fresh_edges = {k: transfer_edge_values(kept, v, fresh, match,
                                                   empty(ws, f"transfer:{k}", fresh.graph.n_edges, np.float32))
                           for k, v in kept_edges.items()}
        else:
            fresh_edges = {k: zeros(ws, f"transfer:{k}", fresh.graph.n_edges, np.float32) for k in kept_edges}
        summed = {} if self._state_class is None else self._state_class.cell_sums()
        for cell_key, edge_key in summed.items():
            if cell_key in self._cell_state and edge_key in kept_edges:
                sums = self._cell_state[cell_key]
                add_ray_sums(kept.graph.ray_ptr, kept.graph.ray_cells, kept_edges[edge_key], ~keep_ray, -1.0, sums)
                if self.transfer:  # else the fresh values are 0
                    add_ray_sums(fresh.graph.ray_ptr, fresh.graph.ray_cells, fresh_edges[edge_key],
                                 np.ones(fresh.graph.n_rays, dtype=np.bool_), 1.0, sums)
        if self._observations is None:  # the first update (on a grown grid they were moved by _on_grid)
            self._observations = np.zeros(grid.n_cells, dtype=np.int32)
        kept.graph.observation_counts(~keep_ray, -1, self._observations)
        fresh.graph.observation_counts(None, 1, self._observations)
        kept_rays = dict(self._ray_state)
        fresh_rays = {k: np.full(fresh.graph.n_rays, self._state_class.fresh_value(k), dtype=v.dtype)
                      for k, v in self._ray_state.items()}
        if self._shadows is not None:  # the rays taken out, out of the tally (with the labels they were counted at)
            self._shadows.count(kept.graph, np.flatnonzero(~keep_ray), self._counted_labels, self._shadow_first, -1)
            kept_rays["shadow_first"] = self._shadow_first
            fresh_rays["shadow_first"] = np.zeros(fresh.graph.n_rays, dtype=np.int32)  # counted after the solve
        table, edges, rays = splice(kept, keep_ray, fresh, rank, n_beams, kept_edges, fresh_edges,  # consumes kept
                                    kept_rays, fresh_rays)
        self._shadow_first = rays.pop("shadow_first", np.zeros(table.graph.n_rays, dtype=np.int32))
        table.graph._observed = self._observations > 0  # what a pass over every edge would find
        if tables_pay(table.graph, self.config.model) and not has_tables(table.graph, self.config.model):
            graph_args(table.graph, self.config.model)  # filled once: the splices carry them from now on
        self._table = table
        self._edge_state = edges
        self._ray_state = rays
        return table, fresh_graph.n_rays

    def _reserve_share(self) -> float:
        """Share of the scans an update can re-trace in the workspace: `reserve`, or all of them on a graph of
        at most RESERVE_WHOLE_EDGES edges, where room for every ray costs little."""
        small = self._table is not None and self._table.graph.n_edges <= RESERVE_WHOLE_EDGES
        return 1.0 if self.reserve > 0.0 and small else self.reserve

    def _reserve(self) -> None:
        """Room in the workspace for an update that re-traces `_reserve_share()` of the graph (see the class doc)."""
        share = self._reserve_share()
        if share <= 0.0:
            return
        g = self._table.graph
        n_rays = int(share * g.n_rays)
        n_edges = int(share * g.n_edges)
        reserve_tracing(self._workspace, n_rays, int(PLANNED_OVER_KEPT * n_edges))
        if has_tables(g, self.config.model):
            reserve_tables(self._workspace, n_rays, n_edges)
        for k in self._edge_state:
            self._workspace.reserve(f"transfer:{k}", n_edges, np.float32)
        if self._method.forward_model:  # BP's active rays and the shadows find rays through cells by transposes
            reserve_transpose(self._workspace, g.n_edges, g.n_cells)

    def _on_grid(self, table: RayTable, grid: GridSpec) -> tuple[RayTable, dict]:
        """`table` and the solver state moved onto `grid` (the same grid, or a grown one)."""
        old = table.graph
        if old.grid == grid:
            return table, dict(self._edge_state)
        # the cells shifted where they lie (the table is consumed by the splice that follows), so that its
        # buffers stay in use
        g = dataclasses.replace(old, grid=grid, ray_cells=shift_cells(old.ray_cells, old.grid, grid, out=old.ray_cells),
                                _transpose=None, _observed=None, _edge_crc=None, _ray_hash=None,
                                _transpose_carried=None, _transpose_rest=None)
        g.__dict__["_energy_tables"] = old.__dict__.get("_energy_tables", {})  # a ray's energies stay its own
        self._cell_state = {k: shift_cell_values(v, old.grid, grid) for k, v in self._cell_state.items()}
        self._observations = shift_cell_values(self._observations, old.grid, grid)
        if self._shadows is not None:
            for name in ShadowTally.CELL_COUNTS:
                setattr(self._shadows, name, shift_cell_values(getattr(self._shadows, name), old.grid, grid))
            self._counted_labels = shift_cell_values(self._counted_labels, old.grid, grid)
        return RayTable(g, table.slot, table.beam, buffers=table.buffers), dict(self._edge_state)

    def _fill_shadows(self, graph, labels: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """`solvers.shadows.fill_shadows(graph, labels)`, from the tally of the last update: the rays taken out were
        taken out by the splice, the fresh ones and those through a cell whose label changed counted anew."""
        if self._shadows is None:
            self._shadows = ShadowTally(graph.n_cells)
            recount = np.ones(graph.n_rays, dtype=np.uint8)
        else:
            recount = np.zeros(graph.n_rays, dtype=np.uint8)
            recount[fresh] = 1  # recounted whatever their cells: the transpose need not find them (a closure's half)
            graph.rays_through(np.flatnonzero(labels != self._counted_labels), recount)
            recount[fresh] = 0  # not counted yet
            self._shadows.count(graph, np.flatnonzero(recount), self._counted_labels, self._shadow_first, -1)
            recount[fresh] = 1
        self._shadows.count(graph, np.flatnonzero(recount), labels, self._shadow_first, 1)
        self._counted_labels = np.array(labels, dtype=np.uint8)
        return self._shadows.filled(labels)

    # ------------------------------------------------------------------------------------------
    # Solver state
    # ------------------------------------------------------------------------------------------

    @property
    def _method(self):
        """The registry's `Method` of config.method: what it is (forward model, warm start, local updates)."""
        return get_method(self.config.method)

    def _keep_state(self, result: Result) -> None:
        """Split `result.state` into per-edge arrays (carried by ray), per-ray and per-cell arrays (by cell), as
        its class declares them (`solvers.base.carried`)."""
        state = result.state
        self._state_class = None if state is None else type(state)
        if state is None:
            self._edge_state, self._cell_state, self._ray_state = {}, {}, {}
            return
        self._edge_state = {k: np.asarray(v).astype(np.float32, copy=False) for k, v in state.arrays("edge").items()}
        self._ray_state = {k: np.asarray(v) for k, v in state.arrays("ray").items()}
        self._cell_state = {k: np.asarray(v) for k, v in state.arrays("cell").items()}

    def _init_state(self, graph) -> SolverState | None:
        if self._state_class is None or not (self._edge_state or self._cell_state):
            return None
        # handed over: the solver works in the splice's buffers, whose next splice moves only what changed
        return self._state_class(**self._edge_state, **self._cell_state, **self._ray_state,
                                 signature=edge_signature(graph), in_place=True)

    # ------------------------------------------------------------------------------------------
    # Results
    # ------------------------------------------------------------------------------------------

    @property
    def graph(self):
        """The current ray graph (scans in key order, beams in order), None before the first update. Its
        arrays are the mapper's working buffers: the next update rewrites them (copy what must outlive it)."""
        return None if self._table is None else self._table.graph

    @property
    def ray_identity(self) -> tuple[np.ndarray, np.ndarray]:
        """(F,) scan key and (F,) beam index of every ray of `graph`."""
        keys = np.asarray(self._keys, dtype=np.uint64)
        return keys[self._table.slot], self._table.beam.copy()

    def traced_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(keys in key order, (T, 3) sensor poses the current rays were traced at)."""
        keys = np.asarray(self._keys, dtype=np.uint64)
        order = np.argsort(keys, kind="stable")
        return keys[order], self._traced_pose[order]

    def traced_scans(self) -> LaserScans:
        """The registered scans at the poses their rays were traced at, in the graph's (key) order:
        `trace_rays` of these on the mapper's grid is the graph traced from scratch."""
        order = np.argsort(np.asarray(self._keys, dtype=np.uint64), kind="stable")
        return self._scans_at(self._traced_pose, order)

    def map(self) -> OnlineMap:
        """The current labels, marginals (where the method has them), observed cells and grid. The arrays of
        `result.state` are the mapper's own (the next update's solve works in them)."""
        if self._result is None:
            raise UserError("the mapper has no map yet: call update(values) first")
        g, r = self._table.graph, self._result
        return OnlineMap(grid=g.grid, labels=r.labels, marginals=r.marginals, observed=g.observed, energy=r.energy,
                         bound=r.bound, result=r)

    def save_map(self, prefix) -> dict:
        """Write the current map as PREFIX.pgm/.yaml/.png/.npz (maps.files.save_map, all four or none; the NPZ
        holds the traced poses and their keys); returns their paths."""
        m = self.map()
        keys, poses = self.traced_poses()
        return save_map(prefix, m.grid, m.labels, m.observed, probabilities=m.marginals, result=m.result,
                        extra={"poses": poses, "keys": keys})

    def save(self, prefix) -> dict:
        """Save the map and everything needed to go on: PREFIX.pgm/.yaml/.png/.npz (`save_map`) and the session
        folder PREFIX.session/ (`session.py`): the scans and their keys, relative and traced poses, the grid, the
        config with its fitted model, the solver's warm state, the shadows' tally, the update history, so that
        `load(PREFIX)` goes on as if the mapper had never stopped. Each is written atomically (whole or not at
        all, an older one staying until the new one replaces it), the map first; the session records the map's
        generation, so a session beside a map of another save is refused. Before the first update there is no
        map: the session alone is written. Returns the map's {"pgm", "yaml", "png", "npz"} paths ({} without)."""
        parts = {"scans": self._scan_arrays()}
        meta = self._settings()
        paths = {}
        if self._result is not None:
            parts["state"] = self._state_arrays()
            paths = self.save_map(prefix)
            meta["map_generation"] = map_generation(paths["npz"])
        write_session(session_path(prefix), SESSION_KIND, meta, parts)
        return paths

    @classmethod
    def load(cls, prefix) -> OnlineMapper:
        """The mapper `save(PREFIX)` saved (PREFIX, or its PREFIX.session folder), ready for more scans and
        updates: its next update is the one it would have made had it not stopped (the same labels and
        energies). The ray graph is traced again from the saved scans at the poses they were traced at, and
        checked against the saved graph's signature. A session cut at any file (its own or the map's NPZ beside
        it), of another kind or of a newer format is a one-line UserError naming the file."""
        directory = session_path(prefix)
        session = read_session(directory, SESSION_KIND)
        if "map_generation" in session.meta:
            npz = map_of_session(directory).with_suffix(".npz")
            if map_generation(npz) != session.meta["map_generation"]:
                raise UserError(f"{npz}: from another save than the session {directory} beside it (an interrupted "
                                "save?)")
        return cls._from_session(session)

    # the session's contents ------------------------------------------------------------------

    def _settings(self) -> dict:
        meta = {"config": config_meta(self.config), "update_iters": self.update_iters,
                "update_seconds": self.update_seconds, "tolerance": self.tolerance,
                "sensor_pose": self.sensor_pose.tolist(), "grow": self.grow, "transfer": self.transfer,
                "calibrate": self.calibrate, "local": self.local, "settle": self.settle, "reserve": self.reserve,
                "calibrated_scans": self._calibrated_scans, "usable_range": self._usable,
                "ranged_scans": self._ranged_scans,
                "max_range": self._max_range, "min_range": self._min_range, "n_scans": self.n_scans,
                "history": [dataclasses.asdict(h) for h in self.history]}
        if self._result is not None:
            r, g = self._result, self._table.graph
            sig = edge_signature(g)
            meta.update(result={"method": r.method, "energy": repr(float(r.energy)), "bound": repr(float(r.bound)),
                                "info": r.info},
                        graph={"origin": list(g.grid.origin), "resolution": g.grid.resolution,
                               "shape": list(g.grid.shape), "dist_scale": repr(float(g.dist_scale)),
                               "n_rays": sig.n_rays, "n_edges": sig.n_edges, "edge_crc": sig.edge_crc},
                        state_class=None if self._state_class is None else self._state_class.__name__,
                        state_fields={kind: sorted(arrays) for kind, arrays in
                                      (("edge", self._edge_state), ("cell", self._cell_state),
                                       ("ray", self._ray_state))},
                        shadows=None if self._shadows is None else self._shadows.reach_cells)
        return meta

    def _scan_arrays(self) -> dict[str, np.ndarray]:
        n = self.n_scans
        arrays = {"keys": np.asarray(self._keys, dtype=np.uint64), "relative": self._relative,
                  "traced": self._traced_pose, "reach": self._reach, "clipped": self._clipped,
                  "ranges": self._ranges[:n]}
        if self._angles is not None:
            arrays["angles"] = self._angles
        return arrays

    def _state_arrays(self) -> dict[str, np.ndarray]:
        r = self._result
        arrays = {"labels": r.labels, "trace": np.asarray(r.trace), "observations": self._observations}
        if r.marginals is not None:
            arrays["marginals"] = r.marginals
        for kind, state in (("edge", self._edge_state), ("cell", self._cell_state), ("ray", self._ray_state)):
            arrays.update({f"{kind}_{name}": v for name, v in state.items()})
        if self._shadows is not None:
            arrays.update({f"shadows_{name}": getattr(self._shadows, name) for name in ShadowTally.CELL_COUNTS})
            arrays.update(counted_labels=self._counted_labels, shadow_first=self._shadow_first)
        return arrays

    @classmethod
    def _from_session(cls, session) -> OnlineMapper:
        meta, where = session.meta, session.path / MANIFEST
        config = config_from_meta(meta.get("config"), where)
        try:
            mapper = cls(config, update_iters=meta["update_iters"], update_seconds=meta["update_seconds"],
                         tolerance=meta["tolerance"], sensor_pose=meta["sensor_pose"], grow=meta["grow"],
                         transfer=meta["transfer"], calibrate=False, local=meta["local"], settle=meta["settle"],
                         reserve=meta["reserve"])
            mapper.calibrate = bool(meta["calibrate"])  # (the fit may have chosen another kind than the beam model)
            mapper._calibrated_scans = int(meta["calibrated_scans"])
            # (a session saved before the range was decided again: at the next update)
            mapper._ranged_scans = int(meta.get("ranged_scans", 0))
            mapper.history = [UpdateReport(**{k: math.nan if v is None else v for k, v in h.items()})
                              for h in meta["history"]]
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{where}: the saved mapper's settings are damaged ({type(e).__name__}: {e})") from None
        scans = session.part("scans")
        mapper._restore_scans(scans, session.path / "scans.npz", meta)
        if "state" in session.parts:
            mapper._restore_state(session.part("state"), session.path / "state.npz", meta, where)
        return mapper

    def _restore_scans(self, a: dict, where: Path, meta: dict) -> None:
        n = int(meta["n_scans"])
        names = ("keys", "relative", "traced", "reach", "clipped", "ranges")
        if any(k not in a for k in names) or any(a[k].shape[:1] != (n,) for k in names):
            raise UserError(f"{where}: its arrays do not hold the {n} scans the session's manifest says")
        if n == 0:
            return
        self._keys = [int(k) for k in a["keys"]]
        for key in self._keys:
            self._variable_of.append(self._variables.setdefault(key, len(self._variables)))
        self._ranges = a["ranges"].astype(np.float32)
        self._relative_buf, self._traced_buf = a["relative"].astype(np.float64), a["traced"].astype(np.float64)
        self._reach_buf, self._clipped_buf = a["reach"].astype(np.float64), a["clipped"].astype(bool)
        self._angles = a["angles"].astype(np.float64)
        self._max_range, self._min_range = float(meta["max_range"]), float(meta["min_range"])
        self._usable = float(meta["usable_range"]) if meta["usable_range"] is not None else math.nan

    def _restore_state(self, a: dict, where: Path, meta: dict, manifest: Path) -> None:
        g = meta["graph"]
        grid = GridSpec(origin=tuple(g["origin"]), resolution=float(g["resolution"]), shape=tuple(g["shape"]))
        if float(g["dist_scale"]) != self._dist_scale:
            raise UserError(f"{manifest}: the saved graph's distance scale is not its model's")
        order = np.argsort(np.asarray(self._keys, dtype=np.uint64), kind="stable")
        order = order[np.isfinite(self._traced_pose[order, 0])]  # (scans added since the last update are untraced)
        graph = trace_rays(self._scans_at(self._traced_pose, order), grid, usable_range=self._usable,
                           dist_scale=self._dist_scale, min_chord=self.config.min_chord,
                           overshoot=self.config.model.overshoot())
        sig = edge_signature(graph)
        if (sig.n_rays, sig.n_edges, sig.edge_crc) != (g["n_rays"], g["n_edges"], g["edge_crc"]):
            raise UserError(f"{manifest}: the scans of scans.npz trace another graph than the one saved "
                            f"({sig.n_rays} rays, {sig.n_edges} edges against {g['n_rays']}, {g['n_edges']})")
        t_idx, beam = np.nonzero(self._scans_at(self._traced_pose, order).valid)
        table = RayTable(graph, order[t_idx].astype(np.int32), beam.astype(np.int32))
        graph._workspace = self._workspace

        def take(name, size, dtype=None):
            if name not in a or a[name].shape[:1] != (size,):
                raise UserError(f"{where}: lacks {name} for the saved graph's {size} "
                                f"{'cells' if size == grid.n_cells else 'rays' if size == graph.n_rays else 'edges'}")
            return a[name] if dtype is None else a[name].astype(dtype)

        self._observations = take("observations", grid.n_cells, np.int32)
        graph._observed = self._observations > 0
        name = meta["state_class"]
        self._state_class = None if name is None else _state_class(name, manifest)
        sizes = {"edge": graph.n_edges, "cell": grid.n_cells, "ray": graph.n_rays}
        states = {kind: {f: take(f"{kind}_{f}", sizes[kind]) for f in meta["state_fields"][kind]} for kind in sizes}
        self._edge_state = {k: v.astype(np.float32) for k, v in states["edge"].items()}
        self._cell_state, self._ray_state = states["cell"], states["ray"]
        if meta["shadows"] is not None:
            self._shadows = ShadowTally(grid.n_cells, reach_cells=float(meta["shadows"]))
            for count in ShadowTally.CELL_COUNTS:
                setattr(self._shadows, count, take(f"shadows_{count}", grid.n_cells, np.int32))
            self._counted_labels = take("counted_labels", grid.n_cells, np.uint8)
            self._shadow_first = take("shadow_first", graph.n_rays, np.int32)
        r = meta["result"]
        marginals = take("marginals", grid.n_cells) if "marginals" in a else None
        self._result = Result(method=r["method"], labels=take("labels", grid.n_cells, np.uint8),
                              energy=float(r["energy"]), bound=float(r["bound"]), marginals=marginals,
                              trace=a.get("trace", np.zeros((0, 5))), info=dict(r["info"] or {}))
        self._table = table
        if tables_pay(graph, self.config.model) and not has_tables(graph, self.config.model):
            graph_args(graph, self.config.model)
        self._reserve()


class _CPUBudget:
    """A solve's callback that stops it once `seconds` of process CPU time have gone since it was made (the
    solvers' own budget is wall-clock time); `spent` tells whether it did."""

    def __init__(self, seconds: float) -> None:
        self.end = time.process_time() + seconds
        self.spent = False

    def __call__(self, iteration, energy, bound) -> bool:
        self.spent = self.spent or time.process_time() >= self.end
        return not self.spent


def _state_class(name: str, where) -> type[SolverState]:
    """The SolverState subclass a session names."""
    found, todo = {}, [SolverState]
    while todo:
        c = todo.pop()
        found[c.__name__] = c
        todo.extend(c.__subclasses__())
    if name not in found:
        raise UserError(f"{where}: names a solver state {name!r} this slam_ogm does not have")
    return found[name]


def _with_room(a: np.ndarray, fill) -> np.ndarray:
    """`a` in an array with twice its rows (at least 16), the new rows set to `fill`."""
    out = np.full((max(16, 2 * a.shape[0]),) + a.shape[1:], fill, dtype=a.dtype)
    out[:a.shape[0]] = a
    return out


def _per_scan_max(values: np.ndarray, scan_ptr: np.ndarray) -> np.ndarray:
    """Largest value of each scan's rays (0 for a scan without rays)."""
    out = np.zeros(scan_ptr.shape[0] - 1)
    has = np.diff(scan_ptr) > 0
    if has.any():
        out[has] = np.maximum.reduceat(values, scan_ptr[:-1][has])
    return out


def _empty_graph(grid: GridSpec, dist_scale: float):
    return RayGraph(grid=grid, ray_ptr=np.zeros(1, np.int64), ray_cells=np.zeros(0, np.int32),
                    ray_dist=np.zeros(0, np.uint16), dist_scale=dist_scale, hit=np.zeros(0, bool),
                    ray_range=np.zeros(0, np.float32), scan_ptr=np.zeros(1, np.int64))
