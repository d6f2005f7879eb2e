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

    GNU OpenMP's default keeps an idle thread spinning after every parallel region (up to ~9 ms of CPU on
    the project's 2-core machine), and the kernels here are many short regions with serial numpy between
    them. What the spinning burns grows with the machine's load, as the serial steps stretch while the
    spinner waits: at the 5-minute cave's loop closure (36 % of the scans re-traced), at load 2-3 from
    another user's jobs, the update cost 0.92-1.07 CPU s spinning, its solve 0.47-0.58, against 0.54-0.84
    and 0.25-0.40 asleep; on an idle machine 0.68-0.74 against 0.61-0.71, within the runs' noise. The map is
    the same bit for bit. A waking thread costs tens of microseconds a region (a cold BP solve of 40 M edges
    took no longer). Set before numba loads libgomp (its first parallel kernel); an OMP_WAIT_POLICY of the
    user's stands."""
    import os

    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


_use_numba_cache_dir()
_idle_threads_sleep()
