"""Sensible bounds on every number a user can give (options, log fields, trajectories, map files).

A number outside these bounds is surely a mistake (a 1e300 m cell, a pose 1e308 m away, a
GSM sigma of inf) and would otherwise overflow inside numpy, print RuntimeWarnings or build
a nonsense map. Readers and the CLI check values against these bounds *before* any numpy
arithmetic, and say in one line which value, from where, and what range is allowed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import UserError


@dataclass(frozen=True)
class Bounds:
    """lo <= value <= hi (lo excluded when `lo_open`), with a unit for messages and --help."""

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False
    integer: bool = False

    def describe(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        if self.lo_open and self.lo == 0:
            return f"positive, at most {_num(self.hi)}{unit}"
        if self.lo == -self.hi:
            return f"between -{_num(self.hi)} and {_num(self.hi)}{unit}"
        return f"{_num(self.lo)} to {_num(self.hi)}{unit}"

    def problem(self, value) -> str | None:
        """None if `value` is allowed, else why not (e.g. 'must be positive, got 0')."""
        if isinstance(value, (np.integer, np.floating)):
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"must be a number, got {value!r}"
        if isinstance(value, float) and math.isnan(value):
            return "must be a number, got nan"
        if self.integer and isinstance(value, float) and not value.is_integer():
            return f"must be a whole number, got {_num(value)}"
        # int and float compare exactly in Python, so a 400-digit integer cannot overflow here.
        if value <= 0 and (self.lo > 0 or self.lo_open and self.lo == 0):
            return f"must be positive, got {_num(value)}"
        if value < self.lo or (self.lo_open and value == self.lo) or value > self.hi:
            return f"must be {self.describe()}, got {_num(value)}"
        return None

    def check(self, value: float, what: str) -> float:
        """`value` if allowed, else UserError '<what> must be ..., got ...'."""
        why = self.problem(value)
        if why is not None:
            raise UserError(f"{what} {why}")
        return value


def _num(value) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value) if abs(value) < 10 ** 15 else f"{value:.3e}" if abs(value) < 10 ** 300 else \
            f"an integer of {len(str(abs(value)))} digits"
    return f"{float(value):g}"


# World geometry (metres). 10,000 km covers any robot log; beyond it float64 loses the centimetre.
COORDINATE = Bounds(-1e7, 1e7, "m")
# Headings may be unwrapped over a long run, but not past where cos/sin lose all precision.
HEADING = Bounds(-1e6, 1e6, "rad")
# Timestamps: seconds (or milliseconds) since any epoch; differences must not overflow.
TIMESTAMP = Bounds(-1e15, 1e15, "s")

RESOLUTION = Bounds(1e-4, 100.0, "m")           # 0.1 mm to 100 m cells
MARGIN = Bounds(0.0, 1000.0, "m")
RANGE = Bounds(0.01, 1e4, "m", lo_open=False)   # max range, usable range: 1 cm to 10 km
SIGMA = Bounds(1e-4, 100.0, "m")                # GSM range noise
NOISE = Bounds(0.0, 100.0, "m")                 # simulated range noise
NOISE_FRACTION = Bounds(0.0, 0.999)                # multiplicative range noise (a fraction of the range)
MIN_CHORD = Bounds(0.0, 1.5, "cells")            # a ray's chord through a cell is at most sqrt(2) cells
BEAMS = Bounds(1, 100_000, integer=True)         # beams per simulated scan
ROUNDS = Bounds(1, 100, integer=True)            # calibration rounds
WORLD_SIZE = Bounds(0.1, 1e5, "m")              # simulated world side
LASER_OFFSET = Bounds(-100.0, 100.0, "m")       # laser mounted on the robot
ANGLE = Bounds(-4 * math.pi, 4 * math.pi, "rad")            # a beam's start angle, a mounting angle
BEAM_STEP = Bounds(-2 * math.pi, 2 * math.pi, "rad")        # angular resolution between beams
CPU_SECONDS = Bounds(0.0, 1e7, "s", lo_open=True)           # solver budgets
SIM_SECONDS = Bounds(0.0, 1e5, "s", lo_open=True)           # simulated time
ITERATIONS = Bounds(1, 10 ** 9, integer=True)
WORKERS = Bounds(1, 1024, integer=True)         # worker processes of map --workers
GAP = Bounds(0.0, 1.0)                          # relative duality gap
MAX_CELLS = Bounds(1, 2 ** 31 - 1, "cells", integer=True)   # cell indices are int32
SEED = Bounds(0, 2 ** 32 - 1, integer=True)     # numba's np.random.seed takes 32 bits
REPEATS = Bounds(1, 10_000, integer=True)
IMAGE_SIDE = Bounds(1, 1_000_000, "px", integer=True)       # one side of a map image
