"""Reading a user's input files: one-line errors, and gzip data salvaged up to any damage.

Every reader of user files (logs, trajectories, maps) comes through here, so a missing,
unreadable or damaged file is always reported the same way.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

from .errors import UserError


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
    """Decompress every gzip member, keeping what came before any corruption or truncation."""
    out: list[bytes] = []
    rest = raw
    chunk = 1 << 18
    while rest:
        inflater = zlib.decompressobj(wbits=16 + zlib.MAX_WBITS)
        pos = 0
        try:
            # Feed in pieces so that the output before a corrupt byte is kept.
            while pos < len(rest) and not inflater.eof:
                out.append(inflater.decompress(rest[pos:pos + chunk]))
                pos += chunk
            out.append(inflater.flush())
        except zlib.error as exc:
            return b"".join(out), f"gzip data is corrupt ({exc})"
        if not inflater.eof:
            return b"".join(out), "gzip data is truncated"
        rest = inflater.unused_data
        if rest and rest[:2] != b"\x1f\x8b":
            break  # trailing padding after the last member
    return b"".join(out), None
