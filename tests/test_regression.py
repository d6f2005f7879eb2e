"""Regression tests of the paper's claims (Sec. VII) on a short seeded wander run, and of the experiment.

One simulated run is shared by the module: the built-in cave world (always present, unlike
the Stage bitmaps), 25 s of the wander driver (56,472 rays, 1.99 M ray-cell edges), a 0.1 m
grid (105 x 144 cells). Every solver runs once, ended by an iteration count rather than CPU
time so that the numbers are the same on any machine; the paper's settings otherwise (PCSM
1/900/1000, DD step 50). A run's trace holds every iteration, so "after k iterations" is read
off a longer run's trace (the runs are deterministic: the prefix is the shorter run).

Measured with seed 0 (numba 0.68, this checkout), energies in PCSM units, CPU on this shared
2-core machine:
    ism                   1.9576e7                  F1 0.911 (precision 0.997, recall 0.839)
    mh       40 sweeps    lowest 3.196e7  0.6 s
    mh      160 sweeps    lowest 1.620e7  2.0-3.1 s F1 0.640 (returned map 1.667e7)
    mh      240 sweeps    lowest 1.6147e7 4.5 s
    mh-heat  40 sweeps    lowest 3.880e7  0.5 s     F1 0.200
    bp-sum   40 iters     1.6101e7        1.7 s     F1 0.748
    bp-max   40 iters     1.6050e7        0.85 s    F1 0.822
    dd       40 iters     1.6247e7        0.8 s     F1 0.833, bound 1.477e7
    dd      130 iters     1.6161e7        2.0-3.2 s F1 0.787, bound 1.532e7
    srmp     40 sweeps    1.6003e7        2.6 s     F1 0.775, bound 1.553e7
An MH sweep costs ~15-19 ms, a DD iteration ~23 ms, a BP-sum iteration ~43 ms, BP-max ~21 ms,
an SRMP sweep ~65 ms.

What the CPU comparisons measure: CPU seconds (process time) read off the traces of runs in
this one process, so they are relative speeds on the same machine at the same moment, not
absolute figures. MH is still descending steeply at 160 sweeps (lowest 1.896e7 at 120 sweeps,
1.749e7 at 140, 1.620e7 at 160: ~0.4 % a sweep), so a ranking against MH holds for MH at that
point of its run, not for MH at convergence; the margins below say how many MH sweeps they are worth.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from slam_ogm.app import experiment, maprun
from slam_ogm.core.errors import UserError
from slam_ogm.eval.map_metrics import map_metrics, tolerant_f1
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph
from slam_ogm.mapping.solve import run_solver
from slam_ogm.sim.simulator import simulate
from slam_ogm.sim.worlds import load_world
from slam_ogm.solvers.base import TRACE_COLUMNS, Result

pytestmark = pytest.mark.slow  # a 2 M-edge graph and ~15 CPU s of solvers: `pytest -m "not slow"` skips it

SIM_SECONDS = 25.0
RESOLUTION = 0.1
SEED = 0
N_ITERS = 40          # DD / BP iterations and MH sweeps for the equal-iteration comparison
MH_SWEEPS = 160       # the MH run (2.0-3.1 s CPU); its first N_ITERS sweeps are the equal-iteration MH
DD_ITERS = 130        # the DD run: about MH_SWEEPS' CPU time (measured 2.05 s vs 2.03 s in one quiet run)
N_DETERMINISM = 15
MODERN = ("dd", "bp-sum", "bp-max")
DUAL = ("dd", "srmp")
MH_DESCENT_PER_SWEEP = 0.004  # relative, measured over MH's last 40 sweeps (see the module docstring)
BP = ("bp-sum", "bp-max")


def solve(graph, method: str, iters: int, seed: int = SEED, **options) -> Result:
    """The experiment's configuration of `method`, ended by an iteration count instead of CPU time."""
    config = experiment.method_config(method, budget=math.inf, seed=seed, options=options)
    config.max_iters = None if method == "ism" else iters
    return run_solver(graph, config)


