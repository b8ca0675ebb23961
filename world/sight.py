"""Visibility as lists: who sees whom, and the change of view with every unit step.

Built from a VisibilityTable. The world's latency field and the UGV planner both walk these
lists: a robot stepping one cell changes only the cells that come into or go out of its view.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from world.visibility import VisibilityTable, trailing_zeros


@njit(cache=True)
def step_direction(free_rc: np.ndarray, a: int, b: int) -> int:
    """0..3 for a unit step north, south, east or west from cell a to cell b, else -1."""
    dr = free_rc[b, 0] - free_rc[a, 0]
    dc = free_rc[b, 1] - free_rc[a, 1]
    if dc == 0 and (dr == -1 or dr == 1):
        return 0 if dr == -1 else 1
    if dr == 0 and (dc == -1 or dc == 1):
        return 2 if dc == 1 else 3
    return -1


@njit(cache=True)
def _expand(masks: np.ndarray, off_lin: np.ndarray, free_lin: np.ndarray, free_index: np.ndarray):
    n = masks.shape[0]
    counts = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        for w in range(masks.shape[1]):
            word = masks[i, w]
            while word:
                counts[i + 1] += 1
                word &= word - np.uint64(1)
    ptr = np.cumsum(counts)
    idx = np.empty(ptr[n], dtype=np.int32)
    for i in range(n):
        q = ptr[i]
        o = free_lin[i]
        for w in range(masks.shape[1]):
            word = masks[i, w]
            while word:
                idx[q] = free_index[o + off_lin[w * 64 + np.int64(trailing_zeros(word))]]
                q += 1
                word &= word - np.uint64(1)
    return ptr, idx


# The four unit steps, in Sight's direction order: north, south, east, west.
STEPS = np.array([[-1, 0], [1, 0], [0, 1], [0, -1]], dtype=np.int64)


def _shifted(offsets: np.ndarray, sign: int) -> np.ndarray:
    """(4, K): for direction d, the index of offset k + sign * STEPS[d] in `offsets`, else -1.

    A cell at offset k from b = a + STEPS[d] is at offset k + STEPS[d] from a (sign +1), and a
    cell at offset k from a is at offset k - STEPS[d] from b (sign -1)."""
    reach = int(np.abs(offsets).max(initial=0)) + 1
    side = 2 * reach + 1
    where = np.full((side, side), -1, dtype=np.int64)
    where[offsets[:, 0] + reach, offsets[:, 1] + reach] = np.arange(len(offsets))
    moved = offsets[None, :, :] + sign * STEPS[:, None, :]  # inside `where`: one cell past reach
    return where[moved[..., 0] + reach, moved[..., 1] + reach]


@njit(cache=True)
def _not_in(row: np.ndarray, other: np.ndarray, shift: np.ndarray) -> int:
    """How many offsets set in `row` map (by `shift`) to no offset set in `other`."""
    n = 0
    for w in range(row.shape[0]):
        word = row[w]
        while word:
            kk = shift[w * 64 + np.int64(trailing_zeros(word))]
            if kk < 0 or not (other[kk >> 6] >> np.uint64(kk & 63)) & np.uint64(1):
                n += 1
            word &= word - np.uint64(1)
    return n


@njit(cache=True)
def _fill_not_in(row, other, shift, origin, off_lin, free_index, out, q) -> None:
    """Write from out[q] on the table rows of those offsets of `row`, seen from cell `origin`."""
    for w in range(row.shape[0]):
        word = row[w]
        while word:
            k = w * 64 + np.int64(trailing_zeros(word))
            kk = shift[k]
            if kk < 0 or not (other[kk >> 6] >> np.uint64(kk & 63)) & np.uint64(1):
                out[q] = free_index[origin + off_lin[k]]
                q += 1
            word &= word - np.uint64(1)


@njit(cache=True)
def _neighbour(free_rc, grid_index, a: int, d: int) -> int:
    r, c = free_rc[a, 0] + STEPS[d, 0], free_rc[a, 1] + STEPS[d, 1]
    if not (0 <= r < grid_index.shape[0] and 0 <= c < grid_index.shape[1]):
        return -1
    return grid_index[r, c]


@njit(cache=True, parallel=True)
def _step_lists(masks, off_lin, free_lin, free_index, free_rc, grid_index, ahead, behind):
    """For each cell and direction: the cells coming into view and going out of view, each list
    in the order of the offsets (as the view lists are). Straight from the bit masks, each cell
    on its own: a step from a to b brings in what b sees at an offset that a, one cell behind,
    does not (`ahead` maps the offset), and takes out what a sees that b does not (`behind`)."""
    n = masks.shape[0]
    counts = np.zeros(n * 8 + 1, dtype=np.int64)
    for a in prange(n):
        for d in range(4):
            b = _neighbour(free_rc, grid_index, a, d)
            if b >= 0:
                s = (a * 4 + d) * 2
                counts[s + 1] = _not_in(masks[b], masks[a], ahead[d])
                counts[s + 2] = _not_in(masks[a], masks[b], behind[d])
    ptr = np.cumsum(counts)
    idx = np.empty(ptr[-1], dtype=np.int32)
    for a in prange(n):
        for d in range(4):
            b = _neighbour(free_rc, grid_index, a, d)
            if b >= 0:
                s = (a * 4 + d) * 2
                _fill_not_in(
                    masks[b], masks[a], ahead[d], free_lin[b], off_lin, free_index, idx, ptr[s]
                )
                _fill_not_in(
                    masks[a], masks[b], behind[d], free_lin[a], off_lin, free_index, idx, ptr[s + 1]
                )
    return ptr, idx


class Sight:
    """Who sees whom on a map, and what comes into and goes out of view with each unit step.

    Cells are table rows (0..n_free-1). `vis_ptr`/`vis_idx` (CSR): the cells each cell sees.
    `step_ptr`/`step_idx` (CSR): for slot (cell * 4 + direction) * 2 the cells coming into view
    when stepping that way, and for the next slot those going out of view; directions are north,
    south, east, west (see `step_direction`).
    """

    def __init__(self, table: VisibilityTable) -> None:
        rows, cols = table.shape
        self.n_free = len(table.free_lin)
        self.free_rc = np.stack([table.free_lin // cols, table.free_lin % cols], axis=1)
        self.grid_index = table.free_index.reshape(rows, cols)
        self.vis_ptr, self.vis_idx = _expand(
            table.masks, table.off_lin, table.free_lin, table.free_index
        )
        self.step_ptr, self.step_idx = _step_lists(
            table.masks,
            table.off_lin,
            table.free_lin,
            table.free_index,
            self.free_rc,
            self.grid_index,
            _shifted(table.offsets, 1),
            _shifted(table.offsets, -1),
        )

    @property
    def max_step(self) -> int:
        """The longest enter or leave list of a unit step."""
        return int(np.diff(self.step_ptr).max()) if len(self.step_ptr) > 1 else 0

    @property
    def arrays(self) -> tuple:
        return (self.free_rc, self.vis_ptr, self.vis_idx, self.step_ptr, self.step_idx)

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays))

    def scratch(self) -> tuple:
        return (
            np.zeros(self.n_free, dtype=np.uint64),
            np.zeros(self.n_free, dtype=np.int64),
            np.full(self.n_free, -1, dtype=np.int64),
        )


# --- Test oracle -------------------------------------------------------------------------------


@njit(cache=True)
def reference_step_lists(free_rc, grid_index, vis_ptr, vis_idx):
    """What `_step_lists` computes, from the cells' view lists: for each cell and direction, each
    cell of one end's list, in its order, that the other end's list lacks (marked in a map-sized
    array). 0.49 s at 250x250 with range 10, against 0.33 s for `_step_lists` on one thread
    and 0.17 s on two."""
    n = free_rc.shape[0]
    rows, cols = grid_index.shape
    steps = np.array([[-1, 0], [1, 0], [0, 1], [0, -1]])
    mark = np.full(n, -1, dtype=np.int64)
    counts = np.zeros(n * 8 + 1, dtype=np.int64)
    for stage in range(2):
        if stage == 1:
            ptr = np.cumsum(counts)
            idx = np.empty(ptr[-1], dtype=np.int32)
            fill = ptr[:-1].copy()
        for a in range(n):
            for d in range(4):
                r, c = free_rc[a, 0] + steps[d, 0], free_rc[a, 1] + steps[d, 1]
                if not (0 <= r < rows and 0 <= c < cols) or grid_index[r, c] < 0:
                    continue
                b = grid_index[r, c]
                s = (a * 4 + d) * 2
                stamp = s
                for q in range(vis_ptr[a], vis_ptr[a + 1]):
                    mark[vis_idx[q]] = stamp
                for q in range(vis_ptr[b], vis_ptr[b + 1]):  # in view from b, not from a
                    x = vis_idx[q]
                    if mark[x] != stamp:
                        if stage == 0:
                            counts[s + 1] += 1
                        else:
                            idx[fill[s]] = x
                            fill[s] += 1
                stamp = s + 1
                for q in range(vis_ptr[b], vis_ptr[b + 1]):
                    mark[vis_idx[q]] = stamp
                for q in range(vis_ptr[a], vis_ptr[a + 1]):  # in view from a, not from b
                    x = vis_idx[q]
                    if mark[x] != stamp:
                        if stage == 0:
                            counts[s + 2] += 1
                        else:
                            idx[fill[s + 1]] = x
                            fill[s + 1] += 1
    return ptr, idx
