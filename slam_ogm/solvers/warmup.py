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

import dataclasses
import logging
import os
import pickle
import subprocess
import sys
import threading
import time
from contextlib import contextmanager, suppress
from pathlib import Path

import numpy as np

from ..core.grid import GridSpec
from ..core.scans import LaserScans
from ..graph.parallel import ray_blocks
from ..graph.tinygraph import graph_from_rays
from ..graph.tracing import trace_rays
from ..model.factors import flip_energy_edges
from ..model.sensor import SensorModel
from ..model.tables import graph_args
from .base import Stop
from .bp import compile_residual_sweeps, compile_sample_start
from .registry import get_method
from .shadows import fill_shadows

log = logging.getLogger(__name__)

_COMPILED: set[tuple[str, str, str, bool]] = set()
_AHEAD: "CompileAhead | None" = None  # the child compiling for this process, while `compiling_ahead` runs
AHEAD_STALL = 60.0  # seconds without a report from the child before a solve stops it and compiles the rest itself


def compile_kernels(method: str, model, options=None, *, tables: bool = True, local: bool = False) -> float:
    """Compile (or load from numba's on-disk cache) every kernel `method` runs under `model` and
    `options`, by solving a three-ray graph with the same array types. Once per process and
    setting; returns the CPU seconds it took (waiting for a child compiling them ahead excluded).

    tables: also the fill of stored ray energies (a large graph's, model.tables.tables_pay). A child
    compiling ahead leaves it out: the run compiles it itself while the child compiles the rest.
    local: also what a solve of some rays only runs (an online update's local sweeps: BP's own kernels,
    several seconds on a first run, which a one-off map never needs)."""
    key = (method, model.kind, repr(options), local)
    if key in _COMPILED:
        return 0.0

    tiny = _tiny_graph()
    start = time.process_time()
    solver = get_method(method)
    if tables and solver.forward_model and model.kind != "pcsm":  # the ISM reads no ray energies; PCSM stores none
        graph_args(tiny, model, tables=True)  # the solve below then reads them, as on a large graph
    ahead = _AHEAD
    if ahead is not None:
        ahead.wait_for(method, model.kind)
    # three sweeps reach every kind of sweep (SRMP's outward ones open its third); a warm start from their
    # state reaches what a warm start runs (SRMP's exact bound), and one of some rays only, in place, what
    # an online update's runs (BP's local sweeps; the other methods take the whole graph)
    cold = solver.solve(tiny, model, options, Stop(max_iters=3))
    if getattr(solver.options(options), "schedule", None) == "residual":
        compile_residual_sweeps(_tiny_graph())
    if getattr(solver.options(options), "start", None) == "sample":
        compile_sample_start(_tiny_graph())
    if solver.warm_startable:
        warm = solver.solve(tiny, model, options, Stop(max_iters=1), init_state=cold.state)
        if local and solver.local_updates:
            some = np.arange(tiny.n_rays) == 0
            solver.solve(tiny, model, options, Stop(max_iters=1),
                         init_state=dataclasses.replace(warm.state, active_rays=some, undamped_rays=some,
                                                        in_place=True))
    _COMPILED.add(key)
    marker = _compiled_marker(method, model.kind)
    if marker is not None and not marker.exists():
        with suppress(OSError):  # a read-only cache: the next run compiles ahead again, no worse
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.touch()
    return time.process_time() - start


def _tiny_graph():
    return graph_from_rays([[0, 1, 2], [3, 1, 4], [4, 5, 6, 7]], 8, hit=[True, False, True],
                           max_range=8.0)  # a sensor reaching past every ray, for models that need one


def compile_map_tail() -> None:
    """The kernels a first map needs besides its solvers', compiled after them: the shadows' fill (after a
    calibration's solve), and the parallel walk of the whole log (a calibration's sample is small: it takes
    the serial one)."""
    fill_shadows(_tiny_graph(), np.zeros(8, dtype=np.uint8))  # after the calibration's first solve
    tiny = _tiny_graph()  # the choice's conditional beliefs (every model's arguments have one type)
    flip_energy_edges(graph_args(tiny, SensorModel()), 4, ray_blocks(tiny.ray_ptr), np.zeros(8, dtype=np.uint8),
                      np.zeros(tiny.n_edges, dtype=np.float32))
    scans = LaserScans(poses=np.array([[1.0, 1.0, 0.0]]), ranges=np.array([[0.5, 3.0]], dtype=np.float32),
                       angles=np.array([0.0, 1.0]), max_range=2.0)
    # the whole log's rays; its plan and block walk the run compiled first (the calibration's sample), loaded
    trace_rays(scans, GridSpec.from_bounds(0, 0, 2, 2, 0.1), min_chord=0.5, parallel=True)


def _compiled_marker(method: str, kind: str) -> Path | None:
    """The file that says numba's cache holds `method`'s kernels under a model of `kind`: written once
    `compile_kernels` has compiled them all, so a process stopped half-way leaves none (the cache folder
    is one per version of the sources, see `slam_ogm._numba_cache_dir`)."""
    folder = os.environ.get("NUMBA_CACHE_DIR", "")
    return Path(folder, "compiled", f"{method}.{kind}.{sys.implementation.cache_tag}") if folder else None


def cache_holds(method: str, kind: str) -> bool:
    """Whether numba's cache already holds `method`'s kernels under a model of `kind` for this Python (then
    they load in a second or two, and a child compiling them ahead would only compete for the cores)."""
    marker = _compiled_marker(method, kind)
    return marker is None or marker.exists()