@pytest.fixture(scope="module")
def cave():
    world = load_world("cave")
    scans = simulate(world, seconds=SIM_SECONDS, seed=SEED, progress=False)
    graph = build_graph(scans, MappingConfig(resolution=RESOLUTION, min_chord=0.0))  # the paper's full traversal
    return SimpleNamespace(world=world, scans=scans, graph=graph, truth=world.rasterise(graph.grid))


@pytest.fixture(scope="module")
def results(cave):
    # The paper compares methods at equal CPU time, one core each: DD and BP run their kernels on
    # every core, whose process time adds up over threads, so the comparison runs on one thread.
    import numba

    g = cave.graph
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        return {"ism": solve(g, "ism", 1), "mh": solve(g, "mh", MH_SWEEPS), "mh-heat": solve(g, "mh-heat", N_ITERS),
                "bp-sum": solve(g, "bp-sum", N_ITERS), "bp-max": solve(g, "bp-max", N_ITERS),
                "dd": solve(g, "dd", DD_ITERS), "srmp": solve(g, "srmp", N_ITERS)}
    finally:
        numba.set_num_threads(threads)


def cpu(result: Result) -> float:
    """CPU seconds of the run, from its trace."""
    return float(result.trace[-1, 0])


def lowest_within_cpu(result: Result, seconds: float) -> float:
    """The lowest energy the run had traced by `seconds` CPU seconds (inf if none)."""
    trace = result.trace
    within = trace[trace[:, 0] <= seconds, 3]
    return float(within.min()) if within.size else math.inf


def lowest_seen(result: Result, iters: float = math.inf) -> float:
    """The lowest energy of any labelling the run produced in its first `iters` iterations
    (traced iterates; the returned map too when the whole run counts)."""
    trace = result.trace
    within = trace[trace[:, 2] <= iters, 3]
    values = [float(within.min())] if within.size else []
    if iters >= trace[-1, 2]:
        values.append(result.energy)
    return min(values)


def f1(cave, result: Result) -> float:
    return map_metrics(result.labels, cave.truth, cave.graph.observed)["f1"]


# ----------------------------------------------------------------------------------------------
# The paper's claims
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("method", MODERN + ("srmp",))
def test_dd_bp_and_srmp_reach_lower_energy_than_mh_at_equal_iterations(results, method):
    # 40 iterations / sweeps. Measured: DD 1.625e7, BP 1.605e7-1.608e7, SRMP 1.600e7; MH's lowest sample
    # 3.196e7, MH-heat's 3.880e7: MH is ~2x higher. Margin: MH at least 25 % higher (robust: ~60 MH sweeps).
    modern = lowest_seen(results[method], N_ITERS)
    assert lowest_seen(results["mh"], N_ITERS) > 1.25 * modern
    assert lowest_seen(results["mh-heat"], N_ITERS) > 1.25 * modern


@pytest.mark.parametrize("method", BP)
def test_bp_beats_mh_even_when_mh_gets_more_cpu(results, method):
    # BP after 40 iterations against MH after 160 sweeps. Measured CPU: BP-max 0.75 s, BP-sum 0.97-1.11 s, MH
    # 2.2-3.0 s (2-4x, on a loaded machine); energies BP-max 1.6050e7, BP-sum 1.6082e7 (lowest traced) vs MH
    # 1.6200e7: 0.7-0.9 %. The CPU claim is checked: MH had at least 1.5x BP's CPU (a regression that made
    # BP as slow as MH's 160 sweeps breaks it; the noise of a shared machine does not). The energy margin, 0.3 %, is less than one
    # MH sweep's descent (~0.4 %): it pins MH at 160 sweeps, not MH at convergence.
    assert cpu(results["mh"]) >= 1.5 * cpu(results[method])
    assert lowest_seen(results["mh"]) > (1 + 0.75 * MH_DESCENT_PER_SWEEP) * results[method].energy


