"""Typed configuration of the mapping stage (the CLI's options map onto these fields)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .grid import DEFAULT_MAX_CELLS
from .models import SensorModel


@dataclass
class MappingConfig:
    resolution: float = 0.05            # metres per cell
    margin: float = 1.0                 # metres of grid around the data
    usable_range: float | None = None   # free space is traced this far; None: scans.default_usable_range()
    max_cells: int = DEFAULT_MAX_CELLS  # refuse bigger grids
    method: str = "ism"
    model: SensorModel = field(default_factory=SensorModel)
    max_iters: int | None = None        # None: the solver's own default
    max_seconds: float = 60.0
    seed: int = 0
    gap_tol: float = 0.0
    options: dict = field(default_factory=dict)  # solver-specific keyword options

    def usable_range_for(self, scans) -> float:
        """The usable range for `scans`: the option, else the sensor's reach in these scans
        (LaserScans.default_usable_range: 1.25 x the range of 99.9 % of the hits, at most max_range)."""
        return float(self.usable_range) if self.usable_range is not None else scans.default_usable_range()