def _lock_cache_saves() -> None:
    """Serialise numba's cache saves between processes with a lock file beside each index of this
    package's cache (NUMBA_CACHE_DIR, which `slam_ogm` sets); installed on import of `slam_ogm.solvers`.

    numba saves a kernel by reading its index, adding the entry with the next free data file name,
    and writing the index and then the data file, each whole (a temporary file, then a rename), but
    with no lock between processes: two processes saving *different* signatures of one kernel at once
    can both take the same name, and the index can end up naming the other's code. A run and its child
    compiling ahead may do just that (MH's `_beam_theta` has two signatures, SRMP's `first_hit_energy`
    another than BP's), and so may two runs side by side. Loading stays unlocked: it reads whole files."""
    try:
        import fcntl  # noqa: F401

        from numba.core.caching import IndexDataCacheFile
    except ImportError:  # no flock here, or another numba: its saves as they are
        return
    if not getattr(IndexDataCacheFile.save, "locked", False):
        IndexDataCacheFile.save = _under_lock(IndexDataCacheFile.save)


def _under_lock(save):
    """`save(cache_file, key, data)` under an exclusive flock of the file beside cache_file's index."""
    import fcntl

    def locked_save(self, key, data):
        if not self._index_path.startswith(os.environ.get("NUMBA_CACHE_DIR") or "\0"):  # another library's cache
            return save(self, key, data)
        with open(self._index_path + ".lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                return save(self, key, data)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)

    locked_save.locked = True
    return locked_save


_lock_cache_saves()


class CompileAhead:
    """A child process compiling into numba's cache the kernels of `jobs` ((method, model, options) each,
    then the map's tail), reporting each job on its stdout as it finishes. It shares the cache folder by
    inheriting NUMBA_CACHE_DIR, and imports the package this process runs (`_child_env`).
    It runs at the lowest priority: it takes the core this process leaves idle (one-thread compiling and
    reading), never one a solve's budget is counting on. Both may compile one kernel at once: numba's
    saves are serialised (`_lock_cache_saves`)."""

    def __init__(self, jobs: list[tuple]):
        payload = pickle.dumps(jobs)  # before the child exists: a job that cannot travel leaves nothing behind
        self._planned = {(method, model.kind) for method, model, _ in jobs}
        self._done: set[tuple[str, str]] = set()
        self._ended = False
        self._cond = threading.Condition()
        self._proc = subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=_child_env())
        try:
            self._proc.stdin.write(payload)
        except OSError:  # the child died at once: nothing to wait for
            pass
        finally:
            with suppress(OSError):
                self._proc.stdin.close()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        try:
            for line in self._proc.stdout:
                method, _, kind = line.decode(errors="replace").strip().partition(" ")
                with self._cond:
                    self._done.add((method, kind))
                    self._cond.notify_all()
        except (OSError, ValueError):  # the pipe closed under it
            pass
        finally:
            self._end()

    def _end(self) -> None:
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def wait_for(self, method: str, kind: str, stall: float = AHEAD_STALL) -> None:
        """Until the child has compiled `method` under a model of `kind`, or ended. A child that reports
        nothing for `stall` s is stopped and the run compiles the rest itself: at the lowest priority it
        starves on a machine whose cores other work keeps busy, and a slow job is no reason to wait."""
        if (method, kind) not in self._planned:
            return
        start = time.perf_counter()
        with self._cond:
            while not ((method, kind) in self._done or self._ended):
                reports = len(self._done)
                if not self._cond.wait_for(lambda: len(self._done) > reports or self._ended, stall):
                    break
            done = (method, kind) in self._done or self._ended
        if not done:
            log.info("the child compiling ahead reported nothing in %.0f s before %s: stopped", stall, method)
            self.close()
            self._end()
        waited = time.perf_counter() - start
        if waited > 0.05:
            log.info("waited %.1f s for %s's kernels, compiled ahead", waited, method)

    def close(self) -> None:
        """Stop the child if it is still compiling (an interrupted or failed run, or one that is done)."""
        if self._proc.poll() is None:
            self._proc.terminate()
        self._proc.wait()
        self._reader.join(timeout=5.0)  # the pipe's end reaches it once the child is gone
        self._proc.stdout.close()


def _child_env() -> dict:
    """This environment, with the folder this package is imported from on PYTHONPATH where a plain
    interpreter would not find it (a source tree run in place): an installed package's site-packages
    is left out, since PYTHONPATH would put it ahead of the standard library."""
    import site

    root = str(Path(__file__).resolve().parents[2])
    installed = {str(Path(p).resolve()) for p in [*site.getsitepackages(), site.getusersitepackages()]}
    if root in installed:
        return dict(os.environ)
    return dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, (root, os.environ.get("PYTHONPATH")))))


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity on this platform
        return os.cpu_count() or 1


@contextmanager
def compiling_ahead(jobs: list[tuple]):
    """Within the block, `compile_kernels` of a job's method and model kind waits for a child compiling
    the jobs whose solver numba's cache does not hold all the kernels of (`cache_holds`: a first run after
    an install or an upgrade, or after one stopped while compiling, or a method run for the first time),
    started here; with none of them, or a single core, nothing happens."""
    global _AHEAD
    jobs = [job for job in jobs if not cache_holds(job[0], job[1].kind)]
    if not jobs or _AHEAD is not None or _cores() < 2:
        yield
        return
    try:
        ahead = CompileAhead(jobs)
    except (OSError, pickle.PicklingError, TypeError, AttributeError) as exc:  # this one compiles as it goes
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
    try:
        os.nice(19)  # the parent's idle core only (see CompileAhead)
    except (AttributeError, OSError):
        pass
    jobs = pickle.loads(sys.stdin.buffer.read())
    for method, model, options in jobs:
        compile_kernels(method, model, options, tables=False)
        print(method, model.kind, flush=True)
    compile_map_tail()


if __name__ == "__main__":
    _child()
