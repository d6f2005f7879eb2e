"""Reading a user's input files: one-line errors, and gzip data salvaged up to any damage.

Every reader of user files (logs, trajectories, maps) comes through here, so a missing,
unreadable or damaged file is always reported the same way.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

from ..core.errors import UserError


def read_input(path: str | os.PathLike, what: str = "file") -> bytes:
    """The bytes of a user's input file, or a one-line UserError naming it."""
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise UserError(f"{path}: is a folder, not a {what}") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror or exc})") from None


def read_input_maybe_gzip(path: str | os.PathLike, what: str = "file") -> tuple[bytes, str | None]:
    """The file's bytes, gunzipped when it starts with the gzip magic; plus why the data was cut short."""
    path = Path(path)
    raw = read_input(path, what)
    if not raw:
        raise UserError(f"{path}: empty file")
    if raw[:2] != b"\x1f\x8b":
        return raw, None
    data, problem = _gunzip(raw)
    if not data:
        raise UserError(f"{path}: gzip file holds no data ({problem or 'empty stream'})")
    return data, problem


def _gunzip(raw: bytes) -> tuple[bytes, str | None]:
    """Decompress every gzip member, keeping what came before any corruption or truncation.

    `cat a.gz b.gz` is a valid gzip file of two members, which `gzip -dc` reads whole; so do
    we. The data are fed in chunks so that the output before a corrupt byte is kept; when a
    member ends, its decoder's `unused_data` (the rest of that chunk) plus every chunk not yet
    fed is where the next member starts.
    """
    out: list[bytes] = []
    start = 0  # where the current member begins in `raw`
    chunk = 1 << 18
    while start < len(raw):
        inflater = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
        pos = start
        try:
            while pos < len(raw) and not inflater.eof:
                out.append(inflater.decompress(raw[pos:pos + chunk]))
                pos = min(pos + chunk, len(raw))
            if not inflater.eof:
                out.append(inflater.flush())
        except zlib.error as exc:
            return b"".join(out), f"gzip data is corrupt ({exc})"
        if not inflater.eof:
            return b"".join(out), "gzip data is truncated"
        start = pos - len(inflater.unused_data)
        if raw[start:start + 2] != b"\x1f\x8b":
            break  # trailing padding (or anything else) after the last member, which gzip ignores too
    return b"".join(out), None


def is_number(text: str) -> bool:
    """Whether a field of a text file reads as a float (to name the field that does not)."""
    try:
        float(text)
    except ValueError:
        return False
    return True
