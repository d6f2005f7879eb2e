"""From the command line to a `MappingConfig`: the one builder of every command that maps.

What a map is made with, first to last: the command's defaults (a MappingConfig: `slam-ogm map`'s
are `MappingConfig()`), then --config FILE, then the options given on the command line. Everything
is checked here, before any data is read, so that a mistake costs no time.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from ..core import limits
from ..core.errors import UserError
from ..io.inputs import read_input
from ..mapping.calibrate import read_model_params
from ..mapping.config import MappingConfig
from ..mapping.record import load_map_record
from ..model.sensor import SensorModel, hit_shape_fields
from ..solvers import bounded_methods, get_method
from .options import MAP_DEFAULTS, method_option_flags

# option dest -> the MappingConfig field it sets (the model's options and the method's are apart)
OPTION_FIELDS = {"resolution": "resolution", "margin": "margin", "usable_range": "usable_range",
                 "max_cells": "max_cells", "min_chord": "min_chord", "method": "method", "seed": "seed",
                 "iters": "max_iters", "seconds": "max_seconds", "gap": "gap_tol", "converge": "converge_tol",
                 "window": "converge_window"}
MODEL_OPTIONS = ("model", "model_params", "hit_shape", "sigma")
# a config file's numbers are held to the bounds of the options that set them
FIELD_BOUNDS = {"resolution": limits.RESOLUTION, "margin": limits.MARGIN, "usable_range": limits.RANGE,
                "max_cells": limits.MAX_CELLS, "min_chord": limits.MIN_CHORD, "max_iters": limits.ITERATIONS,
                "max_seconds": limits.CPU_SECONDS, "seed": limits.SEED, "gap_tol": limits.GAP,
                "converge_tol": limits.GAP, "converge_window": limits.ITERATIONS}
MAY_BE_NULL = ("usable_range", "max_iters", "max_seconds", "converge_tol", "converge_window")


def mapping_config(args, base: MappingConfig = MAP_DEFAULTS) -> MappingConfig:
    """The MappingConfig of a command's options (those of `options.add_mapping_args`, or any of them)
    over --config and the command's defaults `base`, checked before any data is read."""
    config = base if getattr(args, "config", None) is None else read_config_file(args.config, base)
    given = {name: getattr(args, dest) for dest, name in OPTION_FIELDS.items() if getattr(args, dest, None) is not None}
    if given.get("method", config.method) != config.method:
        config = replace(config, options={})  # a file's method options are its method's
    config = replace(config, **given)
    if any(getattr(args, dest, None) is not None for dest in MODEL_OPTIONS):
        config = replace(config, model=model_from_args(args, config.model.kind),
                         calibrate=getattr(args, "model_params", None) is None, choose_model=False)
    config = replace(config, options={**config.options, **method_options(args, config.method)})
    if (getattr(args, "gap", None) is not None or config.gap_tol) and not get_method(config.method).bounded:
        raise UserError(f"--gap does not apply to method {config.method}: it has no lower bound "
                        f"(methods with one: {', '.join(bounded_methods())})")
    config.solver_options()  # bad values fail here, before the log is read
    config.stop()
    return config


def method_options(args, method_name: str) -> dict:
    """The per-method flags given on the command line, as option overrides of `method_name`.

    A flag of an option the method lacks is a UserError (one line, exit 2).
    """
    method = get_method(method_name)
    mine = {f.name for f in method.free_fields()}
    options = {}
    for name, entry in method_option_flags().items():
        value = getattr(args, "opt_" + name, None)
        if value is None:
            continue
        if name not in mine:
            raise UserError(f"{entry['flag']} does not apply to method {method.name} "
                            f"(it is an option of {', '.join(entry['methods'])})")
        options[name] = value
    return options


def model_from_args(args, default_kind: str) -> SensorModel:
    """The sensor model of --model (default `default_kind`), --hit-shape, --sigma and --model-params (a file's
    parameters as they are; a beam model without one is calibrated on the log, `MappingConfig.calibrate`)."""
    kind = getattr(args, "model", None) or default_kind
    params = getattr(args, "model_params", None)
    hit_shape = getattr(args, "hit_shape", None)
    if params is None:
        return sensor_model(kind, hit_shape, sigma=getattr(args, "sigma", None))
    if kind != "beam":
        raise UserError(f"--model-params holds beam model parameters: it does not apply to --model {kind}")
    model = read_model_params(params)
    if hit_shape is not None and hit_shape != model.hit_shape:
        raise UserError(f"--hit-shape {hit_shape}: {params} was calibrated for the "
                        f"{model.hit_shape} shape; calibrate again with --hit-shape {hit_shape}")
    return model