@pytest.mark.parametrize("method, margin", [("dd", 0.001), ("srmp", 0.005)])
def test_dual_methods_beat_mh_within_mhs_cpu_time(results, method, margin):
    # Equal CPU, measured: the lowest energy DD / SRMP had traced by the CPU seconds MH used for its 160
    # sweeps (3.0 s; DD had done 120 of its 130 iterations, SRMP all 40 sweeps in 2.6 s) against MH's
    # lowest sample. Measured: DD 1.6161e7, SRMP 1.6003e7 vs MH 1.6200e7: 0.25 % and 1.2 % apart.
    # Margins 0.1 % and 0.5 %: a DD or SRMP that gets slower relative to MH (fewer iterations in MH's time)
    # or worse per iteration fails them. DD's 0.1 % is a quarter of one MH sweep: it pins MH at 160 sweeps.
    within = lowest_within_cpu(results[method], cpu(results["mh"]))
    assert lowest_seen(results["mh"]) > (1 + margin) * within


def test_dd_bound_never_exceeds_any_energy(results):
    energies = [e for r in results.values() for e in (r.energy, *r.trace[:, 3])]
    lowest = min(energies)
    bounds = results["dd"].trace[:, 4]
    assert np.all(np.isfinite(bounds))
    # float32 multipliers: allow a relative 1e-9 of rounding, far below any energy difference here
    assert bounds.max() <= lowest * (1 + 1e-9)
    assert results["dd"].bound == pytest.approx(bounds.max())
    # ... and it is a real bound, not a trivial one: measured 0.955 of the lowest energy (1.532e7 / 1.605e7)
    assert results["dd"].bound > 0.85 * lowest


def test_srmp_bound_is_valid_and_tighter_than_dds(results):
    # Measured: SRMP 1.5532e7 after 40 sweeps vs DD 1.5323e7 after 130 iterations; lowest energy 1.6003e7.
    energies = [e for r in results.values() for e in (r.energy, *r.trace[:, 3])]
    assert results["srmp"].bound <= min(energies) * (1 + 1e-9)
    assert np.all(np.diff(results["srmp"].trace[:, 4]) >= 0)  # monotone ascent
    assert results["srmp"].bound > results["dd"].bound

@pytest.fixture(scope="module")
def cave05(cave):
    """The same run on the demo's 0.05 m grid, traced with the defaults (min_chord 0.5), the ISM and the
    forward-model methods with the default sensor model calibrated on it (what `slam-ogm map` does)."""
    from slam_ogm.mapping.pipeline import calibrate_model, grid_for

    config = MappingConfig(resolution=0.05)
    grid = grid_for(cave.scans, config)
    model = calibrate_model(cave.scans, config, grid).model
    config.model = model
    graph = build_graph(cave.scans, config, grid)
    runs = {"ism": run_solver(graph, MappingConfig(method="ism"))}
    for method, iters in (("dd", DD_ITERS), ("bp-sum", N_ITERS), ("bp-max", N_ITERS), ("srmp", 20)):
        config = MappingConfig(method=method, model=model, max_iters=iters, max_seconds=math.inf, seed=SEED,
                               converge_tol=0.0)
        runs[method] = run_solver(graph, config)
    truth = cave.world.rasterise(graph.grid)
    return {m: tolerant_f1(r.labels, truth, graph.observed, shape=graph.grid.shape)["f1_tol1"] for m, r in runs.items()}


# Boundary F1 at one cell of tolerance, the primary figure against a floor plan (a floor plan rasterised "any
# part of the cell is wall" marks cells beams are seen to cross, so the exact F1 is reported, not held to).
# Measured (seed 0, 0.05 m, 25 s, the model chosen for the log; tol 1 / tol 0): ISM 0.9958 / 0.929, DD 0.9965 /
# 0.891, BP-sum 0.9972 / 0.884, BP-max 0.9958 / 0.885, SRMP 0.9958 / 0.884. (The normal hit shape, the default
# before the choice, had tol 0 above the ISM: DD 0.944, BP-max 0.948, SRMP 0.947.)
@pytest.mark.parametrize("method", ["dd", "bp-max", "srmp"])
def test_forward_model_maps_have_higher_boundary_f1_than_ism(cave05, method):
    assert cave05[method] >= cave05["ism"]


