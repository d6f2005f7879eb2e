"""BP-max's whole-log solve from zero messages (--start cold) against the sample start (--start sample, the default):
sweeps, edges swept, CPU, energy and held-out prediction, each log mapped as `slam-ogm map` maps it (every 10th scan
held out, the model chosen and calibrated on the rest), both starts on the same graph.

    python scripts/studies/bp_convergence/sample_start.py intel,aces,csail,freiburg-101,LOG.gz [START_RAYS]

A name is a Radish log of ../shared/data (NAME-corrected.log.gz), else a log's path. START_RAYS (default the
solver's, bp.START_RAYS) sets the sample's size: the Radish logs hold fewer rays than twice the default, which
then starts them cold, so a smaller one shows what the start does on real logs.
"""

import sys
import time
from dataclasses import replace
from pathlib import Path

from slam_ogm.eval.scan_prediction import held_out_prediction, split_hold_out
from slam_ogm.io.locate import find_data
from slam_ogm.io.recorded import read_recording
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.solve import run_solver
from slam_ogm.solvers import bp


def log_path(name: str) -> Path:
    return Path(name) if Path(name).exists() else find_data("radish", f"{name}-corrected.log.gz")


def main(names: list[str]) -> None:
    for name in names:
        scans = read_recording(log_path(name)).scans
        train, held = split_hold_out(scans, 10)
        config = MappingConfig()
        grid = grid_for(train, config)
        cal = calibrate_model(train, config, grid)
        config = config.with_fitted_model(cal.model, cal.summary())
        graph = build_graph(train, config, grid)
        for start in ("cold", "sample"):
            run = replace(config, options={**config.options, "start": start})
            t0 = time.process_time()
            result = run_solver(graph, run)
            cpu = time.process_time() - t0
            score = held_out_prediction(held, grid, result.labels, graph.observed)
            swept = result.info["swept_edges"].sum() / graph.n_edges
            begun = result.info["start"]
            what = (begun if isinstance(begun, str) else
                    f"sample of every {begun['every_kth_scan']}th scan ({begun['rays']} rays)")
            print(f"{Path(name).name} {cal.choice['winner']} {graph.n_rays} rays, {start:6s}: {what}; "
                  f"{result.info['iterations']} sweeps, {swept:.2f} sweeps' worth of edges, {cpu:.1f} CPU s, "
                  f"energy {result.energy:.7g}, held-out within1 {score['within1']:.4f} within2 {score['within2']:.4f}",
                  flush=True)


if __name__ == "__main__":
    if len(sys.argv) > 2:
        bp.START_RAYS = int(sys.argv[2])
    main(sys.argv[1].split(","))
