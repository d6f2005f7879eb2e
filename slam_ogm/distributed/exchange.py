"""The shared cells and their reduction: partial sums from every tile that touches a cell, added in tile order.

A cell is shared when the rays of two tiles or more touch it. Each shared cell has a slot; each tile knows
its shared cells as local indices in slot order (`Tile.share`) and the exchange knows which slots they are
(`slots[t]`). Per iteration every tile sends its partial sums on its shared cells, the exchange adds them
tile 0 first, then tile 1, ... (a fixed order, so a run is the same on any cluster and any arrival order),
and sends each tile the totals of its slots.

A cell only one tile touches needs no exchange: that tile's sum holds all of the cell's edges, in the whole
graph's edge order (a tile's rays keep the global order), so it is the one-process sum bit for bit. A shared
cell's total adds the same numbers grouped by tile: equal to the one-process sum up to rounding (a few
ulps), which is what the equivalence target allows for.
"""

from __future__ import annotations

import numba
import numpy as np

from ..solvers.ism import ism_update


class Exchange:
    """The shared cells of tiles touching `tile_cells[t]` (ascending global indices) on a grid of n_cells."""

    def __init__(self, tile_cells: list[np.ndarray], n_cells: int, on_exchange=None):
        touching = np.zeros(n_cells, dtype=np.int32)
        for cells in tile_cells:  # one pass a tile
            touching[cells] += 1
        self.cells = np.flatnonzero(touching > 1)  # global index of each slot
        slot_of = np.full(n_cells, -1, dtype=np.int64)
        slot_of[self.cells] = np.arange(self.cells.size)
        self.local = []  # per tile: local indices of its shared cells, in slot order
        self.slots = []  # per tile: their slots
        for cells in tile_cells:
            tile_slots = slot_of[cells]
            self.local.append(np.flatnonzero(tile_slots >= 0))
            self.slots.append(tile_slots[tile_slots >= 0])
        self.bytes_last = 0  # bytes sent and received by the last reduction
        self.on_exchange = on_exchange  # called with each reduction's bytes (a progress bar's)
        self.total = np.zeros(self.cells.size)  # the last reduction's totals, one row a slot

    @property
    def n_shared(self) -> int:
        return int(self.cells.size)

    def zeros(self) -> list[np.ndarray]:
        """Each tile's totals before any sweep: cold messages sum to 0."""
        return [np.zeros(s.size) for s in self.slots]

    def reduce(self, partials: list[np.ndarray]) -> list[np.ndarray]:
        """Each tile's totals on its shared cells from every tile's partial sums there (one row a slot: a value,
        or several, as DD's tallies), added in tile order; `total` keeps every slot's."""
        total = np.zeros((self.n_shared,) + partials[0].shape[1:], dtype=np.result_type(*partials))
        for slots, partial in zip(self.slots, partials):
            total[slots] += partial  # a tile's slots are distinct: no two of its partials meet here
        out = [total[slots] for slots in self.slots]
        self.total = total
        self._count(sum(p.nbytes for p in partials) + sum(o.nbytes for o in out))
        return out

    def _count(self, n_bytes: int) -> None:
        self.bytes_last = n_bytes
        if self.on_exchange is not None:
            self.on_exchange(n_bytes)

    def replay_ism(self, updates: list[tuple[np.ndarray, np.ndarray, np.ndarray]], options) -> np.ndarray:
        """(n_shared,) float32 the ISM's log-odds of the shared cells: every tile's updates there (`Tile.ism`:
        slot, ray key, return or not) applied in the whole graph's ray order by the ISM's own kernel, each
        update as a ray of one edge, so every shared cell is clamped as in one process, bit for bit. A tile names
        a cell by its place among the tile's own shared cells (`Tile.share`'s order), which is `slots[t]`'s."""
        slot = np.concatenate([slots[u[0]] for slots, u in zip(self.slots, updates)])  # a tile's own order: its slots
        key = np.concatenate([u[1] for u in updates])
        occupied = np.concatenate([u[2] for u in updates])
        order = np.argsort(key, kind="stable")  # a ray updates a cell at most once: the ray order is enough
        slot, occupied = slot[order].astype(np.int32), occupied[order]
        ptr = np.arange(slot.size + 1, dtype=np.int64)
        free_end = np.where(occupied, ptr[:-1], ptr[1:])  # a return's update has no free edge before it
        l_occ, l_free, l_min, l_max, prior = options.logodds()
        logodds = np.full(self.n_shared, prior, dtype=np.float32)
        ism_update(ptr, slot, occupied, free_end, np.float32(l_occ), np.float32(l_free), np.float32(l_min),
                   np.float32(l_max), logodds, numba.get_num_threads())
        self._count(sum(s.nbytes + k.nbytes + o.nbytes for s, k, o in updates))
        return logodds
