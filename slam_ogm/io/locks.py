"""File locks (flock) that serialise the writers of a set of files and let readers wait for a writer."""

from __future__ import annotations

import errno
import fcntl
import logging
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ..core.errors import UserError

log = logging.getLogger(__name__)


def _read_umask() -> int:
    # os.umask can only be read by setting it; done once, at import, before any threads write files.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


UMASK = _read_umask()  # the mode bits new files lose: lock files here, temp files in atomic.py


@contextmanager
def locked(lock: str | os.PathLike | None, *, shared: bool = False) -> Iterator[None]:
    """Hold an flock on the file `lock` (exclusive, or shared for readers) for the block.

    A writer creates the lock file; a reader never does (no lock file means no writer has
    used the set yet, so there is nothing to wait for). Filesystems without flock: no lock.
    """
    if lock is None:
        yield
        return
    lock = Path(lock)
    try:
        fd = os.open(lock, os.O_RDONLY if shared else os.O_RDWR | os.O_CREAT, 0o666 & ~UMASK)
    except FileNotFoundError:
        if not shared:
            raise UserError(f"cannot write {lock}: no such folder") from None
        yield
        return
    except OSError as e:
        if shared:
            yield
            return
        raise UserError(f"cannot write {lock}: {e.strerror or e}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
        except OSError as e:
            if e.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                raise
            log.warning("%s: the filesystem has no file locks; concurrent writers are not serialised", lock)
        yield
    finally:
        os.close(fd)  # releases the lock
