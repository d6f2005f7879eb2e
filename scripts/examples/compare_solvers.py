#!/usr/bin/env python3
"""Every solver on one ray factor graph, then one tiny graph checked against gtsam's exact answer.

Part 1 traces a short simulated run into one graph and hands it to every method of the registry
(`slam_ogm.solvers.METHODS`: ism, mh, mh-heat, bp-sum, bp-max, dd, srmp) under the same stop rule.
All of them minimise the same energy (the forward sensor model's negative log-likelihood), so
their final energies compare directly; dd and srmp also prove a lower bound on the minimum, and
the relative gap (energy - bound) / |energy| says how far from optimal their labels can be.

Part 2 builds a graph of six rays over nine cells by hand, small enough for exact inference:
`gtsam_discrete` writes it as a gtsam.DiscreteFactorGraph (one table factor per ray) and gtsam's
variable elimination gives the exact minimum energy, which every method's energy must be at or
above and every bound at or below.

    python scripts/examples/compare_solvers.py [--sim-seconds 10] [--seconds 2]
"""

import argparse
import dataclasses

import numpy as np

from slam_ogm.eval.map_metrics import map_metrics
from slam_ogm.graph.tinygraph import graph_from_rays
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.solve import run_solver
from slam_ogm.model.sensor import SensorModel
from slam_ogm.model.tables import energy
from slam_ogm.sim.simulator import simulate
from slam_ogm.sim.worlds import load_world
from slam_ogm.solvers import METHODS, Stop, solve
from slam_ogm.solvers.gtsam_discrete import discrete_map, ray_graph_to_gtsam

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--sim-seconds", type=float, default=10.0, help="length of the simulated run (default 10)")
parser.add_argument("--seconds", type=float, default=2.0, help="wall-clock budget of each solver (default 2)")
args = parser.parse_args()

# Part 1: one graph, every method.
world = load_world("cave")
scans = simulate(world, seconds=args.sim_seconds, seed=0, progress=False)
config = MappingConfig(method="bp-max", model=SensorModel(kind="beam"), resolution=0.1)
grid = grid_for(scans, config)
config.model = calibrate_model(scans, config, grid).model  # the beam model fitted to these scans
graph = build_graph(scans, config, grid)
truth = world.rasterise(grid)
print(f"graph: {graph.n_rays} rays, {graph.n_edges} ray-cell edges, {grid.nx} x {grid.ny} cells")
print(f"{'method':8s} {'energy':>12s} {'bound':>12s} {'gap':>8s} {'CPU s':>6s} {'iters':>5s} {'F1':>6s}")
for name in METHODS:
    # run_solver: the options the model calls for (under the beam model DD takes a Polyak step from
    # BP-max's labels) and numba's kernels compiled before the clock starts
    r = run_solver(graph, dataclasses.replace(config, method=name, max_seconds=args.seconds))
    f1 = map_metrics(r.labels, truth, graph.observed)["f1"]
    iters = int(r.trace[-1, 2]) if len(r.trace) else 0
    print(f"{name:8s} {r.energy:12.1f} {r.bound:12.1f} {r.gap:8.4f} {r.cpu_seconds:6.2f} {iters:5d} {f1:6.3f}")

# Part 2: a tiny loopy graph, exact by gtsam. PCSM with energies 1 / 3 / 5 instead of the paper's
# 1 / 900 / 1000, so that gtsam's tables exp(-energy) stay far from underflow.
model = SensorModel("pcsm", e_hit_last=1.0, e_hit_free=3.0, e_other=5.0, e_miss_free=1.0)
tiny = graph_from_rays([[0, 1, 2, 3], [4, 1, 5, 6], [7, 2, 5, 8], [0, 4, 7], [3, 6, 8], [8, 5, 1]], 9,
                       hit=[True, True, True, False, True, True])
exact = energy(tiny, model, discrete_map(tiny, ray_graph_to_gtsam(tiny, model)))
print(f"tiny graph: {tiny.n_rays} rays over {tiny.n_cells} cells; exact minimum energy {exact:.4f} (gtsam)")
ok = True
for name in METHODS:
    options = {"step": "polyak"} if name == "dd" else None  # DD's default constant step suits 1 / 900 / 1000
    r = solve(name, tiny, model, options, Stop(max_iters=400))
    above = r.energy >= exact - 1e-9
    below = np.isnan(r.bound) or r.bound <= exact + 1e-9
    ok &= above and below
    print(f"  {name:8s} energy {r.energy:.4f} ({r.energy - exact:+.4f} above the minimum)"
          + ("" if np.isnan(r.bound) else f", bound {r.bound:.4f}") + ("" if above and below else "  WRONG"))
print("every energy at or above the exact minimum, every bound at or below it" if ok else "CHECK FAILED")
raise SystemExit(0 if ok else 1)
