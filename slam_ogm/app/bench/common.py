"""What the bench's sections share: the cave world, a median of repeated timings, the load average, the shared data root."""

from __future__ import annotations

import logging
import math
import statistics
import time

import numpy as np

from ...io.locate import data_root_or_default, describe_search
from ...sim.worlds import World, load_world, stage_world_path

log = logging.getLogger(__name__)

# The name of the built-in world standing in for the Stage cave: another map, so its figures differ.
BUILTIN_CAVE = "cave-builtin"


def cave_world() -> World:
    """The Stage cave (stage/cave.png under the data root), else the built-in cave, named BUILTIN_CAVE.

    Which one it is depends on where the checkout lies (the data root is looked for beside it, see
    io/locate.py): a clone whose parent has no shared/data simulates another world, so every figure
    on it differs (the 5-minute online cave: 403 key scans against 398). The fallback is logged and
    named, so the figures that record the world's name (bench JSON "world") say which one they are.
    """
    path = stage_world_path("cave")
    if path is not None:
        return load_world(str(path))
    log.warning("Stage bitmap cave.png not found (%s): the bench simulates the built-in cave instead, "
                "whose figures differ from the Stage cave's", describe_search())
    world = load_world("cave")
    return World(world.occupied, world.size, BUILTIN_CAVE, world.outside_occupied)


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
