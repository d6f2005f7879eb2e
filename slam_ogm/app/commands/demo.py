"""`slam-ogm demo`: the built-in world simulated and mapped with every method."""

from __future__ import annotations

from ..configure import mapping_config
from ..demo import run_demo
from ..options import DEMO_DEFAULTS
from .common import load_world_arg


def execute(args) -> int:
    run_demo(out=args.out, world=load_world_arg(args.world, args.world_size), sim_seconds=args.sim_seconds,
             config=mapping_config(args, DEMO_DEFAULTS))
    return 0