def sensor_model(kind: str, hit_shape: str | None, *, sigma: float | None = None) -> SensorModel:
    """--model and --hit-shape (and GSM's --sigma) as a SensorModel; --hit-shape is the beam model's alone."""
    if hit_shape is not None and kind != "beam":
        raise UserError(f"--hit-shape is a beam model option: it does not apply to --model {kind}")
    if kind == "beam":
        return SensorModel(kind="beam", **hit_shape_fields(hit_shape or SensorModel.hit_shape))
    return SensorModel(kind=kind) if sigma is None else SensorModel(kind=kind, sigma=sigma)


def experiment_model(name: str, hit_shape: str | None) -> SensorModel | None:
    """The experiment's --model and --hit-shape as a SensorModel (None: 'paper', the paper's PCSM)."""
    if name == "paper":
        if hit_shape is not None:
            raise UserError("--hit-shape is a beam model option: it does not apply to --model paper")
        return None
    return sensor_model(name, hit_shape)


# ----------------------------------------------------------------------------------------------
# --config FILE
# ----------------------------------------------------------------------------------------------

def read_config_file(path: Path, base: MappingConfig = MAP_DEFAULTS) -> MappingConfig:
    """The config --config FILE names, over `base`.

    A map's .yaml or .npz: the config its record holds, whole, with the model as it ran (a model
    fitted on the fly is not fitted again), so the map is made again bit for bit. A JSON file: a map's
    record, or an object of MappingConfig fields (the model as an object of SensorModel fields or a
    kind name; missing fields keep `base`'s). A plain YAML file is not read: the package's YAML reader
    takes map_server's flat files only, while a config nests (its model, its method's options).
    """
    path = Path(path)
    if path.suffix.lower() in (".yaml", ".yml", ".npz"):
        record = load_map_record(path)
        if not record.complete:
            raise UserError(f"{path}: the map was made before maps recorded their whole config; "
                            "give the options instead")
        return replace(record.config, calibrate=False, options=_without_seed(record.config.options))
    raw = read_input(path, "mapping config")  # a missing or unreadable file says so itself
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path}: not a JSON mapping config or a map's .yaml: {e}") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: a mapping config is a JSON object, got {type(doc).__name__}")
    if "mapping" in doc and "config" not in doc:
        raise UserError(f"{path}: holds the configs of several maps ({', '.join(doc['mapping'])}): "
                        "give one map's record instead (its .yaml)")
    if isinstance(doc.get("config"), dict):  # a map's record
        return replace(base.updated(_checked(doc["config"], path)), calibrate=False)
    return base.updated(_checked(doc, path))


def _without_seed(options: dict) -> dict:
    """A recorded method's options less its seed: the config's seed is the one the solver gets (--seed)."""
    return {k: v for k, v in options.items() if k != "seed"}


def _checked(fields: dict, path: Path) -> dict:
    """A config file's fields, each number within its option's bounds, the model as SensorModel fields."""
    fields = dict(fields)
    for name, bounds in FIELD_BOUNDS.items():
        value = fields.get(name)
        if value is None and name in MAY_BE_NULL:
            continue
        if name in fields:
            bounds.check(value, f"{path}: {name}")
            if bounds.integer:
                fields[name] = int(value)
    if isinstance(fields.get("model"), str):
        fields["model"] = {"kind": fields["model"]}
    for name, kind in (("model", dict), ("options", dict), ("method", str), ("calibrate", bool),
                       ("choose_model", bool), ("fill_shadows", bool), ("calibration", dict)):
        if name in fields and not isinstance(fields[name], kind):
            raise UserError(f"{path}: {name} must be a JSON {'object' if kind is dict else kind.__name__}, "
                            f"got {fields[name]!r}")
    if "method" in fields:
        get_method(fields["method"])  # an unknown name is a one-line error
    if "options" in fields:
        fields["options"] = _without_seed(fields["options"])
    return fields
