"""Held-out AUC (Hilbert-maps protocol, blocks of 40 scans) of each method's probabilities on the model
chosen per log, beside the ISM's.

    python scripts/studies/model_choice/auc.py intel,aces bp-max,dd,srmp,bp-sum

As `slam-ogm map LOG --poses log --hold-out-blocks 40 --values probability [--method M]` and
`slam-ogm evaluate MAP.yaml --log LOG --auc` score them; prints where each map's probabilities came from.
"""

import sys

from slam_ogm.eval.auc import held_out_auc
from slam_ogm.eval.scan_prediction import held_out_prediction, split_hold_out
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.locate import find_data
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import build_graph, calibrate_model, grid_for
from slam_ogm.mapping.solve import run_solver


def main(logs: list[str], methods: list[str]) -> None:
    for name in logs:
        scans = read_carmen(find_data("radish", f"{name}-corrected.log.gz")).scans
        train, held = split_hold_out(scans, blocks=40)
        ism = MappingConfig(method="ism")
        grid = grid_for(train, ism)
        graph = build_graph(train, ism, grid)
        result = run_solver(graph, ism)
        print(f"{name} ism: auc {held_out_auc(held, grid, result.marginals, graph.observed)['auc']:.4f}", flush=True)
        for method in methods:
            config = MappingConfig(method=method)
            cal = calibrate_model(train, config, grid)
            config = config.with_fitted_model(cal.model, cal.summary())
            graph = build_graph(train, config, grid)
            result = run_solver(graph, config, start_map=cal.start_map)  # as `slam-ogm map` starts the solve
            auc = held_out_auc(held, grid, result.marginals, graph.observed)["auc"]
            within1 = held_out_prediction(held, grid, result.labels, graph.observed)["within1"]
            print(f"{name} {method}: auc {auc:.4f} within1 {within1:.4f} ({result.info.get('probabilities')})",
                  flush=True)


if __name__ == "__main__":
    main(sys.argv[1].split(","), sys.argv[2].split(","))
