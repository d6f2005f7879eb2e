"""Typed configuration of the mapping stage, and the one home of its defaults.

`MappingConfig()` is what `slam-ogm map` makes without options: the registry's default method with
the beam model fitted to the log first (`calibrate`), DEFAULT_RESOLUTION cells, and so on. The CLI
shows these values in --help and overrides the fields it is given (app/options.py, app/configure.py);
a map's record holds its whole MappingConfig (mapping/record.py), which `--config` reads back.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

from ..core.errors import UserError
from ..core.grid import DEFAULT_MAX_CELLS
from ..model.sensor import SensorModel
from ..solvers import DEFAULT_METHOD, get_method
from ..solvers.base import Options, Stop

DEFAULT_RESOLUTION = 0.05  # metres per cell
# The forward model without --model: the beam mixture, fitted to each log before it is mapped
# (MappingConfig.calibrate), with the hit shape and widths of `SensorModel`'s defaults.
DEFAULT_MODEL = SensorModel(kind="beam")


@dataclass
class MappingConfig:
    resolution: float = DEFAULT_RESOLUTION  # metres per cell
    margin: float = 1.0                 # metres of grid around the data
    usable_range: float | None = None   # free space is traced this far; None: scans.default_usable_range()
    max_cells: int = DEFAULT_MAX_CELLS  # refuse bigger grids
    min_chord: float = 0.5              # skip ray-cell crossings shorter than this many cells (not the end cell)
    method: str = DEFAULT_METHOD
    model: SensorModel = DEFAULT_MODEL  # frozen, so one instance can be every config's default
    # fit the beam model to the scans before mapping (see `calibrates`); a run that fitted it records
    # the fitted model with calibrate False (`with_fitted_model`), so its record maps with that model again
    calibrate: bool = True
    # with calibrate: the forward model is chosen per log among the candidates of mapping/selection.py by
    # how well each one's map predicts held-out scans; False keeps `model`'s kind and hit shape (--model,
    # --hit-shape force a choice)
    choose_model: bool = True
    max_iters: int | None = None        # None: the solver's own default (Options.default_iters)
    max_seconds: float = 60.0           # wall-clock seconds of the solve (solvers.base.Stop)
    seed: int = 0                       # goes to the solvers that take one (mh, bp), and is recorded
    gap_tol: float = 0.0                # methods with a bound only (dd, srmp)
    converge_tol: float | None = None   # see solvers.base.Stop; None: the method's own default
    converge_window: int | None = None
    fill_shadows: bool = True           # ties of cells no ray can see go to occupied (solvers.shadows.fill_shadows)
    options: dict = field(default_factory=dict)  # the method's options that differ from its defaults
    # what the run's calibration found (each candidate's held-out scores, the one chosen, the scale of
    # BP's beliefs as probabilities): a record of the fit; only its belief_scale_per_ray is read, for the
    # map's probabilities (mapping/probability.py), never for its labels
    calibration: dict = field(default_factory=dict)

    def calibrates(self) -> bool:
        """Whether a run of this config fits its model to the scans first: asked to, with the beam model,
        for a method that minimises the forward model's energy (the ISM reads no model)."""
        return self.calibrate and self.model.kind == "beam" and get_method(self.method).forward_model

    def with_fitted_model(self, model: SensorModel, calibration: dict | None = None) -> MappingConfig:
        """This config mapping with `model`, fitted to the scans (`calibration`: what the fit found, for
        the record): nothing left to calibrate."""
        return replace(self, model=model, calibrate=False, calibration=dict(calibration or {}))

    def stop(self) -> Stop:
        """The solver's stop rule."""
        return Stop(max_iters=self.max_iters, max_seconds=self.max_seconds, gap_tol=self.gap_tol,
                    converge_tol=self.converge_tol, converge_window=self.converge_window)

    def solver_options(self) -> Options:
        """The method's options dataclass: defaults, those the model calls for (`model_defaults`),
        the seed where it takes one, then `options`. What runs is what a map's record says."""
        return get_method(self.method).options({**model_defaults(self.method, self.model, self.options),
                                                **self.options}, seed=self.seed)

    def to_dict(self) -> dict:
        """Everything, JSON-ready: the model as its fields, the options and the convergence rule resolved."""
        d = asdict(self)
        d["model"] = asdict(self.model)
        options = self.solver_options()
        d["options"] = options.to_dict()
        d["converge_tol"], d["converge_window"] = self.stop().converge_for(options)  # what ran
        return d

    @classmethod
    def from_dict(cls, d: dict) -> MappingConfig:
        """Inverse of `to_dict` (unknown keys are an error, missing ones take the defaults)."""
        return cls().updated(d)

    def updated(self, d: dict) -> MappingConfig:
        """This config with the fields `d` holds, written as `to_dict` writes them (the model as its
        fields, null for an infinite time budget); an unknown field is a UserError."""
        names = {f.name for f in fields(self)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise UserError(f"mapping config: unknown field {unknown[0]!r}")
        d = dict(d)
        for key in ("max_seconds",):  # JSON has no inf: jsonable wrote null
            if key in d and d[key] is None:
                d[key] = math.inf
        if isinstance(d.get("model"), dict):
            try:
                d["model"] = SensorModel(**d["model"])
            except TypeError as e:  # an unknown or missing model field
                raise UserError(f"mapping config: bad model: {e}") from None
        for key in ("options", "calibration"):
            if key in d:
                d[key] = dict(d[key] or {})
        return replace(self, **d)

    def usable_range_for(self, scans) -> float:
        """The usable range for `scans`: the option, else the sensor's reach in these scans
        (LaserScans.default_usable_range: 1.25 x the range of 99.9 % of the hits, at most max_range)."""
        return float(self.usable_range) if self.usable_range is not None else scans.default_usable_range()


def model_defaults(method: str, model, options: dict) -> dict:
    """Solver options that depend on the model's energy scale: the method's `beam_defaults` under the beam
    model (a step size or warm start the user chose stays), none under PCSM and GSM."""
    return get_method(method).beam_defaults(options) if model.kind == "beam" else {}