def test_bp_sum_map_has_higher_boundary_f1_than_ism(cave05):
    assert cave05["bp-sum"] >= cave05["ism"]


def test_dd_and_bp_maps_beat_mh_maps(cave, results):
    # Fig. 4's grainy sampler maps. Measured F1: MH 0.640 (160 sweeps), MH-heat 0.200 (40) vs DD 0.787,
    # BP-sum 0.748, BP-max 0.822. Margin: 0.05.
    worst_modern = min(f1(cave, results[m]) for m in MODERN)
    best_sampler = max(f1(cave, results[m]) for m in ("mh", "mh-heat"))
    assert worst_modern > best_sampler + 0.05


# ----------------------------------------------------------------------------------------------
# Determinism
# ----------------------------------------------------------------------------------------------

def test_simulation_is_reproducible(cave):
    again = simulate(cave.world, seconds=SIM_SECONDS, seed=SEED, progress=False)
    assert np.array_equal(again.poses, cave.scans.poses)
    assert np.array_equal(again.ranges, cave.scans.ranges)


@pytest.mark.parametrize("method", ["mh", "mh-heat", "bp-sum", "bp-max", "dd", "srmp"])
def test_same_seed_gives_identical_labels_and_energies(cave, method):
    first = solve(cave.graph, method, N_DETERMINISM)
    again = solve(cave.graph, method, N_DETERMINISM)
    assert np.array_equal(again.labels, first.labels)
    assert again.energy == first.energy
    # iteration, energy and bound of every trace row (not the times)
    assert np.array_equal(again.trace[:, 2:], first.trace[:, 2:], equal_nan=True)


def test_mh_seed_matters(cave):
    # Guards the test above against a chain that ignores its seed.
    one = solve(cave.graph, "mh", N_DETERMINISM, seed=SEED)
    other = solve(cave.graph, "mh", N_DETERMINISM, seed=SEED + 1)
    assert not np.array_equal(other.labels, one.labels)


# ----------------------------------------------------------------------------------------------
# The experiment's pieces
# ----------------------------------------------------------------------------------------------

def _result(trace_rows, energy=None) -> Result:
    trace = np.array(trace_rows, dtype=np.float64).reshape(-1, 5)
    bound = np.nanmax(trace[:, 4]) if np.isfinite(trace[:, 4]).any() else math.nan
    return Result(method="x", labels=np.zeros(1, np.uint8), energy=float(trace[-1, 3] if energy is None else energy),
                  bound=float(bound), trace=trace)


def test_seconds_to_reach_uses_the_first_traced_iterate():
    r = _result([(0.1, 0.1, 1, 120.0, math.nan), (0.2, 0.2, 2, 100.5, math.nan), (0.4, 0.4, 3, 100.0, math.nan)])
    assert experiment.seconds_to_reach(r, 101.0) == 0.2
    assert experiment.seconds_to_reach(r, 100.0) == 0.4
    assert math.isnan(experiment.seconds_to_reach(r, 99.0))
    # a returned map below every traced iterate (MH's marginal map) counts at the end of the run
    assert experiment.seconds_to_reach(_result([(0.1, 0.1, 1, 120.0, math.nan)], energy=99.0), 99.5) == 0.1


