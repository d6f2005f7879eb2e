"""`slam-ogm calibrate`: the beam model fitted to a log, written as JSON for 'map --model-params'."""

from __future__ import annotations

from dataclasses import replace

from ...io.jsonfile import write_json
from ...mapping.pipeline import grid_for
from ..configure import mapping_config
from ..maprun import describe_model, run_calibration
from .common import load_scans


def execute(args) -> int:
    # the grid's options, the seed and the hit shape: those of the map to come; it fits the beam model
    # (what --model-params reads), so it does not choose among models as 'map' does
    config = replace(mapping_config(args), choose_model=False)
    scans = load_scans(args)
    cal = run_calibration(scans, config, grid_for(scans, config), rounds=args.rounds)
    write_json(args.out, cal.to_json(log=str(args.log), resolution=config.resolution, min_chord=config.min_chord,
                                     cell_sigma=cal.model.cell_sigma, hit_scale=cal.model.hit_scale,
                                     hit_shape=cal.model.hit_shape))
    print(f"beam model of {args.log} at {config.resolution:g} m: {describe_model(cal.model)}")
    print(f"wrote {args.out}")
    return 0
