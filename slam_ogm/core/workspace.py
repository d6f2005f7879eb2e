"""Named buffers that outlive a call, for work repeated on arrays of about the same size.

Why: memory freed and asked for again is paid for again at its first touch. The kernel zeroes every
page, and in a virtual machine whose host takes back guest memory left free (free page reporting),
the host backs each page anew: memory left free for a few seconds can cost tens of times more to
touch again than memory just freed, so an online update that traces into new arrays of a gigabyte
pays seconds for them (`slam-ogm bench --large` measures both). A `Workspace` keeps its buffers, so
a buffer costs its first touch once, when it is made or made bigger.

A view a workspace hands out is valid until the next request under the same name: the caller owns
the names it uses and must not keep two views of one name alive.
"""

from __future__ import annotations

import numpy as np

ROOM = 1.25  # a buffer made bigger holds this many times what was asked, so that growth rarely reallocates


class Workspace:
    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def empty(self, name: str, shape, dtype) -> np.ndarray:
        """An array of `shape` and `dtype` at the start of the buffer `name`, whatever it held: the buffer
        itself when it is big enough, else a bigger one (the old one is let go)."""
        shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(n) for n in shape)
        size = int(np.prod(shape, dtype=np.int64))
        return self._holding(name, size, dtype, touch=False)[:size].reshape(shape)

    def reserve(self, name: str, size: int, dtype) -> None:
        """Make the buffer `name` hold at least `size` entries now, every page touched: memory a later
        request finds ready (a loop closure's trace, in an online mapper that keeps room for one)."""
        self._holding(name, size, dtype, touch=True)

    def _holding(self, name: str, size: int, dtype, touch: bool) -> np.ndarray:
        """The buffer `name`, made anew (with room, its pages touched if `touch`) when it holds fewer than
        `size` entries of `dtype`."""
        dtype = np.dtype(dtype)
        buf = self._buffers.get(name)
        if buf is None or buf.dtype != dtype or buf.shape[0] < size:
            buf = np.empty(max(16, int(ROOM * size)), dtype=dtype)
            if touch:
                buf.fill(0)
            self._buffers[name] = buf
        return buf

    def zeros(self, name: str, shape, dtype) -> np.ndarray:
        out = self.empty(name, shape, dtype)
        out.fill(0)
        return out

    @property
    def nbytes(self) -> int:
        return sum(b.nbytes for b in self._buffers.values())

    def release(self) -> None:
        """Let every buffer go (the next requests make new ones)."""
        self._buffers.clear()


def empty(workspace: Workspace | None, name: str, shape, dtype) -> np.ndarray:
    """`workspace.empty(name, ...)`, or a new array without one."""
    return np.empty(shape, dtype=dtype) if workspace is None else workspace.empty(name, shape, dtype)


def zeros(workspace: Workspace | None, name: str, shape, dtype) -> np.ndarray:
    return np.zeros(shape, dtype=dtype) if workspace is None else workspace.zeros(name, shape, dtype)
