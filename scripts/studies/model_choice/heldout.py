"""Held-out prediction of the default (model chosen per log) and the ISM on the Radish logs.

    python scripts/studies/model_choice/heldout.py intel,aces,csail,freiburg-101 ism,bp-max[,dd,bp-sum,srmp]

Every 10th scan held out, as `slam-ogm map LOG --poses log --hold-out 10` and `slam-ogm evaluate` score it.
Prints each method's share of held-out beams within one and two cells, the candidates' scores and the winner.
"""

import sys
import time

from slam_ogm.eval.scan_prediction import held_out_prediction, split_hold_out
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.locate import find_data
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.solve import run_solver


def main(logs: list[str], methods: list[str]) -> None:
    for name in logs:
        scans = read_carmen(find_data("radish", f"{name}-corrected.log.gz")).scans
        train, held = split_hold_out(scans, 10)
        for method in methods:
            config = MappingConfig(method=method)
            grid = grid_for(train, config)
            t0 = time.process_time()
            info = ""
            start_map = None
            if config.calibrates():
                cal = calibrate_model(train, config, grid)
                start_map = cal.start_map  # as `slam-ogm map` starts the solve
                config = config.with_fitted_model(cal.model, cal.summary())
                info = " ".join(f"{r['name']}={r['within1']:.3f}" for r in cal.choice["candidates"])
                info += f" -> {cal.choice['winner']}, sigma0 {cal.model.sigma0:.4f} sigma1 {cal.model.sigma1:.4f}"
            graph = build_graph(train, config, grid)
            result = run_solver(graph, config, start_map=start_map)
            score = held_out_prediction(held, grid, result.labels, graph.observed)
            print(f"{name} {method}: within1 {score['within1']:.4f} within2 {score['within2']:.4f} "
                  f"({time.process_time() - t0:.1f} CPU s) {info}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1].split(","), sys.argv[2].split(",") if len(sys.argv) > 2 else ["ism", "bp-max"])
