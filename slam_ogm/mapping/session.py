"""Saved sessions: a folder that keeps what a mapping run needs to go on, written atomically and versioned.

A session is a folder holding `session.json` (the manifest) and the parts a writer names, each an NPZ of
arrays (`PART.npz`), plus any other files the writer adds. A map's session sits beside its four files
(PREFIX.session/, `session_path`) and records their generation, so that it is not read beside a map of another
save (`OnlineMapper.save`, `slam-ogm map`).
The manifest says what wrote it (`kind`, a reader refuses another kind), its format (`SESSION_FORMAT`; a
newer one is refused), one generation id, the writer's settings (`meta`, JSON) and every file of the folder
with its size and SHA-256. Every part also carries the format and the generation itself.

Written in a staging folder beside the target and renamed onto it in one step (`io.atomic.staging_folder`,
`publish_staged`), so a session is whole or absent: a crash leaves the old one (or none). Read back, a
session cut at any file (a file deleted, truncated, changed, from another save, of a newer format) is
refused with one line naming that file (`UserError`).
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..core.errors import UserError
from ..core.scans import LaserScans
from ..io.atomic import publish_staged, staging_folder
from ..io.jsonfile import jsonable
from ..io.signals import deferred_signals
from .config import MappingConfig

SESSION_FORMAT = 1
MANIFEST = "session.json"
SESSION_SUFFIX = ".session"  # the session of the map PREFIX: the folder PREFIX.session/, beside its four files
MANIFEST_FORMAT_KEY = "slam_ogm session"  # the manifest's first field, so a stray JSON file is told apart
_HASH_CHUNK = 1 << 20


@dataclass
class Session:
    """A session read back: its folder, kind, generation, the writer's `meta` and its parts' arrays."""

    path: Path
    kind: str
    generation: str
    meta: dict
    parts: dict[str, dict[str, np.ndarray]]

    def part(self, name: str) -> dict[str, np.ndarray]:
        if name not in self.parts:
            raise UserError(f"{self.path / MANIFEST}: the session lists no {name}.npz (not a {self.kind} session "
                            "as this slam_ogm writes it)")
        return self.parts[name]

    def file(self, name: str) -> Path:
        """A file the writer added (checked with the others), by its name in the folder."""
        return self.path / name


def write_session(directory: str | os.PathLike, kind: str, meta: dict, parts: dict[str, dict[str, np.ndarray]],
                  *, add_files: Callable[[Path], None] | None = None) -> dict[str, Path]:
    """Write the session folder `directory` (replacing one there) with `parts` (name -> arrays, PART.npz each),
    `meta` (JSON-ready settings) and whatever `add_files(folder)` writes into the staging folder. Returns
    {file name: its path once published}."""
    directory = Path(directory)
    generation = secrets.token_hex(8)
    built = staging_folder(directory)
    try:
        for name, arrays in parts.items():
            _check_name(name)
            with open(built / f"{name}.npz", "wb") as f:
                np.savez(f, format_version=np.array(SESSION_FORMAT), generation=np.array(generation), **arrays)
        if add_files is not None:
            add_files(built)
        files = {p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in sorted(built.iterdir())
                 if p.is_file() and not p.name.startswith(".")}
        manifest = {MANIFEST_FORMAT_KEY: SESSION_FORMAT, "kind": kind, "generation": generation,
                    "parts": sorted(parts), "files": files, "meta": jsonable(meta)}
        with open(built / MANIFEST, "w", encoding="utf-8") as f:
            json.dump(manifest, f, indent=1, allow_nan=False, sort_keys=True)
        for p in built.iterdir():
            if p.is_file():
                _fsync(p)
        with deferred_signals():  # a Ctrl-C between moving the old session aside and renaming the new one in waits
            publish_staged(built, directory)
    except BaseException:
        shutil.rmtree(built, ignore_errors=True)
        raise
    return {name: directory / name for name in [*files, MANIFEST]}


def read_session(directory: str | os.PathLike, kind: str) -> Session:
    """The session in `directory`, every file checked against the manifest; `kind` is the writer's kind the
    caller takes. Anything out of place is a one-line UserError naming the file."""
    directory = Path(directory)
    manifest_path = directory / MANIFEST
    if not directory.is_dir():
        raise UserError(f"{directory}: no saved session there (a session is a folder with a {MANIFEST})")
    manifest = _read_manifest(manifest_path)
    if manifest["kind"] != kind:
        raise UserError(f"{manifest_path}: a session of kind {manifest['kind']!r}, not {kind!r} (what this reader "
                        "takes)")
    generation = manifest["generation"]
    for name, entry in manifest["files"].items():
        _check_file(directory / name, entry)
    parts = {}
    for name in manifest["parts"]:
        path = directory / f"{name}.npz"
        if f"{name}.npz" not in manifest["files"]:
            raise UserError(f"{manifest_path}: names part {name} but lists no {name}.npz")
        parts[name] = _read_part(path, generation)
    return Session(path=directory, kind=kind, generation=generation, meta=manifest["meta"], parts=parts)


def _check_name(name: str) -> None:
    if not name.isidentifier():
        raise ValueError(f"session part name {name!r} must be an identifier")


def _read_manifest(path: Path) -> dict:
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: missing: not a saved session, or its save was cut") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        manifest = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path}: not a readable session manifest (truncated or damaged: {e})") from None
    if not isinstance(manifest, dict) or MANIFEST_FORMAT_KEY not in manifest:
        raise UserError(f"{path}: not a slam_ogm session manifest")
    version = manifest[MANIFEST_FORMAT_KEY]
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise UserError(f"{path}: session format {version!r} is not one this slam_ogm knows")
    if version > SESSION_FORMAT:
        raise UserError(f"{path}: session format {version} is newer than this slam_ogm reads ({SESSION_FORMAT}): "
                        "upgrade slam_ogm")
    expected = {"kind": str, "generation": str, "parts": list, "files": dict, "meta": dict}
    for key, kind in expected.items():
        if not isinstance(manifest.get(key), kind):
            raise UserError(f"{path}: the session manifest's {key!r} is missing or not a JSON {kind.__name__}")
    for name, entry in manifest["files"].items():
        if (not isinstance(entry, dict) or not isinstance(entry.get("bytes"), int)
                or not isinstance(entry.get("sha256"), str) or "/" in name or name.startswith(".")):
            raise UserError(f"{path}: the session manifest's entry for {name!r} is damaged")
    return manifest


def _check_file(path: Path, entry: dict) -> None:
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise UserError(f"{path}: missing: the session is cut (its manifest lists it)") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read: {e.strerror or e}") from None
    if size != entry["bytes"]:
        raise UserError(f"{path}: {size} bytes where the session's manifest says {entry['bytes']} "
                        f"({'truncated' if size < entry['bytes'] else 'changed'}, or from another save)")
    if _sha256(path) != entry["sha256"]:
        raise UserError(f"{path}: its contents are not those the session's manifest recorded (changed, or from "
                        "another save)")


def _read_part(path: Path, generation: str) -> dict[str, np.ndarray]:
    try:
        with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except OSError as e:
        raise UserError(f"{path}: cannot read: {e.strerror or e}") from None
    except Exception as e:  # a damaged zip raises anything from BadZipFile to EOFError and zlib.error
        raise UserError(f"{path}: not a readable session part: {e}") from None
    version = arrays.pop("format_version", None)
    if version is None or version.shape != () or not np.issubdtype(version.dtype, np.integer):
        raise UserError(f"{path}: not a session part (no format version)")
    if int(version) > SESSION_FORMAT:
        raise UserError(f"{path}: session format {int(version)} is newer than this slam_ogm reads "
                        f"({SESSION_FORMAT}): upgrade slam_ogm")
    if int(version) != SESSION_FORMAT:
        raise UserError(f"{path}: session format {int(version)}, not the manifest's {SESSION_FORMAT}")
    own = arrays.pop("generation", None)
    if own is None or str(own) != generation:
        raise UserError(f"{path}: from another save than the session's manifest (generation "
                        f"{'none' if own is None else str(own)}, not {generation})")
    return arrays


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _fsync(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def session_path(prefix: str | os.PathLike) -> Path:
    """The session folder of the map PREFIX: PREFIX.session/ (given PREFIX, PREFIX.yaml or the folder itself)."""
    prefix = Path(prefix)
    if prefix.suffix == SESSION_SUFFIX:
        return prefix
    if prefix.suffix.lower() in (".yaml", ".npz", ".pgm", ".png"):
        prefix = prefix.with_suffix("")
    return prefix.with_name(prefix.name + SESSION_SUFFIX)


def map_of_session(directory: Path) -> Path:
    """The prefix of the map a session folder PREFIX.session/ belongs to."""
    return directory.with_name(directory.name.removesuffix(SESSION_SUFFIX))


def map_generation(npz: str | os.PathLike) -> str:
    """The generation id of a map set, read from its NPZ (maps.files.save_map writes one in each of its files)."""
    try:
        with open(npz, "rb") as f, np.load(f, allow_pickle=False) as z:
            return str(z["generation"])
    except FileNotFoundError:
        raise UserError(f"{npz}: missing: the map the session belongs to is cut") from None
    except Exception as e:  # a damaged zip raises anything from BadZipFile to EOFError
        raise UserError(f"{npz}: not a readable NPZ map: {e}") from None


def refuse_overwrite(source: str | os.PathLike, out: str | os.PathLike, what: str) -> None:
    """A resume never writes over its source: `out` (a folder or a prefix) must not be the session `source`, hold
    it, or lie inside it. `what` names the option of `out` in the message."""
    src, dst = Path(source).resolve(), Path(out).resolve()
    if src == dst or src.is_relative_to(dst) or dst.is_relative_to(src):
        raise UserError(f"{what} {out} would write over the session it resumes ({source}): give another")


# ----------------------------------------------------------------------------------------------
# What a session keeps of a config and of scans (OnlineMapper's, and `map`'s and `run`'s sessions)
# ----------------------------------------------------------------------------------------------

SCANS_KIND = "scans"  # `map`'s and `run`'s sessions: the scans mapped so far and the settings they were mapped with
_OPTIONAL_SCAN_FIELDS = ("timestamps", "odometry", "truth")


def config_meta(config: MappingConfig) -> dict:
    """A MappingConfig as a session keeps it: every field as it is (not `to_dict`'s resolved options)."""
    return jsonable(asdict(config))


def config_from_meta(fields: dict, where: Path) -> MappingConfig:
    try:
        return MappingConfig().updated(fields)
    except (TypeError, ValueError, UserError) as e:
        raise UserError(f"{where}: the session's mapping config is damaged ({e})") from None


def scans_part(scans: LaserScans) -> dict[str, np.ndarray]:
    """The arrays of `scans` a session keeps (readings dropped as invalid stay NaN)."""
    arrays = {"poses": scans.poses, "ranges": np.where(scans.valid, scans.ranges, np.nan).astype(np.float32),
              "angles": scans.angles}
    arrays.update({k: getattr(scans, k) for k in _OPTIONAL_SCAN_FIELDS if getattr(scans, k) is not None})
    return arrays


def scans_meta(scans: LaserScans) -> dict:
    return {"max_range": repr(float(scans.max_range)), "min_range": repr(float(scans.min_range)), "name": scans.name,
            "n_scans": scans.n_scans}


def scans_from(part: dict[str, np.ndarray], meta: dict, where: Path) -> LaserScans:
    """The LaserScans `scans_part` and `scans_meta` kept."""
    try:
        n = int(meta["n_scans"])
        if any(part[k].shape[:1] != (n,) for k in ("poses", "ranges", *(k for k in _OPTIONAL_SCAN_FIELDS
                                                                      if k in part))):
            raise ValueError(f"its arrays do not hold the {n} scans its manifest says")
        return LaserScans(poses=part["poses"], ranges=part["ranges"], angles=part["angles"],
                          max_range=float(meta["max_range"]), min_range=float(meta["min_range"]),
                          name=str(meta["name"]), _derived=True,
                          **{k: part[k] for k in _OPTIONAL_SCAN_FIELDS if k in part})
    except (KeyError, TypeError, ValueError, UserError) as e:
        raise UserError(f"{where}: the saved scans are damaged ({e})") from None


def join_scans(first: LaserScans, then: LaserScans, *, what: str) -> LaserScans:
    """`first` followed by `then` (a log resumed from a session): one laser, the optional fields both have. `what`
    names `then` in the message when the lasers differ."""
    if (first.angles.shape != then.angles.shape or not np.allclose(first.angles, then.angles)
            or first.max_range != then.max_range or first.min_range != then.min_range):
        raise UserError(f"{what}: its laser (beams, max range {then.max_range:g}) is not the saved session's "
                        f"({first.n_beams} beams, max range {first.max_range:g}): a session maps one laser")
    both = {k: np.concatenate([getattr(first, k), getattr(then, k)]) for k in _OPTIONAL_SCAN_FIELDS
            if getattr(first, k) is not None and getattr(then, k) is not None}
    return LaserScans(poses=np.concatenate([first.poses, then.poses]),
                      ranges=np.concatenate([np.where(first.valid, first.ranges, np.nan),
                                             np.where(then.valid, then.ranges, np.nan)]),
                      angles=first.angles, max_range=first.max_range, min_range=first.min_range,
                      name=f"{first.name} + {then.name}" if first.name and then.name else first.name or then.name,
                      _derived=True, **both)


def save_scans_session(directory: str | os.PathLike, scans: LaserScans, config: MappingConfig,
                       settings: dict, *, add_files: Callable[[Path], None] | None = None) -> dict[str, Path]:
    """A `map` or `run` session: the scans it mapped, the config it was given (before any fit to the scans, so a
    resume fits the whole as a run of every scan would) and the command's `settings`."""
    meta = {"scans": scans_meta(scans), "config": config_meta(config), "settings": settings}
    return write_session(directory, SCANS_KIND, meta, {"scans": scans_part(scans)}, add_files=add_files)


def read_scans_session(directory: str | os.PathLike) -> tuple[LaserScans, MappingConfig, dict, Session]:
    """(scans, config, settings, the session) of a `save_scans_session` folder."""
    session = read_session(directory, SCANS_KIND)
    where = session.path / MANIFEST
    meta = session.meta
    if not all(isinstance(meta.get(k), dict) for k in ("scans", "config", "settings")):
        raise UserError(f"{where}: the session's settings are damaged")
    scans = scans_from(session.part("scans"), meta["scans"], session.path / "scans.npz")
    return scans, config_from_meta(meta["config"], where), meta["settings"], session
