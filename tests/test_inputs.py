"""Reading user files: multi-member gzip read whole, damage salvaged up to where it starts."""

import gzip
import zlib

import numpy as np
import pytest

from slam_ogm.core.errors import UserError
from slam_ogm.io.inputs import read_input_maybe_gzip

CHUNK = 1 << 18  # the reader's feed size: member boundaries on and off it


def text(n_lines: int, seed: int) -> bytes:
    """Log-like lines of random hex, which compress only about 2:1 (members span chunks)."""
    digits = np.random.default_rng(seed).bytes(16 * n_lines).hex().encode()
    return b"".join(b"FLASER " + digits[32 * i:32 * i + 32] + b"\n" for i in range(n_lines))


def member_of_exact_size(size: int) -> tuple[bytes, bytes]:
    """(data, gzip member of exactly `size` bytes): stored blocks grow by a known step, so search n."""
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    lo, hi = 0, size
    while lo <= hi:
        n = (lo + hi) // 2
        member = gzip.compress(noise[:n], compresslevel=0, mtime=0)
        if len(member) == size:
            return noise[:n], member
        lo, hi = (n + 1, hi) if len(member) < size else (lo, n - 1)
    raise AssertionError("no data size gives that member size")


def read(tmp_path, raw: bytes):
    path = tmp_path / "f.gz"
    path.write_bytes(raw)
    return read_input_maybe_gzip(path)


@pytest.mark.parametrize("n_members", [2, 3, 5])
def test_every_member_is_read(tmp_path, n_members):
    parts = [text(6000 + 2000 * i, i) for i in range(n_members)]  # members end inside and across chunks
    raw = b"".join(gzip.compress(p) for p in parts)
    assert len(raw) > CHUNK
    data, problem = read(tmp_path, raw)
    assert problem is None
    assert data == b"".join(parts) == gzip.decompress(raw)


def test_member_ending_exactly_on_a_chunk_boundary(tmp_path):
    first, member = member_of_exact_size(CHUNK)
    second = text(500, 9)
    data, problem = read(tmp_path, member + gzip.compress(second))
    assert problem is None and data == first + second


def test_member_ending_inside_a_chunk_keeps_the_rest_of_the_file(tmp_path):
    first = text(300, 1)  # a small first member: the second starts in the first chunk and runs past it
    second = np.random.default_rng(2).integers(0, 256, 2 * CHUNK, dtype=np.uint8).tobytes()
    data, problem = read(tmp_path, gzip.compress(first) + gzip.compress(second))
    assert problem is None and data == first + second


def test_truncated_last_member_keeps_the_members_before_it_and_its_start(tmp_path):
    parts = [text(2000, 3), text(2000, 4), text(20000, 5)]
    members = [gzip.compress(p) for p in parts]
    raw = b"".join(members)[:-len(members[-1]) // 2]
    data, problem = read(tmp_path, raw)
    assert problem == "gzip data is truncated"
    assert data.startswith(parts[0] + parts[1]) and len(parts[0] + parts[1]) < len(data) < len(b"".join(parts))
    assert parts[2].startswith(data[len(parts[0] + parts[1]):])


def test_corrupt_member_keeps_what_came_before(tmp_path):
    parts = [text(2000, 6), text(2000, 7)]
    second = bytearray(gzip.compress(parts[1]))
    second[len(second) // 2] ^= 0xFF
    second[len(second) // 2 + 1] ^= 0x55
    data, problem = read(tmp_path, gzip.compress(parts[0]) + bytes(second))
    assert problem is not None and problem.startswith(("gzip data is corrupt", "gzip data is truncated"))
    assert data.startswith(parts[0])
    with pytest.raises((zlib.error, gzip.BadGzipFile, EOFError)):  # really damaged
        gzip.decompress(gzip.compress(parts[0]) + bytes(second))


def test_trailing_zero_padding_is_ignored_like_gzip_does(tmp_path):
    part = text(100, 8)
    data, problem = read(tmp_path, gzip.compress(part) + b"\0" * 1000)
    assert problem is None and data == part


def test_empty_and_dataless_files_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="empty file"):
        read(tmp_path, b"")
    with pytest.raises(UserError, match="holds no data"):
        read(tmp_path, b"\x1f\x8b\x08\x00")
