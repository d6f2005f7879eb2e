"""`slam-ogm warmup`: compile a first map's kernels into numba's cache (slam_ogm.app.warmup)."""

from __future__ import annotations

from ..warmup import warm_up


def execute(args) -> int:
    figures = warm_up(tuple(args.methods))
    for method, run in figures["methods"].items():
        print(f"{method}: a first map's kernels compiled or loaded in {run['wall_seconds']:.1f} s "
              f"({run['cpu_seconds']:.1f} CPU s)")
    print(f"the large logs' parallel ray walk: {figures['map_tail_cpu_seconds']:.1f} CPU s; numba's cache: "
          f"{figures['cache']}")
    return 0
