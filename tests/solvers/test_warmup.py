"""Kernels compiled ahead in a child process (solvers.warmup), as a first run after an install has them."""

import json
import os
import signal
import subprocess
import sys
import time

from slam_ogm.app.maprun import solver_jobs
from slam_ogm.mapping.config import MappingConfig
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import warmup

# Scripts run in a fresh process with an empty numba cache, which list the kernels that process compiled
# itself (`compiled`) from where they call `listen()`.
_LISTEN = """
import json, sys
from numba.core import event

compiled = []


class Compiles(event.Listener):
    def on_start(self, ev):
        pass

    def on_end(self, ev):
        compiled.append(ev.data["dispatcher"].py_func.__qualname__)


def listen():
    event.register("numba:compile", Compiles())
"""

_RUN = _LISTEN + """
listen()
from slam_ogm.model.sensor import SensorModel
from slam_ogm.solvers import warmup

model = SensorModel()
before = warmup.cache_holds("ism", "pcsm")
if sys.argv[1] == "ahead":
    with warmup.compiling_ahead([("ism", model, None)]):
        warmup.compile_kernels("ism", model)
else:
    warmup.compile_kernels("ism", model)
print(json.dumps({"before": before, "after": warmup.cache_holds("ism", "pcsm"), "compiled": compiled}))
"""