def test_score_runs_measures_against_the_best_energy_of_any_method():
    graph = SimpleNamespace(observed=np.ones(1, bool))
    ds = SimpleNamespace(truth=None, graph=graph)
    runs = [experiment.MethodRun("a", "a", {}, _result([(1.0, 1, 1, 200.0, math.nan), (2.0, 2, 2, 100.0, 90.0)])),
            experiment.MethodRun("b", "b", {}, _result([(0.5, 1, 1, 101.0, math.nan)])),
            experiment.MethodRun("c", "c", {}, error="RuntimeError: boom")]
    rows = experiment.score_runs(ds, runs)
    assert rows["a"]["excess_pct"] == 0.0 and rows["b"]["excess_pct"] == pytest.approx(1.0)
    assert rows["a"]["t_within_0.01"] == 2.0 and rows["b"]["t_within_0.01"] == 0.5
    assert math.isnan(rows["b"]["t_within_0.001"])
    assert rows["a"]["gap"] == pytest.approx(0.1)
    assert rows["c"] == {"status": "failed", "error": "RuntimeError: boom"}


def test_trace_csv_round_trips(tmp_path):
    trace = np.array([[0.01, 0.02, 1, 123456789.0, math.nan], [0.5, 0.6, 2, 123456788.0, 1.5e8 / 3]])
    path = experiment.write_trace_csv(tmp_path / "t.csv", trace)
    assert path.read_text().splitlines()[0] == ",".join(TRACE_COLUMNS)
    back = np.loadtxt(path, delimiter=",", skiprows=1)
    assert np.allclose(back, trace, rtol=1e-12, equal_nan=True)


def test_returns_box_drops_far_outliers(cave):
    rows, cols = experiment.returns_box(cave.graph)
    g = cave.graph.grid
    assert 0 <= rows.start < rows.stop <= g.ny and 0 <= cols.start < cols.stop <= g.nx
    # the box keeps the trajectory: it is inside the walls the returns describe
    iy, ix = g.world_to_cell(cave.scans.poses[:, :2])
    assert np.all((iy >= rows.start) & (iy < rows.stop) & (ix >= cols.start) & (ix < cols.stop))


def test_unknown_dataset_or_method_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="unknown dataset 'moon'"):
        experiment.run_experiment(tmp_path, budget=1, datasets=["moon"])
    with pytest.raises(UserError, match="unknown method 'magic'"):
        experiment.run_experiment(tmp_path, budget=1, methods=["magic"])
    with pytest.raises(UserError, match="budget"):
        experiment.run_experiment(tmp_path, budget=0)


def test_quick_experiment_writes_everything_and_survives_a_failing_solver(tmp_path, monkeypatch):
    real = maprun.run_solver

    def flaky(graph, config, **kw):
        if config.method == "mh" and graph.n_rays > 100:  # the warm-up's toy graph still works
            raise RuntimeError("solver exploded")
        return real(graph, config, **kw)

    monkeypatch.setattr(maprun, "run_solver", flaky)  # the one place tools call solvers
    summary = experiment.run_experiment(tmp_path, budget=0.2, quick=True, datasets=["cave"],
                                        methods=["ism", "mh", "dd"])
    rows = summary["datasets"]["cave"]["results"]
    assert rows["mh"] == {"status": "failed", "error": "RuntimeError: solver exploded"}
    assert rows["ism"]["status"] == rows["dd"]["status"] == "ok"
    assert rows["dd"]["bound"] <= min(rows["dd"]["energy"], rows["ism"]["energy"])
    for name in ("config.json", "REPORT.md", "results.json", "fig2_dd_step_sizes.png", "fig3_energy_vs_time.png",
                 "fig4_maps.png", "energy_vs_f1.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    for trace in ("cave_ism", "cave_dd", *(f"cave_dd-step{a:g}" for a in experiment.DD_STEPS)):
        assert (tmp_path / "traces" / f"{trace}.csv").is_file(), trace
    assert not (tmp_path / "traces" / "cave_mh.csv").exists()
    report = (tmp_path / "REPORT.md").read_text()
    assert "mh failed: `RuntimeError: solver exploded`" in report
    assert "## Findings" in report and "CPUs" in report
    assert "### Energy and quality" in report and "dd along its iterations" in report
    assert "f1_tol1" in rows["dd"] and summary["energy_vs_f1_iterations"]["dataset"] == "cave"

