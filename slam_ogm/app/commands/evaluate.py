"""`slam-ogm evaluate`: a map's figures (energy, held-out scan prediction and AUC, F1) from its files and its log."""

from __future__ import annotations

import json

from ...core.errors import UserError
from ...io.jsonfile import write_json
from ...io.recorded import read_recording
from ..evaluate import evaluate_map, format_figures
from .common import load_world_arg


def execute(args) -> int:
    truth_world = None
    if args.truth:
        truth_world = load_world_arg(args.truth, args.world_size)
    elif args.world_size:
        raise UserError("--world-size is the size of the --truth bitmap: give --truth too")
    log = read_recording(args.log, max_range=args.max_range, laser_offset=args.laser_offset)
    figures = evaluate_map(args.map, log.scans, hold_out=args.hold_out, hold_out_blocks=args.hold_out_blocks,
                           truth_world=truth_world, poses=args.poses, auc=args.auc)
    if args.json is not None:
        text = json.dumps(figures, sort_keys=False, allow_nan=True)
        if args.json == "-":
            print(text)
            return 0
        write_json(args.json, figures)
    print(format_figures(figures))
    return 0