def _fresh_run(how: str, cache) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    out = subprocess.run([sys.executable, "-c", _RUN, how], env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_solver_compiled_ahead_is_loaded_not_compiled_again(tmp_path):
    alone = _fresh_run("alone", tmp_path / "alone")
    assert not alone["before"] and alone["after"]
    assert "ism_update" in alone["compiled"]  # an empty cache: this process compiles the ISM itself
    ahead = _fresh_run("ahead", tmp_path / "ahead")
    assert not ahead["before"] and ahead["after"]
    assert "ism_update" not in ahead["compiled"]  # the child compiled it; this process loaded it


def test_a_child_that_fails_is_not_waited_for():
    ahead = warmup.CompileAhead([("no-such-method", SensorModel(), None)])  # the child raises and ends
    try:
        start = time.perf_counter()
        ahead.wait_for("no-such-method", "pcsm", stall=120)
        assert time.perf_counter() - start < 60
        start = time.perf_counter()
        ahead.wait_for("ism", "pcsm")  # not a job of the child: no wait at all
        assert time.perf_counter() - start < 0.5
    finally:
        ahead.close()


def test_a_child_still_compiling_is_stopped_on_close():
    ahead = warmup.CompileAhead([("bp-max", SensorModel(kind="beam"), None)])
    start = time.perf_counter()
    ahead.close()
    assert ahead._proc.returncode == -signal.SIGTERM  # stopped, not left to finish
    assert time.perf_counter() - start < 10


def test_a_timed_out_child_is_stopped(monkeypatch):
    ahead = warmup.CompileAhead([("bp-max", SensorModel(kind="beam"), None)])
    try:
        ahead.wait_for("bp-max", "beam", stall=0.01)  # far too short for any compile
        assert ahead._proc.returncode is not None and ahead._ended
    finally:
        ahead.close()


def test_the_commands_compile_ahead_what_they_solve(monkeypatch, tmp_path):
    """`map` enters `compiling_ahead` with its solver's jobs (a fresh install's first map; here recorded)."""
    from contextlib import contextmanager

    from slam_ogm.app.cli import main

    seen = []

    @contextmanager
    def record(jobs):
        seen.append([(m, model.kind) for m, model, _ in jobs])
        yield

    import slam_ogm.app.commands.map as map_command

    monkeypatch.setattr(map_command, "compiling_ahead", record)  # where the command looks it up
    log = tmp_path / "run.log"
    assert main(["simulate", "--seconds", "5", "--out", str(log)]) == 0
    assert main(["map", str(log), "--poses", "log", "--method", "dd", "--seconds", "1", "--out",
                 str(tmp_path / "m")]) == 0
    assert seen == [[("bp-max", "beam"), ("dd", "beam")]]


def test_no_child_where_the_cache_holds_the_kernels(monkeypatch):
    monkeypatch.setattr(warmup, "cache_holds", lambda method, kind: True)
    with warmup.compiling_ahead([("bp-max", SensorModel(kind="beam"), None)]):
        assert warmup._AHEAD is None


def test_a_map_compiles_ahead_what_it_needs_first():
    beam = SensorModel(kind="beam")
    jobs = solver_jobs(MappingConfig(method="srmp", model=beam))  # calibrated first, with BP-max
    assert [(m, model.kind) for m, model, _ in jobs] == [("bp-max", "beam"), ("srmp", "beam")]
    jobs = solver_jobs(MappingConfig(method="bp-max", model=beam))
    assert [(m, model.kind) for m, model, _ in jobs] == [("bp-max", "beam")]
    jobs = solver_jobs(MappingConfig(method="dd", model=SensorModel(kind="pcsm")))  # PCSM: no calibration
    assert [(m, model.kind) for m, model, _ in jobs] == [("dd", "pcsm")]


# Lists every kernel signature this process takes on from where it calls `listen()`, compiled or loaded from
# numba's cache alike: a solve after `compile_kernels` must take on none, which this process can check with the
# test run's own cache (warm or not) instead of an empty one.
_LISTEN_ANY = """
from numba.core.dispatcher import Dispatcher

compiled = []


def listen():
    taken_on = Dispatcher.add_overload

    def add_overload(self, cres):
        compiled.append(self.py_func.__qualname__)
        return taken_on(self, cres)

    Dispatcher.add_overload = add_overload
"""

_SOLVE_AFTER_WARMUP = _LISTEN_ANY + """
import json
import numpy as np
from dataclasses import replace
from slam_ogm.model.tables import tables_pay
from slam_ogm.core.grid import GridSpec
from slam_ogm.model.sensor import SensorModel
from slam_ogm.graph.tracing import trace_rays
from slam_ogm.core.scans import LaserScans
from slam_ogm.solvers import get_method, solve
from slam_ogm.solvers.base import Stop
from slam_ogm.solvers.warmup import compile_kernels

rng = np.random.default_rng(1)
n = 700
scans = LaserScans(poses=np.column_stack([rng.uniform(2, 8, n), rng.uniform(2, 8, n), rng.uniform(-3, 3, n)]),
                   ranges=rng.uniform(0.5, 7.0, (n, 91)), angles=np.linspace(-np.pi / 2, np.pi / 2, 91),
                   max_range=6.0)
graph = trace_rays(scans, GridSpec.from_bounds(0, 0, 10, 10, 0.05), min_chord=0.5)
model = SensorModel(kind="beam")
some = np.zeros(graph.n_rays, dtype=bool)
some[::3] = True
for method in ("srmp", "bp-max"):
    compile_kernels(method, model, local=True)
listen()
for method in ("srmp", "bp-max"):
    cold = solve(method, graph, model, stop=Stop(max_iters=5, converge_tol=0.0))
    warm = solve(method, graph, model, stop=Stop(max_iters=2, converge_tol=0.0), init_state=cold.state)
    # an online update's: in place, and for a method of local updates, of some rays only
    local = replace(warm.state, in_place=True, **({"active_rays": some, "undamped_rays": some}
                                                  if get_method(method).local_updates else {}))
    solve(method, graph, model, stop=Stop(max_iters=2, converge_tol=0.0), init_state=local)
print(json.dumps({"stores_tables": bool(tables_pay(graph, model)), "compiled": compiled}))
"""


def test_a_solve_after_compile_kernels_compiles_nothing(tmp_path):
    """A large graph's stored energies (their fill), every sweep of SRMP (its outward sweeps open the third),
    a warm start's exact bound and BP's local sweeps of an online update are compiled by `compile_kernels`,
    not inside a solve's budget (a fresh process; this test run's numba cache: what the solves take on, loaded or
    compiled, is listed)."""
    out = subprocess.run([sys.executable, "-c", _SOLVE_AFTER_WARMUP], check=True, capture_output=True, text=True)
    run = json.loads(out.stdout.strip().splitlines()[-1])
    assert run["stores_tables"]
    assert run["compiled"] == []


def test_numba_cache_saves_are_locked(tmp_path, monkeypatch):
    """A save into this package's numba cache runs under an exclusive flock of a file beside its index
    (warmup._lock_cache_saves; a flock belongs to an open file, so a second open in one process is refused
    as another process's would be); another library's cache is left alone."""
    import fcntl

    from numba.core.caching import IndexDataCacheFile

    assert getattr(IndexDataCacheFile.save, "locked", False)  # installed on import of slam_ogm.solvers
    outside = tmp_path / "other-library"
    outside.mkdir()
    saved = []
    warmup._under_lock(lambda *args: saved.append(args))(IndexDataCacheFile(str(outside), "probe", source_stamp=None),
                                                         "key", b"data")
    assert len(saved) == 1 and not list(outside.iterdir())  # saved, with no lock file beside it
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    held = []

    def probe(cache_file, key, data):
        with open(cache_file._index_path + ".lock", "a") as other:  # a second holder is refused meanwhile
            try:
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
                held.append(False)
            except BlockingIOError:
                held.append(True)

    warmup._under_lock(probe)(IndexDataCacheFile(str(tmp_path), "probe", source_stamp=None), "key", b"data")
    assert held == [True]


def test_the_child_finds_this_package_without_shadowing_the_standard_library(monkeypatch):
    """A source tree run in place goes first on the child's PYTHONPATH; an installed package's
    site-packages is not put there (PYTHONPATH comes before the standard library)."""
    import site
    from pathlib import Path

    root = str(Path(warmup.__file__).resolve().parents[2])
    monkeypatch.setenv("PYTHONPATH", "elsewhere")
    monkeypatch.setattr(site, "getsitepackages", lambda: [])
    assert warmup._child_env()["PYTHONPATH"] == os.pathsep.join([root, "elsewhere"])
    monkeypatch.setattr(site, "getsitepackages", lambda: [root])
    assert warmup._child_env()["PYTHONPATH"] == "elsewhere"


def test_the_cache_holds_a_solver_once_compile_kernels_has_finished(monkeypatch, tmp_path):
    """A marker written when every kernel of a job is compiled: a process stopped half-way (a first run's
    Ctrl-C) leaves none, so the next run compiles ahead again."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(warmup, "_COMPILED", set())
    model = SensorModel()
    assert not warmup.cache_holds("ism", "pcsm")

    class Stopped(Exception):
        pass

    def stopped(*args, **kwargs):
        raise Stopped

    with monkeypatch.context() as m:
        from types import SimpleNamespace

        m.setattr(warmup, "get_method", lambda method: SimpleNamespace(solve=stopped, forward_model=False))
        try:
            warmup.compile_kernels("ism", model)
        except Stopped:
            pass
    assert not warmup.cache_holds("ism", "pcsm")
    warmup.compile_kernels("ism", model)
    assert warmup.cache_holds("ism", "pcsm") and not warmup.cache_holds("ism", "beam")
