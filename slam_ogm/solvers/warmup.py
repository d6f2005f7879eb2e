"""Kernels compiled before a solve starts, so that its CPU budget buys iterations, not compilation."""

from __future__ import annotations

import time

from .base import Stop
from .registry import get_method

_COMPILED: set[tuple[str, str, str]] = set()


def compile_kernels(method: str, model, options=None) -> float:
    """Compile (or load from numba's on-disk cache) every kernel `method` runs under `model` and
    `options`, by solving a three-ray graph with the same array types. Once per process and
    setting; returns the CPU seconds it took."""
    key = (method, model.kind, repr(options))
    if key in _COMPILED:
        return 0.0
    from ..tinygraph import graph_from_rays

    tiny = graph_from_rays([[0, 1, 2], [3, 1, 4], [4, 5, 6, 7]], 8, hit=[True, False, True])
    tiny.max_range = 10.0  # a model that takes its range from the scans (beam) needs one; the types are what count
    start = time.process_time()
    get_method(method).solve(tiny, model, options, Stop(max_iters=2))
    _COMPILED.add(key)
    return time.process_time() - start
