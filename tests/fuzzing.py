"""Seeded fuzzing of every reader of user files: CARMEN logs, trajectories, map YAML/PGM/PNG/NPZ.

Each case takes a valid file, mangles it (hostile numbers, cut or flipped bytes, lost,
doubled or shuffled lines and fields, gzip members split, cut or damaged) and feeds it to
the reader and the stage after it (grid sizing and ray tracing for logs). The outcome is
"ok", "user_error" (one line), or a failure: "user_error_multiline", "warning:<Category>"
(e.g. a numpy RuntimeWarning), "exception:<Type>", "hang". Case i of seed s is always the
same case, so `run_cases(s, [i])` replays a failure. Used by tests/test_fuzz.py (short, CI)
and scripts/dev/fuzz.py (>= 10,000 cases).
"""

from __future__ import annotations

import gzip
import logging
import math
import signal
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam_ogm.core.errors import UserError
from slam_ogm.core.grid import GridSpec
from slam_ogm.core.scans import LaserScans
from slam_ogm.graph.tracing import trace_rays
from slam_ogm.io.carmen.reader import read_carmen
from slam_ogm.io.carmen.writer import write_carmen
from slam_ogm.io.trajectory import read_trajectory
from slam_ogm.maps.files import grid_from_yaml, load_map, load_map_npz, save_map

KINDS = ("log", "trajectory", "map")
CASE_SECONDS = 10.0  # a case slower than this is a hang

HOSTILE_NUMBERS = ["1e308", "-1e308", "1.7976931348623157e308", "1e309", "-1e999", "1e-320", "-1e-320", "5e-324",
                   "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "0", "-0", "0.0", "1e38", "3.5e38", "-3.5e38",
                   "1e16", "-1", "-1e7", "1e7", "1.00000001e7", "4294967296", "-2147483649", "9" * 400,
                   "0." + "0" * 400 + "1", "1e160", "-1e160", "6.283185307179586", "1e-30", "12.5", "+3", ".5",
                   "5.", "0x10", "1_0", "1e", "e5", "-", ".", "", "abc", "1,5", "١٢", "\t", "1e5" * 3, "--1"]
RANDOM_BYTES = [b"\x00", b"\xff", b"\r", b"\n", b" ", b"#", b"\x1f\x8b", b"\xe2\x80\xa8", b"\x0b", b"\x85", b"\t"]


@dataclass
class Report:
    """Counts by outcome, and the first few cases of each failure for replay."""

    counts: Counter = field(default_factory=Counter)
    by_kind: dict = field(default_factory=dict)
    examples: dict = field(default_factory=dict)

    @property
    def n_cases(self) -> int:
        return sum(self.counts.values())

    @property
    def failures(self) -> dict:
        return {k: v for k, v in self.counts.items() if k not in ("ok", "user_error")}

    def add(self, kind: str, index: int, outcome: str, detail: str) -> None:
        self.counts[outcome] += 1
        self.by_kind.setdefault(kind, Counter())[outcome] += 1
        if outcome not in ("ok", "user_error"):
            self.examples.setdefault(outcome, [])
            if len(self.examples[outcome]) < 5:
                self.examples[outcome].append((kind, index, detail))


# --------------------------------------------------------------------------- valid files to start from

def _base_scans(rng: np.random.Generator) -> LaserScans:
    n, k = int(rng.integers(3, 9)), int(rng.choice([1, 2, 19, 60, 181]))
    poses = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-3, 3, n)])
    ranges = rng.uniform(0.2, 7.5, (n, k))
    ranges[rng.random((n, k)) < 0.1] = 8.0
    angles = np.linspace(-np.pi / 2, np.pi / 2, k) if k > 1 else np.zeros(1)
    return LaserScans(poses=poses, ranges=ranges, angles=angles, max_range=8.0,
                      timestamps=np.cumsum(rng.uniform(0.05, 0.2, n)), truth=poses if rng.random() < 0.3 else None)


