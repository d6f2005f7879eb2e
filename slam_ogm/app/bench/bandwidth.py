"""This machine's streaming read bandwidth per core: the yardstick of every kernel's speed in `bench`.

A pass that reads one 8-byte word an edge can at best run at bandwidth / 8 edges a second on one core, so a
kernel's edges per second x 8 B / bandwidth (`share_of_bandwidth`) is how near memory speed it runs. Taken in
the same run as the kernels, the share survives a machine whose absolute speed moves by 1.5x within an hour.
The probe is a numba sum over PROBE_BYTES of float64 (fastmath: the additions reassociate into vector lanes,
so the sum waits on memory, not on the adder's latency), one thread, the median of a few passes.
"""

from __future__ import annotations

import statistics
import time

import numba
import numpy as np
from numba import njit

from .common import load_average

PROBE_BYTES = 1 << 30  # 1 GiB: far beyond every cache
QUICK_PROBE_BYTES = 1 << 28
WORD_BYTES = 8


@njit(cache=True, fastmath=True)
def _sum(a):
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i]
    return s


def read_bandwidth(n_bytes: int = PROBE_BYTES, repeats: int = 3) -> dict:
    """{"bytes_per_second": one core's streaming read rate, "probe_bytes", "load"} (median of `repeats`)."""
    a = np.ones(max(int(n_bytes) // 8, 1), dtype=np.float64)  # written once: its pages are in memory
    _sum(a[:1024])  # compiled (or loaded from the cache) outside the timing
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        seconds = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            total = _sum(a)
            seconds.append(time.perf_counter() - t0)
    finally:
        numba.set_num_threads(threads)
    if total != a.shape[0]:
        raise RuntimeError(f"bandwidth probe summed {total}, expected {a.shape[0]}")
    return {"bytes_per_second": a.nbytes / statistics.median(seconds), "probe_bytes": int(a.nbytes),
            "load": load_average()}


def share_of_bandwidth(edges_per_second_per_core: float, bytes_per_second: float) -> float:
    """A kernel's rate as a share of one word an edge at the probe's rate: 1 reads as fast as memory streams."""
    return edges_per_second_per_core * WORD_BYTES / bytes_per_second
