"""What the bench's sections share: the built-in cave world, a median of repeated timings, the load average, the shared data root."""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from ...io.locate import data_root_or_default
from ...sim.worlds import load_world, stage_world_path


def cave_world():

    path = stage_world_path("cave")
    return load_world(str(path) if path is not None else "cave")


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def shared_data():

    return data_root_or_default()


def first_time(trace: np.ndarray, reached) -> float:
    """CPU seconds of the first trace row for which reached(energy, bound) holds (inf if none)."""
    for row in trace:
        if reached(row[3], row[4]):
            return float(row[0])
    return math.inf


def load_average() -> str:
    """The machine's load averages (1, 5, 15 min): other jobs share these cores."""
    try:
        return " ".join(f"{v:.2f}" for v in __import__("os").getloadavg())
    except OSError:
        return "n/a"
