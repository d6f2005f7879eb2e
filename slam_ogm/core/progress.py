"""Progress bars for long work (tqdm): a solver's time budget, a reader's lines or scans."""

from __future__ import annotations

import math
import sys
import time

from tqdm import tqdm


class SolverProgress:
    """A bar over the solver's time budget (wall clock, as `Stop.max_seconds`), showing iteration, energy and gap.

    Use its `update` as the solver callback.
    """

    def __init__(self, method: str, max_seconds: float, *, disable: bool | None = None):
        self.method = method
        self.total = max_seconds if math.isfinite(max_seconds) else None
        self.disable = (not sys.stderr.isatty()) if disable is None else disable
        self._bar = None
        self._t0 = None

    def __enter__(self):
        self._t0 = time.perf_counter()
        self._bar = tqdm(total=self.total, desc=self.method, unit="s", disable=self.disable, leave=False,
                         bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.0f} s {postfix}")
        return self

    def update(self, iteration: int, energy: float, bound: float):
        now = time.perf_counter() - self._t0
        if self.total is not None:
            now = min(now, self.total)
        self._bar.n = now
        post = f"it {iteration} E {energy:.6g}"
        if not math.isnan(bound) and energy != 0:
            post += f" gap {100 * (energy - bound) / abs(energy):.3g}%"
        self._bar.set_postfix_str(post, refresh=True)
        return None

    def __exit__(self, *exc):
        self._bar.close()
        return False


def reading_bar(total: int, name: str, unit: str, *, enabled: bool = True, min_total: int = 1 << 14):
    """A bar over a read of `total` lines or scans of the file `name`, or None when it is too short to need
    one (it shows only after a second, so a fast read prints nothing)."""
    if not enabled or total < min_total:
        return None
    return tqdm(total=total, desc=name, unit=unit, delay=1.0, leave=False)
