"""`slam-ogm warmup`: numba's kernels of a first map compiled into its cache once, after an install.

numba compiles a kernel on its first call and caches it on disk (`slam_ogm._numba_cache_dir`, one folder per
version of the sources). A first `slam-ogm map` after an install or an upgrade compiles about 25 CPU s of
kernels, two to three times the wall of a warm map of a 1.7 M-ray log, and no ahead-of-time option of numba
ships machine code that a wheel could carry to every CPU (`numba.pycc` is deprecated and needs a C compiler
at install time). So the cache is filled on the user's machine, once: this maps a small simulated log of the
built-in world with each method asked for, in a child process as a user's first map would run (its own
compile-ahead child included), and the first real map then runs at a warm map's speed.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from ..core.errors import UserError
from ..io.carmen.writer import write_carmen
from ..sim.simulator import LaserConfig, simulate
from ..solvers import DEFAULT_METHOD, get_method
from ..solvers.warmup import compile_map_tail

# the log mapped: long and wide enough that the default's model choice, calibration and solver all run as on
# a real log (the kernels that only large graphs run are compiled on tiny ones by solvers.warmup)
WARMUP_LOG = {"world": "cave", "seconds": 30.0, "beams": 361, "seed": 0}


def warm_up(methods: tuple[str, ...] = (DEFAULT_METHOD,), progress: bool = True) -> dict:
    """Map the warm-up log with each of `methods` in a child process; returns each map's wall and CPU seconds
    and the cache folder filled. A method numba's cache already holds costs a few seconds."""
    for method in methods:
        get_method(method)  # an unknown name is a UserError before anything runs
    out = {"cache": os.environ.get("NUMBA_CACHE_DIR", ""), "methods": {}}
    with tempfile.TemporaryDirectory(prefix="slam_ogm_warmup_") as folder:
        log = Path(folder) / "warmup.log.gz"
        scans = simulate(WARMUP_LOG["world"], seconds=WARMUP_LOG["seconds"], seed=WARMUP_LOG["seed"],
                         laser=LaserConfig(n_beams=WARMUP_LOG["beams"]), progress=False)
        write_carmen(log, scans)
        for method in tqdm(methods, desc="compiling", unit="method", disable=not progress):
            out["methods"][method] = _map_once(log, method, Path(folder) / method)
    # what only a large log's map runs (the parallel ray walk): a small map's compile-ahead child, stopped when
    # the map is done, may not have reached it
    start = time.process_time()
    compile_map_tail()
    out["map_tail_cpu_seconds"] = time.process_time() - start
    return out


def run_slam_ogm(*args: str, env: dict | None = None) -> tuple[subprocess.CompletedProcess, float, float]:
    """`slam-ogm ARGS` in a child process (its output captured): (the finished process, its wall and CPU seconds)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "slam_ogm", *args], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return done, wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _map_once(log: Path, method: str, prefix: Path) -> dict:
    done, wall, cpu = run_slam_ogm("map", str(log), "--poses", "log", "--method", method, "--out", str(prefix))
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise UserError(f"warm-up map with {method} failed ({done.returncode}): {last}")
    return {"wall_seconds": wall, "cpu_seconds": cpu}