def _new_style_log(rng: np.random.Generator) -> str:
    """ROBOTLASER1 or RAWLASER1 + ODOM lines (FLASER comes from write_carmen)."""
    lines = ["# hand-written", "PARAM robot_front_laser_max 8.0", "PARAM laser_front_laser_max_range 8.0"]
    robot = rng.random() < 0.5
    for t in range(int(rng.integers(2, 7))):
        n = int(rng.integers(1, 40))
        ranges = " ".join(f"{v:.2f}" for v in rng.uniform(0.2, 8.0, n))
        head = f"0 {-math.pi / 2:.4f} {math.pi:.4f} {math.pi / max(n - 1, 1):.6f} 8.0 0.01 0 {n} {ranges} 0"
        lines.append(f"ODOM {0.1 * t:.2f} 0.0 {0.05 * t:.3f} 0 0 0 {t}.0 host {t}.0")
        if robot:
            lines.append(f"ROBOTLASER1 {head} {0.1 * t:.2f} 0.1 {0.05 * t:.3f} {0.1 * t:.2f} 0 {0.05 * t:.3f} "
                         f"0 0 0.5 0.3 1.0 {t}.5 host {t}.5")
        else:
            lines.append(f"RAWLASER1 {head} {t}.5 host {t}.5")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- mangling

def _mangle_text(text: str, rng: np.random.Generator, n_ops: int) -> str:
    lines = text.split("\n")
    for _ in range(n_ops):
        op = int(rng.integers(0, 10))
        i = int(rng.integers(0, len(lines))) if lines else 0
        if not lines:
            lines = [str(rng.choice(HOSTILE_NUMBERS))]
            continue
        fields = lines[i].split(" ")
        j = int(rng.integers(0, len(fields)))
        if op <= 2:  # a hostile number where a field was (the most telling mutation: do it often)
            fields[j] = str(rng.choice(HOSTILE_NUMBERS))
        elif op == 9:  # ... or among a line's last fields: poses, odometry, timestamps
            fields[max(0, len(fields) - int(rng.integers(1, 11)))] = str(rng.choice(HOSTILE_NUMBERS))
        elif op == 3:
            del fields[j]
        elif op == 4:
            fields.insert(j, fields[j] if rng.random() < 0.5 else str(rng.choice(HOSTILE_NUMBERS)))
        elif op == 5:
            if rng.random() < 0.5:
                del lines[i]
                continue
            lines.insert(i, lines[i])
        elif op == 6:
            k = int(rng.integers(0, len(lines)))
            lines[i], lines[k] = lines[k], lines[i]
            continue
        elif op == 7 and fields[j].lstrip("-").isdigit():  # counts off by a little or a lot
            fields[j] = str(int(fields[j]) + int(rng.choice([-2, -1, 1, 2, 10 ** 6, -10 ** 6])))
        else:
            fields[j] = fields[j][: int(rng.integers(0, len(fields[j]) + 1))]
        lines[i] = " ".join(fields)
    return "\n".join(lines)


def _mangle_bytes(data: bytes, rng: np.random.Generator, n_ops: int) -> bytes:
    buf = bytearray(data)
    for _ in range(n_ops):
        op = int(rng.integers(0, 4))
        i = int(rng.integers(0, len(buf) + 1))
        if op == 0 and buf:
            buf[min(i, len(buf) - 1)] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:
            buf[i:i] = RANDOM_BYTES[int(rng.integers(0, len(RANDOM_BYTES)))]
        elif op == 2:
            del buf[i:i + int(rng.integers(1, 16))]
        else:
            del buf[i:]
    return bytes(buf)


def _wrap(data: bytes, rng: np.random.Generator) -> bytes:
    """Plain, gzip, several members, or a cut / damaged gzip stream."""
    choice = rng.random()
    if choice < 0.5 or not data:
        return data
    if choice < 0.65:
        return gzip.compress(data, mtime=0)
    if choice < 0.8:
        cuts = sorted(int(c) for c in rng.integers(0, len(data), int(rng.integers(1, 4))))
        pieces = [data[a:b] for a, b in zip([0] + cuts, cuts + [len(data)])]
        return b"".join(gzip.compress(p, mtime=0) for p in pieces)
    packed = gzip.compress(data, mtime=0)
    return packed[: int(rng.integers(2, len(packed)))] if choice < 0.9 else _mangle_bytes(packed, rng, 2)


# --------------------------------------------------------------------------- one case per kind

def _log_case(rng: np.random.Generator, folder: Path) -> None:
    path = folder / "case.log"
    if rng.random() < 0.6:
        write_carmen(path, _base_scans(rng))
        text = path.read_text()
    else:
        text = _new_style_log(rng)
    data = _mangle_text(text, rng, int(rng.integers(0, 6))).encode("latin-1", errors="replace")
    if rng.random() < 0.3:
        data = _mangle_bytes(data, rng, int(rng.integers(1, 4)))
    path.write_bytes(_wrap(data, rng))
    options = {}
    if rng.random() < 0.2:
        options["max_range"] = float(rng.choice([0.5, 5.0, 8.0, 30.0]))
    if rng.random() < 0.2:
        options["laser_offset"] = float(rng.choice([0.0, 0.2, -1.5]))
    log = read_carmen(path, strict=bool(rng.random() < 0.3), progress=False, **options)
    grid = GridSpec.from_scans(log.scans, resolution=float(rng.choice([0.05, 0.2, 1.0])), max_cells=400_000)
    trace_rays(log.scans, grid)


