"""Atomic output shared by every writer (inputs.py reads user files; locks.py, signals.py and jsonfile.py beside it).

Every file the project writes appears complete or not at all:

`atomic_output` writes one file through a temporary sibling and os.replace (atomic within a
file system); `AtomicFileSet` publishes a group of files together: under a lock file that
serialises writers of the same set, with SIGINT/SIGTERM/SIGHUP held until the renames are
done, and rolling back the ones already replaced if a later one fails, so a map's PGM never
sits beside an older YAML. Temporary and backup names carry the writer's pid, so the next
writer of a set can remove what a killed one left behind.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Callable, Iterator

from ..core.errors import UserError
from .locks import UMASK, locked
from .signals import deferred_signals

log = logging.getLogger(__name__)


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
        # The pid in the name tells a later writer whether the file's owner is still alive.
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp", dir=parent)
    except OSError as e:
        raise UserError(f"cannot write {path}: {e.strerror or e}") from None
    try:
        # mkstemp makes 0600 files; the result should look like any other file the user creates.
        os.fchmod(fd, path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~UMASK)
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
        with deferred_signals():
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
    remove_stale_siblings(path)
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

        with AtomicFileSet(lock=folder / ".name.lock") as files:
            with files.open(a) as f: ...
            with files.open(b) as f: ...
        # both replaced here; if anything above raised, neither was touched

    Files are staged as temp files; `commit` (on a clean exit) renames them in place.
    While it does, it holds an exclusive `flock` on `lock` (when given), so two writers of
    the same set publish one after the other and the set ends up wholly one writer's; it
    holds SIGINT/SIGTERM/SIGHUP until the renames are done (then delivers them), so a signal
    never splits the set; and if a rename fails (or anything raises in between), the files
    already renamed are rolled back to their old contents. Temp and backup files left by a
    writer that was killed (SIGKILL, power loss) are removed by the next commit of the set.
    """

    def __init__(self, lock: str | os.PathLike | None = None) -> None:
        self._staged: list[tuple[Path, Path]] = []  # (temp, final)
        self.lock = None if lock is None else Path(lock)

    @contextmanager
    def open(self, path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
        path = Path(path)
        with _staged(path, mode) as (f, tmp):
            self._staged.append((tmp, path))
            yield f

    def abort(self) -> None:
        with deferred_signals():  # a second Ctrl-C must not leave half the temp files behind
            for tmp, _ in self._staged:
                _unlink_quiet(tmp)
            self._staged.clear()

    def commit(self) -> list[Path]:
        finals = [final for _, final in self._staged]
        done = False
        try:
            with locked(self.lock), deferred_signals():
                for final in finals:
                    remove_stale_siblings(final)
                self._replace_all()
                for directory in {p.parent for p in finals}:
                    _fsync_dir(directory)
                done = True
        except KeyboardInterrupt as exc:  # delivered once the renames were over: the set is whole
            if done:
                exc.published = finals
            raise
        finally:
            if done:
                self._staged.clear()  # every temp file is now a final name
            else:
                self.abort()
        return finals

    def _replace_all(self) -> None:
        replaced: list[tuple[Path, Path | None]] = []  # (final, backup of its old contents or None)
        current = None
        try:
            for tmp, final in self._staged:
                current = final
                backup = _backup(final)
                try:
                    os.replace(tmp, final)
                except BaseException:
                    if backup is not None:
                        _unlink_quiet(backup)
                    raise
                replaced.append((final, backup))
        except BaseException as e:
            _roll_back(replaced)
            if isinstance(e, OSError):
                raise UserError(f"cannot write {current}: {e.strerror or e}") from None
            raise
        for _, backup in replaced:
            if backup is not None:
                _unlink_quiet(backup)

    def __enter__(self) -> "AtomicFileSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def published(exc: BaseException) -> list[Path] | None:
    """The files a commit published before `exc` (an interrupt it held) was delivered, else None."""
    return getattr(exc, "published", None)


def _roll_back(replaced: list[tuple[Path, Path | None]]) -> None:
    for final, backup in reversed(replaced):
        try:
            if backup is None:
                _unlink_quiet(final)
            else:
                os.replace(backup, final)
        except OSError as e:  # keep restoring the others; the reader's generation check catches the rest
            log.error("could not restore %s: %s", final, e.strerror or e)


def _backup(path: Path) -> Path | None:
    """A second name for the current contents of `path` (None if it does not exist), for rollback."""
    if not path.exists():
        return None
    backup = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(6)}.bak")
    try:
        os.link(path, backup)  # no copy, and the old inode survives os.replace
    except OSError:
        shutil.copy2(path, backup)
    return backup


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0  # someone else's live process (or a pid we cannot ask about: leave the file)
    return True


def remove_stale_siblings(path: str | os.PathLike) -> list[Path]:
    """Remove `.NAME.<pid>-*.tmp` / `.bak` files beside `path` whose writer process is gone."""
    path = Path(path)
    pattern = re.compile(rf"\.{re.escape(path.name)}\.(\d+)-[^.]+\.(?:tmp|bak)")
    removed = []
    try:
        names = os.listdir(path.parent)
    except OSError:
        return removed
    for name in names:
        m = pattern.fullmatch(name)
        if m and not _pid_alive(int(m.group(1))):
            _unlink_quiet(path.parent / name)
            removed.append(path.parent / name)
    if removed:
        log.info("removed %d files left by an interrupted writer of %s", len(removed), path)
    return removed


def ensure_dir(path: str | os.PathLike) -> Path:
    """Make the output folder `path` (and its parents), or say in one line why it cannot be."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{path}: cannot create the output folder ({exc.strerror or exc})") from None
    return path


def staging_folder(path: str | os.PathLike) -> Path:
    """A new empty folder beside `path` (same file system) for a writer that makes files of its own.

    The caller builds its output inside, hands it to `publish_staged`, and removes the folder.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    except OSError as e:
        raise UserError(f"cannot write {path}: {e.strerror or e}") from None


def publish_staged(built: Path, path: str | os.PathLike) -> None:
    """Rename a finished file or folder `built` (from `staging_folder`) onto `path` in one step.

    An existing folder at `path` is moved aside first and removed only after the new one is in place.
    """
    path = Path(path)
    old = None
    try:
        if built.is_dir() and path.is_dir():
            old = path.with_name(f".{path.name}.{secrets.token_hex(6)}.old")
            os.replace(path, old)
        if built.is_dir():
            os.chmod(built, 0o777 & ~UMASK)  # mkdtemp makes 0700 folders
        else:
            os.chmod(built, 0o666 & ~UMASK)
        os.replace(built, path)
    except OSError as e:
        if old is not None and not path.exists():
            os.replace(old, path)
        raise UserError(f"cannot write {path}: {e.strerror or e}") from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(path.parent)
