"""What made a map, recorded with it: the record inside its .npz and comment lines in its .yaml.

A map's record holds the whole effective `MappingConfig` (method, sensor model and every
parameter, resolution, usable range, stop rule, the method's options fully resolved, seed),
the grid (origin, shape, resolution), the package version, and how the scans were read
(`inputs`: log, poses, max range, laser offset, hold-out), so that the map's energy can be
recomputed from its files and its log (`slam-ogm evaluate`). It is JSON:

    PREFIX.npz   field `record_json`
    PREFIX.yaml  `# slam_ogm record: {...}` (one line; map_server ignores comments), after a
                 human-readable `# slam_ogm made by: ...` line

`load_map_record(path)` reads it back (from the .npz, else from the .yaml); maps written before
the record existed give what their .npz extras hold (the model, the usable range).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..core.errors import UserError
from ..core.grid import GridSpec
from ..io.jsonfile import jsonable, write_json
from ..maps.files import RECORD_KEY, load_map_npz
from ..model.sensor import SensorModel
from .config import MappingConfig

RECORD_FORMAT = 1


@dataclass
class MapRecord:
    config: MappingConfig
    grid: GridSpec | None
    version: str | None                          # package version that wrote the map (None: unknown)
    inputs: dict = field(default_factory=dict)   # how the scans were read (log, poses, hold_out, ...)
    complete: bool = True                        # False: rebuilt from an older map's partial extras
    notes: list = field(default_factory=list)    # what an older map did not record

    @property
    def model(self) -> SensorModel:
        return self.config.model


def map_record(config: MappingConfig, grid: GridSpec, **inputs) -> dict:
    """The record of a map made by `config` on `grid`; `inputs` (None values dropped) say how the
    scans were read, e.g. log=..., poses="log", max_range=..., laser_offset=..., hold_out=K."""
    return jsonable({
        "format": RECORD_FORMAT,
        "version": __version__,
        "config": config.to_dict(),
        "grid": {"origin": list(grid.origin), "shape": list(grid.shape), "resolution": grid.resolution},
        "inputs": {k: (str(v) if isinstance(v, os.PathLike) else v) for k, v in inputs.items() if v is not None},
    })


def _record_from_yaml(path: Path) -> dict | None:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return None
    prefix = f"# {RECORD_KEY}:"
    for line in text.splitlines():
        if line.startswith(prefix):
            return _parse(line[len(prefix):], path)
    return None


def _parse(text: str, where: Path) -> dict:
    try:
        record = json.loads(text)
    except ValueError as e:
        raise UserError(f"{where}: damaged map record: {e}") from None
    if not isinstance(record, dict) or not isinstance(record.get("config"), dict):
        raise UserError(f"{where}: the map record has no 'config'")
    return record


# Model fields newer than some records, with the value every model had before the field existed, so an
# older map's energy is recomputed under the model that made it (not under today's default).
_MODEL_FIELDS_ADDED = {"hit_scale": 1.0, "hit_shape": "normal"}


def _as_recorded(model: dict) -> dict:
    return {**_MODEL_FIELDS_ADDED, **model} if model.get("kind") == "beam" else model


def _from_record(record: dict, where: Path) -> MapRecord:
    if record.get("format", RECORD_FORMAT) > RECORD_FORMAT:
        raise UserError(f"{where}: map record format {record['format']} is newer than this slam_ogm reads "
                        f"({RECORD_FORMAT}): upgrade slam_ogm")
    cfg = dict(record["config"])
    model = cfg.get("model")
    if isinstance(model, dict):
        known = {f.name for f in dataclasses.fields(SensorModel)}
        unknown = sorted(set(model) - known)
        if unknown:
            raise UserError(f"{where}: recorded model has unknown fields {', '.join(unknown)}")
        cfg["model"] = _as_recorded(model)
    try:
        config = MappingConfig.from_dict(cfg)
    except TypeError as e:
        raise UserError(f"{where}: bad map record: {e}") from None
    g = record.get("grid")
    grid = None if not isinstance(g, dict) else GridSpec(origin=tuple(g["origin"]), resolution=float(g["resolution"]),
                                                         shape=tuple(int(n) for n in g["shape"]))
    return MapRecord(config=config, grid=grid, version=record.get("version"), inputs=dict(record.get("inputs") or {}))


def _legacy(extra: dict, grid: GridSpec, method: str | None) -> MapRecord:
    """An older map: its .npz extras may hold the model, usable range and hold-out."""
    def scalar(v):
        return v.item() if isinstance(v, np.ndarray) and v.ndim == 0 else v
    extra = {k: scalar(v) for k, v in extra.items()}
    notes = []
    if isinstance(extra.get("model"), dict):
        model = SensorModel(**_as_recorded(extra["model"]))
    else:
        model = SensorModel()
        notes.append("records no sensor model: energy under PCSM 1/900/1000")
    config = MappingConfig(resolution=grid.resolution, usable_range=extra.get("usable_range"), model=model,
                           method=method or "ism")
    inputs = {"hold_out": int(extra["hold_out"])} if extra.get("hold_out") is not None else {}
    return MapRecord(config=config, grid=grid, version=None, inputs=inputs, complete=False, notes=notes)


def load_map_record(path: str | os.PathLike) -> MapRecord:
    """The record of the map at `path` (its .yaml, .npz or prefix)."""
    path = Path(path)
    prefix = path.with_suffix("") if path.suffix in (".yaml", ".npz", ".pgm", ".png") else path
    npz, yaml = prefix.with_name(prefix.name + ".npz"), prefix.with_name(prefix.name + ".yaml")
    if npz.is_file():
        data = load_map_npz(npz)
        if "record" in data:
            return _from_record(data["record"], npz)
        from_yaml = _record_from_yaml(yaml) if yaml.is_file() else None
        if from_yaml is not None:
            return _from_record(from_yaml, yaml)
        return _legacy(data["extra"], data["grid"], data.get("method"))
    if yaml.is_file():
        record = _record_from_yaml(yaml)
        if record is not None:
            return _from_record(record, yaml)
        raise UserError(f"{yaml}: no map record (and no {npz.name} beside it)")
    raise UserError(f"{prefix}: no map there (neither {npz.name} nor {yaml.name})")


def mapping_config_from_map(path: str | os.PathLike) -> tuple[MappingConfig, SensorModel]:
    """(MappingConfig, SensorModel) that made the map at `path`."""
    record = load_map_record(path)
    return record.config, record.model


def write_config_json(folder: str | os.PathLike, settings: dict, configs: dict[str, MappingConfig]) -> Path:
    """FOLDER/config.json: the whole effective configuration of a multi-map run (`run`, `experiment`):
    the package version, the command's own settings, and each map's MappingConfig, fully resolved."""
    return write_json(Path(folder) / "config.json", {
        "version": __version__, "settings": settings,
        "mapping": {name: config.to_dict() for name, config in configs.items()},
    })