def _trajectory_case(rng: np.random.Generator, folder: Path) -> None:
    n = int(rng.integers(1, 8))
    ncol = int(rng.choice([3, 4, 8]))
    rows = rng.uniform(-10, 10, (n, ncol))
    text = "# t x y ...\n" + "\n".join(" ".join(f"{v:.6g}" for v in row) for row in rows) + "\n"
    text = _mangle_text(text, rng, int(rng.integers(0, 5)))
    data = text.encode("utf-8", errors="replace")
    if rng.random() < 0.2:
        data = _mangle_bytes(data, rng, int(rng.integers(1, 3)))
    path = folder / "case.txt"
    path.write_bytes(data)
    poses, _ = read_trajectory(path, n_scans=n if rng.random() < 0.5 else None)
    GridSpec.from_bounds(*poses[:, 0:2].min(axis=0), *poses[:, 0:2].max(axis=0), 0.1, max_cells=400_000)


def _map_case(rng: np.random.Generator, folder: Path) -> None:
    shape = (int(rng.integers(1, 12)), int(rng.integers(1, 12)))
    grid = GridSpec(origin=(float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5))),
                    resolution=float(rng.choice([0.05, 0.1, 1.0])), shape=shape)
    labels = (rng.random(shape) < 0.3).astype(np.uint8)
    paths = save_map(folder / "case", grid, labels, rng.random(shape) < 0.8, png_scale=1)
    target = str(rng.choice(["yaml", "yaml", "pgm", "pgm", "png", "npz"]))
    raw = paths[target].read_bytes()
    if target == "yaml":
        raw = _mangle_text(raw.decode(), rng, int(rng.integers(1, 5))).encode("utf-8", errors="replace")
    elif target == "pgm" and rng.random() < 0.5:  # the header is where the numbers are
        end = raw.index(b"255\n") + 4
        raw = _mangle_text(raw[:end].decode("latin-1"), rng, int(rng.integers(1, 4))).encode("latin-1", "replace") \
            + raw[end:]
    if target != "yaml" or rng.random() < 0.3:
        raw = _mangle_bytes(raw, rng, int(rng.integers(1, 4)))
    paths[target].write_bytes(raw)
    if rng.random() < 0.5:
        load_map(paths["yaml"])
    else:
        grid_from_yaml(paths["yaml"])
    load_map_npz(paths["npz"])


_CASES = {"log": _log_case, "trajectory": _trajectory_case, "map": _map_case}


# --------------------------------------------------------------------------- running

class _Hang(BaseException):
    pass


def _alarm(_signum, _frame):
    raise _Hang()


def run_case(seed: int, index: int, folder: Path) -> tuple[str, str, str]:
    """(kind, outcome, detail) of case `index` of `seed`."""
    rng = np.random.default_rng([seed, index])
    kind = KINDS[index % len(KINDS)]
    for p in folder.iterdir():
        p.unlink()
    outcome, detail = "ok", ""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        signal.setitimer(signal.ITIMER_REAL, CASE_SECONDS)
        try:
            _CASES[kind](rng, folder)
        except UserError as exc:
            text = str(exc)
            outcome = "user_error" if text and "\n" not in text else "user_error_multiline"
            detail = text
        except _Hang:
            outcome = "hang"
        except Exception as exc:  # anything else is a bug
            outcome, detail = f"exception:{type(exc).__name__}", traceback.format_exc(limit=-3)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
    if outcome in ("ok", "user_error") and caught:
        w = caught[0]
        outcome, detail = f"warning:{w.category.__name__}", f"{w.filename}:{w.lineno}: {w.message}"
    return kind, outcome, detail


def run_cases(seed: int, indices, folder: Path, progress=None) -> Report:
    """Run the cases; logging is silenced (skipped-line warnings are expected), SIGALRM spots hangs."""
    report = Report()
    folder.mkdir(parents=True, exist_ok=True)
    previous = signal.signal(signal.SIGALRM, _alarm)
    logging.disable(logging.CRITICAL)
    try:
        for i in indices:
            kind, outcome, detail = run_case(seed, i, folder)
            report.add(kind, i, outcome, detail)
            if progress is not None:
                progress(report)
    finally:
        logging.disable(logging.NOTSET)
        signal.signal(signal.SIGALRM, previous)
    return report
