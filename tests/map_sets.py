"""Map sets under stress, for tests/test_atomic.py and scripts/dev/stress_map_sets.py.

`set_state` tells which save a map's four files come from by their contents alone (image
sizes, YAML resolution, NPZ shape), independently of the generation ids under test.
"""

from __future__ import annotations

import fcntl
import multiprocessing
import os
import signal
import tempfile
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.io import atomic
from slam_ogm.maps import files as mapio

# Two saves that differ in every file: other size, other resolution.
GRIDS = {"a": GridSpec(origin=(0.0, 0.0), resolution=0.1, shape=(60, 90)),
         "b": GridSpec(origin=(0.0, 0.0), resolution=0.2, shape=(71, 53))}


def map_arrays(grid: GridSpec, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.random(grid.shape) < 0.3).astype(np.uint8), rng.random(grid.shape) < 0.8


def save(prefix: Path, which: str) -> dict[str, Path]:
    grid = GRIDS[which]
    return mapio.save_map(prefix, grid, *map_arrays(grid), png_scale=1)


def set_state(prefix: Path) -> str:
    """'a' or 'b' when all four files are that save's, 'none' when there are none, else 'mixed: ...'."""
    paths = {k: prefix.with_name(prefix.name + "." + k) for k in ("pgm", "yaml", "png", "npz")}
    if not any(p.exists() for p in paths.values()):
        return "none"
    seen = {}
    for kind, path in paths.items():
        if not path.exists():
            seen[kind] = "missing"
        elif kind == "pgm":
            image, _ = mapio.read_pgm(path)
            seen[kind] = _which(shape=image.shape)
        elif kind == "png":
            with Image.open(path) as im:
                seen[kind] = _which(shape=im.size[::-1])
        elif kind == "npz":
            with np.load(path) as z:
                seen[kind] = _which(shape=tuple(z["shape"]))
        else:
            seen[kind] = _which(resolution=mapio.read_map_yaml(path).resolution)
    kinds = set(seen.values())
    if len(kinds) == 1 and kinds <= set(GRIDS):
        return kinds.pop()
    return "mixed: " + ", ".join(f"{k} {v}" for k, v in seen.items())


def _which(shape=None, resolution=None) -> str:
    for name, grid in GRIDS.items():
        if shape is not None and tuple(shape) == grid.shape or resolution is not None and resolution == grid.resolution:
            return name
    return "other"


def consistent(prefix: Path) -> bool:
    """Whether any map's four files agree (image sizes, NPZ shape, YAML vs NPZ grid), ids aside."""
    image, _ = mapio.read_pgm(prefix.with_name(prefix.name + ".pgm"))
    meta = mapio.read_map_yaml(prefix.with_name(prefix.name + ".yaml"))
    with Image.open(prefix.with_name(prefix.name + ".png")) as im:
        width, height = im.size
    with np.load(prefix.with_name(prefix.name + ".npz")) as z:
        shape, resolution, origin = tuple(z["shape"]), float(z["resolution"]), tuple(z["origin"])
    scale = width // image.shape[1]
    return (image.shape == shape and (height, width) == (scale * shape[0], scale * shape[1])
            and meta.resolution == resolution and meta.origin[:2] == origin)


def leftovers(folder: Path) -> list[str]:
    """Temp and backup files in `folder` (the lock file is meant to stay)."""
    return sorted(p.name for p in folder.iterdir() if p.name.endswith((".tmp", ".bak")))


# Every system call a save makes through these names is a step where a signal can land.
STEPS = [(os, "replace"), (os, "link"), (os, "fsync"), (os, "unlink"), (os, "listdir"), (os, "open"),
         (os, "fchmod"), (fcntl, "flock"), (tempfile, "mkstemp")]


@contextmanager
def signal_at_step(k: int, signum: int):
    """Send `signum` to this process just before the k-th step of the block (k = 0: never); yields
    a list whose length is the number of steps taken."""
    steps: list[str] = []
    saved = [(module, name, getattr(module, name)) for module, name in STEPS]

    def wrap(real, name):
        def step(*args, **kwargs):
            steps.append(name)
            if len(steps) == k:
                os.kill(os.getpid(), signum)
            return real(*args, **kwargs)
        return step

    for module, name, real in saved:
        setattr(module, name, wrap(real, name))
    try:
        yield steps
    finally:
        for module, name, real in saved:
            setattr(module, name, real)


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler, as a terminal's job has it: a job started in the background by a
    non-interactive shell (nohup ... &) inherits SIGINT ignored, and Python then installs none."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def signal_sweep(folder: Path, signum: int) -> Counter:
    """Over an existing map 'a', save map 'b' with `signum` sent at step k, for every step k of the save.

    Returns how often the set ended as the old one ('a'), the new one ('b') or anything else
    (mixed, temp files left, or an interrupt that reported the wrong thing). A handler that
    raises must be installed for `signum` (SIGINT has Python's; the CLI's for SIGTERM).
    """
    save(folder / "count", "a")
    with signal_at_step(0, signum) as steps:  # over an old set, as below: backups are steps too
        save(folder / "count", "b")
    outcomes: Counter = Counter()
    for k in range(1, len(steps) + 1):
        sub = folder / f"k{k}"
        sub.mkdir()
        prefix = sub / "m"
        save(prefix, "a")
        raised = None
        try:
            with signal_at_step(k, signum):
                save(prefix, "b")
        except KeyboardInterrupt as exc:
            raised = exc
        state = set_state(prefix)
        expected = "b" if raised is None or atomic.published(raised) else "a"
        if raised is None:
            state += " (no interrupt raised)"
        elif state == "b" and expected == "a":
            state += " (published, but the interrupt did not say so)"
        try:
            mapio.load_map(prefix.with_name("m.yaml"))
        except UserError as exc:
            state += f" (load_map: {exc})"
        left = leftovers(sub)
        outcomes[state + (f" with leftovers {left}" if left else "")] += 1
    return outcomes


def _writer(prefix: str, which: str, barrier, rounds: int, done, slow: float) -> None:
    if slow:  # random waits before renames: unserialised commits would interleave in any order
        import random
        import time
        real = os.replace
        rng = random.Random(os.getpid())

        def replace(src, dst):
            time.sleep(rng.uniform(0, slow))
            real(src, dst)
        os.replace = replace
    for _ in range(rounds):
        barrier.wait()
        save(Path(prefix), which)
        done.wait()


def race_two_writers(folder: Path, rounds: int, slow: float = 0.0) -> Counter:
    """Two processes save maps 'a' and 'b' to one prefix at the same moment, `rounds` times
    (with up to `slow` seconds of sleep before each rename, to make interleaved commits likely).

    Returns how often the set ended as 'a', as 'b', or mixed (or with temp files left).
    """
    ctx = multiprocessing.get_context("fork")
    prefix = folder / "m"
    start, done = ctx.Barrier(3), ctx.Barrier(3)  # the parent looks at the set between the two
    procs = [ctx.Process(target=_writer, args=(str(prefix), w, start, rounds, done, slow)) for w in GRIDS]
    for p in procs:
        p.start()
    outcomes: Counter = Counter()
    try:
        for _ in range(rounds):
            start.wait(timeout=120)
            done.wait(timeout=120)
            state = set_state(prefix)
            left = leftovers(folder)
            outcomes[state if not left else f"{state} with leftovers {left}"] += 1
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                os.kill(p.pid, signal.SIGKILL)
    return outcomes
