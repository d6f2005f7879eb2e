"""Typed configuration of the mapping stage (the CLI's options map onto these fields)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .grid import DEFAULT_MAX_CELLS
from .models import SensorModel


@dataclass
class MappingConfig:
    resolution: float = 0.05            # metres per cell
    margin: float = 1.0                 # metres of grid around the data
    usable_range: float | None = None   # free space is traced this far for no-return beams (default max range)
    max_cells: int = DEFAULT_MAX_CELLS  # refuse bigger grids
    min_chord: float = 0.5              # skip ray-cell crossings shorter than this many cells (not the end cell)
    method: str = "ism"
    model: SensorModel = field(default_factory=SensorModel)
    max_iters: int | None = None        # None: the solver's own default
    max_seconds: float = 60.0
    seed: int = 0
    gap_tol: float = 0.0
    fill_shadows: bool = True           # ties of cells no ray can see go to occupied (factors.fill_shadows)
    options: dict = field(default_factory=dict)  # solver-specific keyword options
