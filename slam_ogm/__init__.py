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


_use_numba_cache_dir()
