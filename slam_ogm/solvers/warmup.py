"""Kernels compiled before a solve starts, so that its CPU budget buys iterations, not compilation;
and, on a first run after an install, compiled ahead in a child process while this one reads its log.

numba compiles each kernel on its first call and keeps it in an on-disk cache (slam_ogm's
`_numba_cache_dir`). A first `slam-ogm map` after an install compiles about 20 CPU s of kernels
one after another, on one core, while the other has nothing to do: the log is read and the
sample traced first, and the solver's kernels (more than half of it) are needed only after
that. `compiling_ahead` starts a child process that compiles the solver's kernels into the
cache meanwhile; `compile_kernels` in this process waits for the child's report and then loads
them from the cache instead of compiling them a second time.
"""

from __future__ import annotations

import logging
import os
import pickle
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from .base import Stop
from .registry import get_method

log = logging.getLogger(__name__)

_COMPILED: set[tuple[str, str, str]] = set()
_AHEAD: "CompileAhead | None" = None  # the child compiling for this process, while `compiling_ahead` runs
AHEAD_TIMEOUT = 300.0  # seconds a solve waits for the child's kernels before it compiles them itself


def compile_kernels(method: str, model, options=None, *, tables: bool = True) -> float:
    """Compile (or load from numba's on-disk cache) every kernel `method` runs under `model` and
    `options`, by solving a three-ray graph with the same array types. Once per process and
    setting; returns the CPU seconds it took (waiting for a child compiling them ahead excluded).

    tables: also the fill of stored ray energies (a large graph's, factors.tables_pay). A child
    compiling ahead leaves it out: the run compiles it itself while the child compiles the rest."""
    key = (method, model.kind, repr(options))
    if key in _COMPILED:
        return 0.0
    from ..factors import graph_args

    tiny = _tiny_graph()
    start = time.process_time()
    if tables and method != "ism" and model.kind != "pcsm":  # the ISM reads no ray energies; PCSM stores none
        graph_args(tiny, model, tables=True)  # the solve below then reads them, as on a large graph
    if _AHEAD is not None:
        _AHEAD.wait_for(method, model.kind)
    solver = get_method(method)
    # three sweeps reach every kind of sweep (SRMP's outward ones open its third); a warm start from their
    # state reaches what a warm start runs (SRMP's exact bound, an online update's every solve)
    cold = solver.solve(tiny, model, options, Stop(max_iters=3))
    solver.solve(tiny, model, options, Stop(max_iters=1), init_state=cold.state)
    _COMPILED.add(key)
    return time.process_time() - start


def _tiny_graph():
    from ..tinygraph import graph_from_rays

    return graph_from_rays([[0, 1, 2], [3, 1, 4], [4, 5, 6, 7]], 8, hit=[True, False, True],
                           max_range=8.0)  # a sensor reaching past every ray, for models that need one


def _compile_map_tail() -> None:
    """The kernels a first map needs next, besides its solver's, in the order it needs them: the shadows'
    fill, and the parallel walk of a large graph (a calibration's sample is small: it takes the serial one)."""
    import numpy as np

    from ..factors import fill_shadows
    from ..grid import GridSpec
    from ..raytrace import trace_rays
    from ..scans import LaserScans

    fill_shadows(_tiny_graph(), np.zeros(8, dtype=np.uint8))  # after the calibration's first solve
    scans = LaserScans(poses=np.array([[1.0, 1.0, 0.0]]), ranges=np.array([[0.5, 3.0]], dtype=np.float32),
                       angles=np.array([0.0, 1.0]), max_range=2.0)
    # the whole log's rays; its plan and block walk the run compiled first (the calibration's sample), loaded
    trace_rays(scans, GridSpec.from_bounds(0, 0, 2, 2, 0.1), min_chord=0.5, parallel=True)


def cache_holds(method: str) -> bool:
    """Whether numba's cache already holds kernels of `method`'s module (then they load in a second or
    two, and a child compiling them ahead would only compete for the cores)."""
    module = get_method(method).solver.__module__.rsplit(".", 1)[-1]
    folder = os.environ.get("NUMBA_CACHE_DIR", "")
    return not folder or any(Path(folder).rglob(f"{module}.*.nbi"))


class CompileAhead:
    """A child process compiling into numba's cache the kernels of `jobs` ((method, model, options) each,
    then the map's tail), reporting each job on its stdout as it finishes. It shares the cache folder by
    inheriting NUMBA_CACHE_DIR.

    numba writes each cache file whole (a temporary file, then a rename), so a kernel is loaded
    complete or compiled here as before. The two processes may compile one kernel at once (a callee
    of the stored energies' fill and of the solver's sweeps, or the tail's tracing when this process
    is quick): they save the same entry, as two runs side by side do. numba does not guard two
    processes saving *different* signatures of one kernel at the same moment (the index could end up
    naming the other's file); the jobs are solved on a graph of the same array types as the run's, so
    each kernel has one signature in both (a fresh cache after a `map` holds one file a kernel)."""

    def __init__(self, jobs: list[tuple]):
        self._planned = {(method, model.kind) for method, model, _ in jobs}
        self._done: set[tuple[str, str]] = set()
        self._ended = False
        self._cond = threading.Condition()
        self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        try:
            self._proc.stdin.write(pickle.dumps(jobs))
            self._proc.stdin.close()
        except OSError:  # the child died at once: nothing to wait for
            pass
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self._proc.stdout:
            method, _, kind = line.decode().strip().partition(" ")
            with self._cond:
                self._done.add((method, kind))
                self._cond.notify_all()
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def wait_for(self, method: str, kind: str, timeout: float = AHEAD_TIMEOUT) -> None:
        """Until the child has compiled `method` under a model of `kind` (or ended, or `timeout` s)."""
        if (method, kind) not in self._planned:
            return
        start = time.perf_counter()
        with self._cond:
            self._cond.wait_for(lambda: (method, kind) in self._done or self._ended, timeout)
        waited = time.perf_counter() - start
        if waited > 0.05:
            log.info("waited %.1f s for %s's kernels, compiled ahead", waited, method)

    def close(self) -> None:
        """Stop the child if it is still compiling (an interrupted or failed run, or one that is done)."""
        if self._proc.poll() is None:
            self._proc.terminate()
        self._proc.wait()


@contextmanager
def compiling_ahead(jobs: list[tuple]):
    """Within the block, `compile_kernels` of a job's method and model kind waits for a child compiling the
    jobs' kernels, started here when numba's cache holds none of the first job's method (a first run
    after an install, or after an upgrade); otherwise nothing happens."""
    global _AHEAD
    if not jobs or _AHEAD is not None or cache_holds(jobs[0][0]):
        yield
        return
    try:
        ahead = CompileAhead(jobs)
    except OSError as exc:  # no child process here: this one compiles as it goes
        log.info("cannot compile ahead: %s", exc)
        yield
        return
    _AHEAD = ahead
    try:
        yield
    finally:
        _AHEAD = None
        ahead.close()


def _child() -> None:
    jobs = pickle.loads(sys.stdin.buffer.read())
    for method, model, options in jobs:
        compile_kernels(method, model, options, tables=False)
        print(method, model.kind, flush=True)
    _compile_map_tail()


if __name__ == "__main__":
    _child()
