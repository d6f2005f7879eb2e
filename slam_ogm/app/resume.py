"""`map --resume PREFIX` and `run --resume DIR`: the saved session of an earlier map or run, read back to go on.

`map --out PREFIX` leaves `PREFIX.session/` beside its four files and `run --out DIR` leaves `DIR/session/`
(`mapping.session`): the scans it mapped (readings and poses; a run's also their odometry and reference), the
mapping config it was given before any fit to the scans, and how it read them. A resume maps those scans
followed by the new log's as one log, with that config (options given beside --resume override it), so
its map is the map of the two logs read as one. A session is refused in one line if any of its files is
cut, changed or of a newer format, if it belongs to another save of the map than PREFIX's files, or if the
output would write over it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..mapping.config import MappingConfig
from ..mapping.session import (
    map_generation,
    map_of_session,
    read_scans_session,
    refuse_overwrite,
    save_scans_session,
    session_path,
)

RUN_SESSION = "session"  # run --out DIR: DIR/session/


@dataclass
class Resumed:
    """A session read back for a resume."""

    path: Path
    scans: LaserScans
    config: MappingConfig
    settings: dict


def run_session_path(folder) -> Path:
    return Path(folder) / RUN_SESSION


def save_map_session(prefix, scans: LaserScans, config: MappingConfig, settings: dict, npz: Path) -> Path:
    """PREFIX.session/ of `map --out PREFIX`, tied to the map set whose NPZ is `npz`."""
    path = session_path(prefix)
    save_scans_session(path, scans, config, {**settings, "map_generation": map_generation(npz)})
    return path


def save_run_session(folder, scans: LaserScans, config: MappingConfig, settings: dict, **kwargs) -> Path:
    path = run_session_path(folder)
    save_scans_session(path, scans, config, settings, **kwargs)
    return path


def resume_map(prefix, out) -> Resumed:
    """The session of the map PREFIX, for `map --resume PREFIX --out OUT`."""
    path = session_path(prefix)
    refuse_overwrite(path, session_path(out), "--out")
    scans, config, settings, _ = read_scans_session(path)
    npz = map_of_session(path).with_suffix(".npz")
    if settings.get("map_generation") != map_generation(npz):
        raise UserError(f"{path}: from another save than {npz.name} beside it (an interrupted save?): map the logs "
                        "again")
    return Resumed(path=path, scans=scans, config=config, settings=settings)


def resume_run(folder, out) -> Resumed:
    """The session of the run that wrote FOLDER, for `run --resume FOLDER --out OUT`."""
    path = run_session_path(folder)
    refuse_overwrite(folder, out, "--out")
    scans, config, settings, _ = read_scans_session(path)
    return Resumed(path=path, scans=scans, config=config, settings=settings)
