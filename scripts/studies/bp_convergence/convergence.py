"""BP-max on the default model, sweep by sweep: when do the labels stop changing, and what do the sweeps after buy?

    python scripts/studies/bp_convergence/convergence.py LOG [--sweeps 40] [--hold-out 10]

LOG: a CARMEN log (a Radish name such as intel is looked up in the data root). Every 10th scan is held out;
the model is chosen and calibrated on the rest as `slam-ogm map` does, then BP-max runs `--sweeps` sweeps with
its convergence rule off. Per traced sweep: the energy of the labels it read, the best so far, how many
observed cells flipped since the previous sweep, how many differ from the last sweep's labels and from those
two sweeps before it (flooding BP-max settles into a period-two swing of a few cells), and at some sweeps the
held-out beams within one cell. The default stop rule's sweep is printed last.
"""

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

import slam_ogm.solvers.bp as bp
from slam_ogm.eval.scan_prediction import held_out_prediction, split_hold_out
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.locate import find_data
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.solve import run_solver

SCORED = (2, 4, 6, 8, 10, 12, 14, 16, 20, 25, 30, 40)
snapshots: list[tuple[int, float, np.ndarray]] = []
_trace = bp._Run._trace


def _keep_labels(run, iteration, energy, source):  # every traced sweep's labels, [beliefs < 0]
    snapshots.append((iteration, energy, source < 0))
    return _trace(run, iteration, energy, source)


bp._Run._trace = _keep_labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("log")
    parser.add_argument("--sweeps", type=int, default=40)
    parser.add_argument("--hold-out", type=int, default=10)
    a = parser.parse_args()
    path = Path(a.log) if Path(a.log).exists() else find_data("radish", f"{a.log}-corrected.log.gz")
    train, held = split_hold_out(read_carmen(path).scans, a.hold_out)
    config = MappingConfig()
    grid = grid_for(train, config)
    cal = calibrate_model(train, config, grid)
    config = config.with_fitted_model(cal.model, cal.summary())
    graph = build_graph(train, config, grid)
    observed = graph.observed.astype(bool)
    print(f"{path.name}: chose {cal.choice['winner']}, {graph.n_rays} rays, {graph.n_edges} edges, "
          f"{observed.sum()} observed cells", flush=True)
    snapshots.clear()
    run_solver(graph, replace(config, max_iters=a.sweeps, converge_tol=0.0))
    last = snapshots[-1][2]
    best = np.inf
    for k, (iteration, energy, labels) in enumerate(snapshots):
        best = min(best, energy)
        flips = int((labels != snapshots[k - 1][2])[observed].sum()) if k else -1
        two_back = int((labels != snapshots[k - 2][2])[observed].sum()) if k > 1 else -1
        line = (f"{iteration:3d} energy {energy:.7g} best {best:.7g} flips {flips} vs two before {two_back} "
                f"differ from last {int((labels != last)[observed].sum())}")
        if iteration in SCORED:
            line += f" within1 {held_out_prediction(held, grid, labels.astype(np.uint8), observed)['within1']:.4f}"
        print(line, flush=True)
    snapshots.clear()
    result = run_solver(graph, config)
    print(f"default stop rule: {result.info['iterations']} sweeps ({result.info['stopped_by']}), energy "
          f"{result.energy:.7g}, within1 {held_out_prediction(held, grid, result.labels, observed)['within1']:.4f}")


if __name__ == "__main__":
    main()
