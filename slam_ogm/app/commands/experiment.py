"""`slam-ogm experiment`: the paper's Figures 2-4 and a results table (slam_ogm.app.experiment)."""

from __future__ import annotations

import shlex
import sys

from ..configure import experiment_model
from ..experiment import run_experiment


def _names(text: str | None) -> list[str] | None:
    return None if text is None else [t.strip() for t in text.split(",") if t.strip()]


def execute(args) -> int:
    command = "slam-ogm " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["experiment"] else None
    run_experiment(out=args.out, budget=args.budget, quick=args.quick, datasets=_names(args.datasets),
                   methods=_names(args.methods), resolution=args.resolution, seed=args.seed, command=command,
                   model=experiment_model(args.model, args.hit_shape))
    return 0
