"""Visibility as lists: who sees whom, and the change of view with every unit step.

Built from a VisibilityTable. The world's latency field and the UGV planner both walk these
lists: a robot stepping one cell changes only the cells that come into or go out of its view.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from world.grid import DELTAS
from world.visibility import VisibilityTable, popcount, trailing_zeros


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
    # (One thread: in parallel it took 0.045 s against 0.06 at 250x250, and a parallel kernel
    # takes longer to load from numba's cache, on every map.)
    n = masks.shape[0]
    counts = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        for w in range(masks.shape[1]):
            counts[i + 1] += np.int64(popcount(masks[i, w]))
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


# The four unit steps, in Sight's direction order: north, south, east, west (world.grid's moves
# but STAY, in their order; Sight numbers them from 0).
STEPS = np.ascontiguousarray(DELTAS[1:])
# The step lists are made from each cell's view as a square of rows of bits, a row to a 64-bit
# word: offset column dc at bit dc + reach + 1, so 2 * reach + 1 bits from bit 1, a reach of at
# most 31 cells. A bit that a one-cell shift moves out of the word, or into bit 0, stands for a
# column the other square never has, so no other spare bit is needed. Beyond that reach the lists
# come from the view lists (reference_step_lists: the same lists, slower).
GRID_REACH_MAX = 31


@njit(cache=True)
def _new_row(squares: np.ndarray, x: int, y: int, row: int, dr: int, dc: int) -> np.uint64:
    """Row `row` of cell x's square less what cell y sees of it, x lying at offset (dr, dc)
    from y: y's row `row + dr` (none past its square's rows), shifted `dc` columns."""
    word = squares[x, row]
    if not 0 <= row + dr < squares.shape[1]:
        return word
    seen = squares[y, row + dr]
    if dc == 1:
        seen = seen >> np.uint64(1)
    elif dc == -1:
        seen = seen << np.uint64(1)
    return word & ~seen


@njit(cache=True)
def _neighbour(free_rc, grid_index, a: int, d: int) -> int:
    r, c = free_rc[a, 0] + STEPS[d, 0], free_rc[a, 1] + STEPS[d, 1]
    if not (0 <= r < grid_index.shape[0] and 0 <= c < grid_index.shape[1]):
        return -1
    return grid_index[r, c]


@njit(cache=True)
def _new_in(squares, x: int, y: int, dr: int, dc: int) -> int:
    """How many cells x sees that y does not, x lying at offset (dr, dc) from y."""
    n = 0
    for row in range(squares.shape[1]):
        n += np.int64(popcount(_new_row(squares, x, y, row, dr, dc)))
    return n


@njit(cache=True)
def _fill_new_in(squares, x, y, dr, dc, origin, cols, reach, free_index, out, q) -> None:
    """Write from out[q] on the table rows of the cells x (at linear index `origin`) sees that
    y does not, in the order of the offsets (row by row, west to east)."""
    for row in range(squares.shape[1]):
        word = _new_row(squares, x, y, row, dr, dc)
        while word:
            col = np.int64(trailing_zeros(word)) - reach - 1
            out[q] = free_index[origin + (row - reach) * cols + col]
            q += 1
            word &= word - np.uint64(1)


@njit(cache=True, parallel=True)
def _step_lists(masks, offsets, free_lin, free_index, free_rc, grid_index, reach):
    """For each cell and direction: the cells coming into view and going out of view, each list
    in the order of the offsets (as the view lists are). Each cell's view is first laid out as a
    square of bit rows (row dr + reach has bit dc + reach + 1 set when the cell sees offset
    (dr, dc)). A step from a to b brings in what b sees that a, one cell behind it, does not, and
    takes out what a sees that b does not: row by row, one square shifted by the step."""
    assert reach <= GRID_REACH_MAX  # a row and its shift in one word
    n = masks.shape[0]
    cols = grid_index.shape[1]
    squares = np.zeros((n, 2 * reach + 1), dtype=np.uint64)
    for i in prange(n):
        for w in range(masks.shape[1]):
            word = masks[i, w]
            while word:
                k = w * 64 + np.int64(trailing_zeros(word))
                bit = np.uint64(offsets[k, 1] + reach + 1)
                squares[i, offsets[k, 0] + reach] |= np.uint64(1) << bit
                word &= word - np.uint64(1)
    counts = np.zeros(n * 8 + 1, dtype=np.int64)
    for a in prange(n):
        for d in range(4):
            b = _neighbour(free_rc, grid_index, a, d)
            if b >= 0:
                s = (a * 4 + d) * 2
                counts[s + 1] = _new_in(squares, b, a, STEPS[d, 0], STEPS[d, 1])
                counts[s + 2] = _new_in(squares, a, b, -STEPS[d, 0], -STEPS[d, 1])
    ptr = np.cumsum(counts)
    idx = np.empty(ptr[-1], dtype=np.int32)
    for a in prange(n):
        for d in range(4):
            b = _neighbour(free_rc, grid_index, a, d)
            if b >= 0:
                s = (a * 4 + d) * 2
                dr, dc = STEPS[d, 0], STEPS[d, 1]
                origin_a, origin_b = free_lin[a], free_lin[b]
                _fill_new_in(squares, b, a, dr, dc, origin_b, cols, reach, free_index, idx, ptr[s])
                _fill_new_in(
                    squares, a, b, -dr, -dc, origin_a, cols, reach, free_index, idx, ptr[s + 1]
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
        reach = int(np.floor(table.radius))
        if reach <= GRID_REACH_MAX:
            lists = _step_lists(
                table.masks,
                table.offsets,
                table.free_lin,
                table.free_index,
                self.free_rc,
                self.grid_index,
                reach,
            )
        else:
            lists = reference_step_lists(self.free_rc, self.grid_index, self.vis_ptr, self.vis_idx)
        self.step_ptr, self.step_idx = lists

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
    array). Sight uses it past GRID_REACH_MAX. At 250x250 with range 10 it takes 0.49 s, and
    `_step_lists` 0.11 s on one thread (0.06 s on two)."""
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
