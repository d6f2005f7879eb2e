"""slam_ogm: occupancy grid mapping with forward-sensor-model factor graphs.

Data flows one way: datasets -> scans -> ray tracing -> factor graph -> solvers -> map outputs.
"""

__version__ = "0.1.0"


def _numba_cache_dir() -> str:
    """Where numba caches this package's compiled kernels: one folder per version of its sources.

    numba keys a cached kernel by its own file's time stamp only, so a kernel that inlines a
    function from another module (every solver inlines model/factors.py) would keep running the old
    code after that module changed. Keying the folder by a hash of every source file here makes
    a changed package compile afresh, and lets identical sources (a fresh clone of the same
    commit) share one cache. Under NUMBA_CACHE_DIR when that is set, else the user's cache folder.
    """
    import hashlib
    import os
    from pathlib import Path

    root = Path(__file__).resolve().parent
    digest = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    leaf = f"{__version__}-{digest.hexdigest()[:12]}"
    base = os.environ.get("NUMBA_CACHE_DIR", "")
    if base.rstrip(os.sep).endswith(leaf):  # set by a parent process of this same package
        return base
    if not base:
        home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        base = os.path.join(home, "slam_ogm", "numba")
    return os.path.join(base, leaf)


def _use_numba_cache_dir() -> None:
    import os
    import sys

    try:
        folder = _numba_cache_dir()
    except OSError:  # an unreadable source tree: leave numba's default
        return
    if "numba" in sys.modules:
        sys.modules["numba"].config.CACHE_DIR = folder
    os.environ["NUMBA_CACHE_DIR"] = folder


def _idle_threads_sleep() -> None:
    """Numba's OpenMP threads sleep when they run out of work instead of spinning.

    GNU OpenMP's default keeps an idle thread spinning for ~300,000 turns after every parallel region
    (1-5 ms of CPU each on the project's 2-core machine), and the kernels here are many short regions
    with serial numpy between them: at the 5-minute cave's loop closure (36 % of the scans re-traced) the
    update cost 0.92-1.07 CPU s spinning against 0.54 with the threads asleep, its solve 0.51-0.58 against
    0.25, the map bit for bit the same; the cold rebuild 3.2-3.5 against 2.6. CPU the spinning burnt was
    taken from whatever else the machine runs. A waking thread costs tens of microseconds a region. Set
    before numba loads libgomp (its first parallel kernel); an OMP_WAIT_POLICY of the user's stands."""
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


_use_numba_cache_dir()
_idle_threads_sleep()
