"""The readings a logger wrote for "no return": a tight cluster at the top of a log's ranges, told apart from
real hits by how much denser it is than the readings just below it."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# A no-return cluster: readings within this spread at the top of the range (loggers write "nothing
# seen" as a few values, e.g. 32.759-32.767, 51.01-51.16, 81.87-81.91, not always one number).
NO_RETURN_SPREAD = 0.16
_CLUSTER_REACH = 0.30      # a chain of cluster values (gaps <= _CLUSTER_GAP) may reach this far down
_CLUSTER_GAP = 0.06
_BELOW_WINDOW = 1.0        # metres below the cluster where its background density is measured
_MIN_SEPARATION = 5.0      # cluster density / background density, both per metre
_MIN_WIDTH = 0.05          # a one-value cluster counts as this wide (readings are printed to ~1 cm)
_LEVEL_FACTOR = 3.0        # a cluster value / step holds this many times what the background gives it
_CHANCE = 1e-6             # ... and the background gives it that many by chance less often than this


@dataclass(frozen=True)
class NoReturnCluster:
    """Readings a logger wrote for "no return": [low, high] metres, `value` the most frequent."""

    low: float
    high: float
    value: float
    count: int

    def describe(self) -> str:
        span = f"{self.low:g}" if self.low == self.high else f"{self.low:g}-{self.high:g}"
        return f"no-return cluster {span} m in the data"


def find_no_return_cluster(ranges: np.ndarray) -> NoReturnCluster | None:
    """The tight cluster of readings at the top of the range that a logger writes for "no return".

    A candidate starts at one of the top readings, repeated more often than the values just below it,
    with at most 5 % as many readings above it. It grows downwards, one repeated value at a time, within
    NO_RETURN_SPREAD m of its top and then along a chain (gaps <= _CLUSTER_GAP, at most _CLUSTER_REACH
    from the top); each step must itself stand out from the background (_stands_out): the readings it adds,
    between the new value and the cluster's low end, must be far denser than the metre below them.
    Where the readings become a continuum of the background hit density (noisy hits running up to
    the max range, printed so finely that chance repeats are common), the cluster stops. It is the
    no-return value when it is separated from the readings below it: its density (readings per metre
    over its spread, at least _MIN_WIDTH) is at least _MIN_SEPARATION times that of the metre below.
    A real wall at the top of a log's ranges sits on a continuum of nearer readings and fails that
    test; a logger's no-return value, however rare, sits alone. None if no such cluster.
    """
    r = np.asarray(ranges, dtype=np.float32).reshape(-1)
    r = r[np.isfinite(r) & (r > 0)]
    if r.size == 0:
        return None
    values, counts = np.unique(r, return_counts=True)
    values64 = values.astype(np.float64)
    cum = np.concatenate([[0], np.cumsum(counts)])  # cum[i] = readings below values[i]
    total = int(cum[-1])

    def n_between(lo: float, hi_index: int) -> int:  # readings in [lo, values[hi_index]]
        return int(cum[hi_index + 1] - cum[np.searchsorted(values64, lo, "left")])

    for j in range(len(values) - 1, max(-1, len(values) - 31), -1):
        top = values64[j]
        above = total - int(cum[j + 1])
        i0 = int(np.searchsorted(values64, top - NO_RETURN_SPREAD, "left"))
        below_values = counts[np.searchsorted(values64, values64[i0] - _BELOW_WINDOW, "left"):i0]
        background = float(np.median(below_values)) if below_values.size else 1.0
        level = max(2.0, _LEVEL_FACTOR * background)
        if counts[j] < level:
            continue  # a stray reading on top: a lower candidate has it "above"
        # Grow downwards from the top: through the repeated values within the spread, then along a chain
        # of them a little further down (a wider logger cluster); every step must stand out.
        lo_i = j
        k = j - 1
        while k >= 0 and top - values64[k] <= _CLUSTER_REACH:
            if top - values64[k] > NO_RETURN_SPREAD and values64[lo_i] - values64[k] > _CLUSTER_GAP:
                break
            if counts[k] >= level:
                added = int(cum[lo_i] - cum[k])  # readings in [values[k], values[lo_i])
                density_below = n_between(values64[k] - _BELOW_WINDOW, k - 1) / _BELOW_WINDOW if k > 0 else 0.0
                if _stands_out(added, density_below * (values64[lo_i] - values64[k])):
                    lo_i = k
            k -= 1
        low = values64[lo_i]
        count = int(cum[j + 1] - cum[lo_i])
        if count < 5 or above > 0.05 * count:
            continue
        below = n_between(low - _BELOW_WINDOW, lo_i - 1) if lo_i > 0 else 0
        density = count / max(top - low, _MIN_WIDTH)
        if density < _MIN_SEPARATION * below / _BELOW_WINDOW:
            continue
        mode = lo_i + int(np.argmax(counts[lo_i:j + 1]))
        return NoReturnCluster(low=float(values[lo_i]), high=float(values[j]), value=float(values[mode]),
                               count=count)
    return None


def _stands_out(added: int, expected: float) -> bool:
    """Whether `added` readings in a stretch where the background density predicts `expected` are more
    than that background: _LEVEL_FACTOR times as many, and that many by chance (Poisson) less likely than
    _CHANCE. The second rule matters where readings are printed so finely that the background puts
    a fraction of a reading on each value: three readings on one value are then a common coincidence."""
    if added < _LEVEL_FACTOR * expected:
        return False
    return _poisson_at_least(added, expected) < _CHANCE


def _poisson_at_least(n: int, mean: float) -> float:
    """P(X >= n) for X ~ Poisson(mean), for n >= mean (summed from n up, in log space)."""
    if n <= 0:
        return 1.0
    if mean <= 0.0:
        return 0.0
    log_term = n * math.log(mean) - mean - math.lgamma(n + 1)
    total, k = 0.0, n
    while True:
        term = math.exp(log_term)
        total += term
        k += 1
        log_term += math.log(mean / k)
        if term < 1e-18 * max(total, 1e-300) or k > n + 10_000:
            return min(total, 1.0)


def find_no_return_value(ranges: np.ndarray) -> float | None:
    """The most frequent value of the no-return cluster (find_no_return_cluster), or None."""
    cluster = find_no_return_cluster(ranges)
    return None if cluster is None else cluster.value
