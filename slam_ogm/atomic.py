"""Atomic output shared by every writer (inputs.py reads user files).

Every file the project writes appears complete or not at all:

`atomic_output` writes one file through a temporary sibling and os.replace (atomic within a
file system); `AtomicFileSet` publishes a group of files together, rolling back the ones
already replaced if a later one fails, so a map's PGM never sits beside an older YAML.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import secrets
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Callable, Iterator

import numpy as np

from .errors import UserError


def _read_umask() -> int:
    # os.umask can only be read by setting it; done once, at import, before any threads write files.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def _unlink_quiet(path: Path) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def _fsync_dir(directory: Path) -> None:
    """Make the renames themselves durable; some filesystems cannot open a directory, which is harmless."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _open_temp(path: Path, mode: str) -> tuple[Path, IO]:
    """A new temp file beside `path` (same filesystem, so os.replace is atomic), parent created if missing."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic output mode must be 'wb' or 'w', got {mode!r}")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as e:
        raise UserError(f"cannot write {path}: {e.strerror or e}") from None
    try:
        # mkstemp makes 0600 files; the result should look like any other file the user creates.
        os.fchmod(fd, path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_UMASK)
        f = os.fdopen(fd, mode, **({"encoding": "utf-8", "newline": "\n"} if mode == "w" else {}))
    except BaseException:
        os.close(fd)
        _unlink_quiet(Path(tmp))
        raise
    return Path(tmp), f


@contextmanager
def _staged(path: Path, mode: str) -> Iterator[tuple[IO, Path]]:
    """Yield (file, temp path); on success the temp file is flushed, fsynced and closed, on failure removed."""
    tmp, f = _open_temp(path, mode)
    try:
        yield f, tmp
        f.flush()
        os.fsync(f.fileno())
    except BaseException:
        f.close()
        _unlink_quiet(tmp)
        raise
    f.close()


@contextmanager
def atomic_output(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Write `path` all at once: a temp file in the same directory, fsync, os.replace.

    If the body raises, the temp file is removed and any existing `path` is left untouched.
    The parent directory is created if missing; an unwritable location raises UserError.
    """
    path = Path(path)
    with _staged(path, mode) as (f, tmp):
        yield f
    try:
        os.replace(tmp, path)
    except OSError as e:
        _unlink_quiet(tmp)
        raise UserError(f"cannot write {path}: {e.strerror or e}") from None
    _fsync_dir(path.parent)


def atomic_write(path: str | os.PathLike, writer: Callable[[IO], Any], mode: str = "wb") -> Path:
    """Call `writer(file)` inside `atomic_output(path, mode)`; returns the path written."""
    with atomic_output(path, mode) as f:
        writer(f)
    return Path(path)


class AtomicFileSet:
    """Several files published together or not at all.

        with AtomicFileSet() as files:
            with files.open(a) as f: ...
            with files.open(b) as f: ...
        # both replaced here; if anything above raised, neither was touched

    Files are staged as temp files; `commit` (on a clean exit) renames them in place,
    and if one rename fails, the ones already renamed are rolled back to their old contents.
    """

    def __init__(self) -> None:
        self._staged: list[tuple[Path, Path]] = []  # (temp, final)

    @contextmanager
    def open(self, path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
        path = Path(path)
        with _staged(path, mode) as (f, tmp):
            self._staged.append((tmp, path))
            yield f

    def abort(self) -> None:
        for tmp, _ in self._staged:
            _unlink_quiet(tmp)
        self._staged.clear()

    def commit(self) -> list[Path]:
        replaced: list[tuple[Path, Path | None]] = []  # (final, backup of its old contents or None)
        current = None
        try:
            for tmp, final in self._staged:
                current = final
                backup = _backup(final)
                try:
                    os.replace(tmp, final)
                except OSError:
                    if backup is not None:
                        _unlink_quiet(backup)
                    raise
                replaced.append((final, backup))
        except OSError as e:
            for final, backup in reversed(replaced):
                if backup is None:
                    _unlink_quiet(final)
                else:
                    os.replace(backup, final)
            self.abort()
            raise UserError(f"cannot write {current}: {e.strerror or e}") from None
        for _, backup in replaced:
            if backup is not None:
                _unlink_quiet(backup)
        finals = [final for _, final in self._staged]
        for directory in {p.parent for p in finals}:
            _fsync_dir(directory)
        self._staged.clear()
        return finals

    def __enter__(self) -> "AtomicFileSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def _backup(path: Path) -> Path | None:
    """A second name for the current contents of `path` (None if it does not exist), for rollback."""
    if not path.exists():
        return None
    backup = path.with_name(f".{path.name}.{secrets.token_hex(6)}.bak")
    try:
        os.link(path, backup)  # no copy, and the old inode survives os.replace
    except OSError:
        shutil.copy2(path, backup)
    return backup


def ensure_dir(path: str | os.PathLike) -> Path:
    """Make the output folder `path` (and its parents), or say in one line why it cannot be."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{path}: cannot create the output folder ({exc.strerror or exc})") from None
    return path


def jsonable(value: Any) -> Any:
    """JSON-safe copy: numpy scalars to Python, arrays to lists, NaN/inf to None, anything else to str."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    return str(value)


def write_json(path: str | os.PathLike, value: Any) -> Path:
    """Strict JSON (NaN and inf become null), written atomically."""
    with atomic_output(path, "w") as fh:
        json.dump(jsonable(value), fh, indent=2, allow_nan=False)
    return Path(path)
