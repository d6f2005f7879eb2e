"""The bench's cold start: a whole `slam-ogm map` run in a fresh process after an install (an empty numba cache)
against a warm one, and after `slam-ogm warmup` (the install's one-off compile) against the warm one."""

from __future__ import annotations

import os
import statistics
import tempfile

from ..warmup import run_slam_ogm
from .common import load_average


def bench_cold_start(log_path, method: str = "ism", repeats: int = 3, extra: tuple[str, ...] = ()) -> dict:
    """Wall and CPU seconds of `slam-ogm map LOG --poses log` in a new process with an empty numba
    cache (a fresh install), with a warm one, and as the first map after `slam-ogm warmup --methods METHOD`
    on an empty cache (with the warm-up's own cost), medians of `repeats`."""

    def run(cache_dir: str, *command: str) -> tuple[float, float]:
        with tempfile.TemporaryDirectory() as out:
            command = command or ("map", str(log_path), "--poses", "log", "--method", method, *extra,
                                  "--out", os.path.join(out, "m"))
            done, wall, cpu = run_slam_ogm(*command, env=dict(os.environ, NUMBA_CACHE_DIR=cache_dir))
            done.check_returncode()
            return wall, cpu

    cold, warm, warmup, after_warmup = [], [], [], []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as cache:
            cold.append(run(cache))
            warm.append(run(cache))
        with tempfile.TemporaryDirectory() as cache:
            warmup.append(run(cache, "warmup", "--methods", method))
            after_warmup.append(run(cache))
    med = lambda xs, i: statistics.median(x[i] for x in xs)  # noqa: E731
    return {"log": str(log_path), "method": method, "options": list(extra), "load": load_average(),
            "cold_wall_seconds": med(cold, 0), "warm_wall_seconds": med(warm, 0),
            "cold_cpu_seconds": med(cold, 1), "warm_cpu_seconds": med(warm, 1),
            "cold_over_warm_wall": med(cold, 0) / med(warm, 0), "cold_over_warm_cpu": med(cold, 1) / med(warm, 1),
            "warmup_wall_seconds": med(warmup, 0), "warmup_cpu_seconds": med(warmup, 1),
            "after_warmup_wall_seconds": med(after_warmup, 0),
            "after_warmup_over_warm_wall": med(after_warmup, 0) / med(warm, 0)}
