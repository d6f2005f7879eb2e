"""`slam-ogm simulate`: a robot wandering in a world, written as a CARMEN log or a ROS bag."""

from __future__ import annotations

from ...core.errors import UserError
from ...sim.simulator import LaserConfig, simulate
from .common import load_world_arg, write_recording


def execute(args) -> int:
    world = load_world_arg(args.world, args.world_size)
    multiplicative = args.noise_model == "multiplicative"
    if multiplicative and not args.noise < 1:
        raise UserError(f"--noise {args.noise:g} with --noise-model multiplicative is a fraction of the range: "
                        "use a value below 1 (e.g. 0.05 for 5 %)")
    laser = LaserConfig(n_beams=args.beams, noise_sigma=0.0 if multiplicative else args.noise,
                        noise_frac=args.noise if multiplicative else 0.0)
    scans = simulate(world, seconds=args.seconds, seed=args.seed, laser=laser, pose_noise=tuple(args.pose_noise))
    note = write_recording(args.out, scans)
    print(f"wrote {args.out}: {scans.n_scans} scans, {scans.n_rays} readings of world {world.name!r} "
          f"({world.size[0]:g} x {world.size[1]:g} m){note}")
    return 0
