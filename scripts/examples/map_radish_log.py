#!/usr/bin/env python3
"""Map a recorded log with its own poses, and ask which map predicts the scans it never saw.

A Radish "corrected" log holds scan-matched poses, so it can be mapped as it is. Without a
floor plan there is no F1 to compute; what a map can still be asked is how well it predicts
scans left out of it. Every 10th scan is held out, the rest are mapped twice on one grid,
by the ISM (log-odds, the baseline) and by BP-max on the beam forward model calibrated on the
training scans, and each held-out returning beam is marched through each map to its first
occupied cell: `within1` is the share of beams whose range the map predicts within one cell.

The chord hit shape is the one to map real logs with: it models where a beam stops, which is
what held-out prediction scores (the default normal shape suits floor-plan F1 instead).

    python scripts/examples/map_radish_log.py                      # intel, first 300 scans
    python scripts/examples/map_radish_log.py --log any.log.gz --scans 0 --seconds 30

The default log is radish/intel-corrected.log.gz under the data root ($SLAM_OGM_DATA, data/
or ../shared/data: slam_ogm.io.locate). Also accepted: any CARMEN log or ROS bag that carries
poses. The maps are written to --out as map_server files (PGM + YAML) with a PNG and an NPZ.
"""

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from slam_ogm.eval.scan_prediction import held_out_prediction, split_hold_out
from slam_ogm.io.locate import describe_search, find_data
from slam_ogm.io.recorded import read_recording
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.mapping.pipeline import calibrate_model, grid_for, map_scans
from slam_ogm.maps.files import save_map
from slam_ogm.model.sensor import SensorModel, hit_shape_fields

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--log", type=Path, help="a CARMEN log or ROS bag (default: Radish intel, if found)")
parser.add_argument("--scans", type=int, default=300, help="map the first N scans (0: all; default 300)")
parser.add_argument("--hold-out", type=int, default=10, help="hold out every K-th scan (default 10)")
parser.add_argument("--seconds", type=float, default=10.0, help="wall-clock budget of BP-max (default 10)")
parser.add_argument("--out", type=Path, default=Path("radish_maps"), help="output folder (default radish_maps)")
args = parser.parse_args()

# 1. The scans, with the log's own poses.
log = args.log or find_data("radish", "intel-corrected.log.gz")
if log is None:
    sys.exit(f"no Radish intel log found ({describe_search()}): pass --log PATH")
scans = read_recording(log, progress=False).scans
if 0 < args.scans < scans.n_scans:
    scans = scans.subset(np.arange(args.scans))
train, held = split_hold_out(scans, args.hold_out)
print(f"{log.name}: {scans.n_scans} scans, {train.n_scans} mapped, {held.n_scans} held out")

# 2. One grid for both maps (sized on every scan, so that held-out beams stay on it), and the beam
#    model calibrated on the training scans only. method= and model= are always given explicitly.
config = MappingConfig(method="bp-max", model=SensorModel(kind="beam", **hit_shape_fields("chord")),
                       resolution=0.05, max_seconds=args.seconds)
grid = grid_for(scans, config)
config.model = calibrate_model(train, config, grid).model
print("calibrated beam model: " + ", ".join(f"{k} {v:.3g}" for k, v in config.model.beam_params().items()
                                            if k in ("w_hit", "w_short", "w_max", "w_rand", "sigma0", "sigma1")))

# 3. Map with each method, score on the held-out scans, save.
args.out.mkdir(parents=True, exist_ok=True)
scores = {}
for method in ("ism", "bp-max"):
    out = map_scans(train, dataclasses.replace(config, method=method), grid=grid)
    r = out.result
    scores[method] = held_out_prediction(held, grid, r.labels, out.graph.observed)
    save_map(args.out / method, grid, r.labels, out.graph.observed, probabilities=r.marginals, result=r)
    s = scores[method]
    print(f"{method:7s} energy {r.energy:12.1f}  held-out within one cell {s['within1']:.3f}, two cells "
          f"{s['within2']:.3f}, median error {s['median_err']:.3f} m  ({out.solve_seconds:.1f} s)")

gain = scores["bp-max"]["within1"] - scores["ism"]["within1"]
print(f"forward model vs ISM, held-out beams within one cell: {gain:+.3f}")
print(f"wrote {args.out}/ism.* and {args.out}/bp-max.* (pgm, yaml, png, npz)")
