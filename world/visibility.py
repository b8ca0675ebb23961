"""Exact occluded, range-limited visibility on the grid, and the per-map table everything hot uses.

Definition (docs/design.md, Visibility): free cell c is visible from free cell o when the
distance between the cell centres is at most the radius and the closed segment joining the centres
touches no closed blocked square; cell (r, c) is the square [c, c+1] x [r, r+1]. Touching a corner
blocks.

Geometry is translation invariant, so for each offset d in the range disk we compute once, with
integer arithmetic, the cells S(d) the segment from a cell centre to the centre of the cell at offset
d touches (relative to the origin). Then c = o + d is visible from o iff every cell of o + S(d) is
free; S(d) always contains d itself, so a blocked target is never visible. Every cell of S(d) lies in
the bounding box of o and o + d, hence inside the map whenever both ends are.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from fractions import Fraction

import numba
import numpy as np
from numba import njit, prange

WORD = 64
# Past this reach a table is built by walking the rays: the shadows' table grows as the fourth
# power of the reach (1.5 MB at 31 cells, 160 MB at 100) and each cell scans its whole square.
SHADOW_REACH_MAX = 31

# Bit counts of a uint64 word, for the kernels here and in world.sight.
if numba.config.DISABLE_JIT:  # the intrinsic only exists compiled; keep kernels runnable as Python

    def trailing_zeros(word):
        word = int(word)
        return (word & -word).bit_length() - 1

    def popcount(word):
        return int(word).bit_count()
else:
    from numba.cpython.unsafe.numbers import trailing_zeros

    @njit(cache=True)
    def popcount(word):
        word = word - ((word >> np.uint64(1)) & np.uint64(0x5555555555555555))
        word = (word & np.uint64(0x3333333333333333)) + (
            (word >> np.uint64(2)) & np.uint64(0x3333333333333333)
        )
        word = (word + (word >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
        return (word * np.uint64(0x0101010101010101)) >> np.uint64(56)


@functools.lru_cache(maxsize=32)
def disk_offsets(radius: float) -> np.ndarray:
    """(K, 2) int64 offsets (dr, dc) with dr^2 + dc^2 <= radius^2, decided exactly, row-major.

    The radius is taken as the exact binary value of the float, so 5.0 includes (3, 4) and (5, 0).
    """
    if not radius >= 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    r2 = Fraction(radius) ** 2
    reach = int(np.floor(radius))
    rows = []
    for dr in range(-reach, reach + 1):
        for dc in range(-reach, reach + 1):
            if dr * dr + dc * dc <= r2:
                rows.append((dr, dc))
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


@njit(cache=True)
def _segment_touches_cell(dr: int, dc: int, cr: int, cc: int) -> bool:
    """Does the closed segment from the origin cell's centre to cell (dr, dc)'s centre touch the
    closed square of cell (cr, cc)? Only called for cells inside the segment's row/col bounding
    range, where the projections on both axes overlap, so the separating-axis test reduces to the
    segment's normal: the square's corners must not lie strictly on one side of the line.

    Coordinates are doubled so every centre and corner is an integer: the origin's centre is (1, 1)
    in (x, y) = (col, row), and cell (cr, cc) spans [2cc, 2cc + 2] x [2cr, 2cr + 2].
    """
    lo = 1 << 62
    hi = -(1 << 62)
    for y in (2 * cr, 2 * cr + 2):
        for x in (2 * cc, 2 * cc + 2):
            side = (x - 1) * dr - (y - 1) * dc
            lo = min(lo, side)
            hi = max(hi, side)
    return lo <= 0 <= hi


@njit(cache=True)
def _ray_cells(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of S(d) for every offset d (origin excluded), nearest cells first for early exit."""
    k = offsets.shape[0]
    counts = np.zeros(k + 1, dtype=np.int64)
    # First pass sizes, second pass fills; candidate cells are the bounding box of both ends.
    for pass_no in range(2):
        if pass_no == 1:
            ptr = np.zeros(k + 1, dtype=np.int64)
            for i in range(k):
                ptr[i + 1] = ptr[i] + counts[i]
            cells = np.empty((ptr[k], 2), dtype=np.int64)
        for i in range(k):
            dr, dc = offsets[i, 0], offsets[i, 1]
            n = 0
            for cr in range(min(0, dr), max(0, dr) + 1):
                for cc in range(min(0, dc), max(0, dc) + 1):
                    if (cr != 0 or cc != 0) and _segment_touches_cell(dr, dc, cr, cc):
                        if pass_no == 1:
                            cells[ptr[i] + n, 0] = cr
                            cells[ptr[i] + n, 1] = cc
                        n += 1
            if pass_no == 0:
                counts[i] = n
            else:
                seg = cells[ptr[i] : ptr[i + 1]]
                order = np.argsort(seg[:, 0] ** 2 + seg[:, 1] ** 2, kind="mergesort")
                cells[ptr[i] : ptr[i + 1]] = seg[order]
    return ptr, cells


@njit(cache=True)
def _segment_clear(occ: np.ndarray, r0: int, c0: int, dr: int, dc: int) -> bool:
    """Does the closed segment from cell (r0, c0)'s centre to (r0 + dr, c0 + dc)'s miss every
    blocked cell but the origin? The same test as S(d)'s, for one segment: only cells in its
    bounding box can touch it."""
    for cr in range(min(0, dr), max(0, dr) + 1):
        for cc in range(min(0, dc), max(0, dc) + 1):
            blocked = (cr != 0 or cc != 0) and occ[r0 + cr, c0 + cc]
            if blocked and _segment_touches_cell(dr, dc, cr, cc):
                return False
    return True


def line_of_sight(occupancy: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """Cell b is visible from free cell a at any range: the visibility of docs/design.md for one
    pair, without building the disk (`visible_mask(occ, a, |ab|)[b]`, at a fraction of the cost)."""
    occ = _check_grid(occupancy)
    r0, c0 = _check_origin(occ, a)
    r1, c1 = int(b[0]), int(b[1])
    if not (0 <= r1 < occ.shape[0] and 0 <= c1 < occ.shape[1]):
        raise ValueError(f"cell {b} lies outside the {occ.shape[0]}x{occ.shape[1]} map")
    return bool(_segment_clear(occ, r0, c0, r1 - r0, c1 - c0))


@functools.lru_cache(maxsize=32)
def _rays(radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    offsets = disk_offsets(radius)
    ptr, cells = _ray_cells(offsets)
    return offsets, ptr, cells


@njit(cache=True)
def _ray_clear(
    occ: np.ndarray, r0: int, c0: int, k: int, ptr: np.ndarray, cells: np.ndarray
) -> bool:
    """Is every cell of S(offset k), placed at origin (r0, c0), free? The caller has checked that the
    target lies inside the map, so every cell of S lies inside it too."""
    for j in range(ptr[k], ptr[k + 1]):
        if occ[r0 + cells[j, 0], c0 + cells[j, 1]]:
            return False
    return True


@njit(cache=True)
def _visible_from(
    occ: np.ndarray, r0: int, c0: int, offsets: np.ndarray, ptr: np.ndarray, cells: np.ndarray
) -> np.ndarray:
    rows, cols = occ.shape
    out = np.zeros((rows, cols), dtype=np.bool_)
    for k in range(offsets.shape[0]):
        r, c = r0 + offsets[k, 0], c0 + offsets[k, 1]
        if 0 <= r < rows and 0 <= c < cols and _ray_clear(occ, r0, c0, k, ptr, cells):
            out[r, c] = True
    return out


@njit(cache=True, parallel=True)
def _build_masks_by_rays(
    occ: np.ndarray, free_lin: np.ndarray, offsets: np.ndarray, ptr: np.ndarray, cells: np.ndarray
) -> np.ndarray:
    """Bit k of row i says whether offset k is visible from free cell i (bit-packed, 64 a word):
    each offset's S(d) walked until a blocked cell. What `_build_masks` computes, by the
    definition's own steps: the tables past SHADOW_REACH_MAX, and `_build_masks`'s oracle in the
    tests (0.33 s at 250x250, range 10, one thread, against 0.077 s)."""
    rows, cols = occ.shape
    k_total = offsets.shape[0]
    words = (k_total + WORD - 1) // WORD
    masks = np.zeros((free_lin.shape[0], words), dtype=np.uint64)
    for i in prange(free_lin.shape[0]):
        r0, c0 = free_lin[i] // cols, free_lin[i] % cols
        for k in range(k_total):
            r, c = r0 + offsets[k, 0], c0 + offsets[k, 1]
            if 0 <= r < rows and 0 <= c < cols and _ray_clear(occ, r0, c0, k, ptr, cells):
                masks[i, k // WORD] |= np.uint64(1) << np.uint64(k % WORD)
    return masks


@njit(cache=True)
def _shadow_masks(k_total: int, ptr: np.ndarray, cells: np.ndarray, reach: int) -> np.ndarray:
    """(side * side, words) with side = 2 * reach + 1: for the cell at offset e (row-major in the
    disk's bounding square), the offsets d whose S(d) holds e, which a block at e hides."""
    side = 2 * reach + 1
    shadows = np.zeros((side * side, (k_total + WORD - 1) // WORD), dtype=np.uint64)
    for k in range(k_total):
        for j in range(ptr[k], ptr[k + 1]):
            e = (cells[j, 0] + reach) * side + cells[j, 1] + reach
            shadows[e, k // WORD] |= np.uint64(1) << np.uint64(k % WORD)
    return shadows


@njit(cache=True, parallel=True)
def _build_masks(
    occ: np.ndarray, free_lin: np.ndarray, offsets: np.ndarray, ptr: np.ndarray, cells: np.ndarray
) -> np.ndarray:
    """Bit k of row i says whether offset k is visible from free cell i (bit-packed, 64 a word).

    Offset d is visible when it lies on the map and no cell of S(d) is blocked, and every S(d)
    lies in the disk's bounding square. So a cell's row is its offsets on the map, less the
    shadows (`_shadow_masks`) of the blocked cells in its square: a few word operations for
    each blocked cell near it, instead of a walk along each of the disk's rays."""
    rows, cols = occ.shape
    k_total = offsets.shape[0]
    words = (k_total + WORD - 1) // WORD
    reach = 0
    for k in range(k_total):
        reach = max(reach, abs(offsets[k, 0]), abs(offsets[k, 1]))
    side = 2 * reach + 1
    shadows = _shadow_masks(k_total, ptr, cells, reach)
    whole = np.zeros(words, dtype=np.uint64)  # every offset
    for k in range(k_total):
        whole[k // WORD] |= np.uint64(1) << np.uint64(k % WORD)
    masks = np.zeros((free_lin.shape[0], words), dtype=np.uint64)
    for i in prange(free_lin.shape[0]):
        r0, c0 = free_lin[i] // cols, free_lin[i] % cols
        row = masks[i]
        if reach <= r0 < rows - reach and reach <= c0 < cols - reach:
            row[:] = whole
        else:  # near an edge: only the offsets on the map
            for k in range(k_total):
                r, c = r0 + offsets[k, 0], c0 + offsets[k, 1]
                if 0 <= r < rows and 0 <= c < cols:
                    row[k // WORD] |= np.uint64(1) << np.uint64(k % WORD)
        for er in range(max(-reach, -r0), min(reach, rows - 1 - r0) + 1):
            for ec in range(max(-reach, -c0), min(reach, cols - 1 - c0) + 1):
                if occ[r0 + er, c0 + ec]:
                    shadow = shadows[(er + reach) * side + ec + reach]
                    for w in range(words):
                        row[w] &= ~shadow[w]
    return masks


@njit(cache=True)
def _mark_visible(
    masks: np.ndarray,
    free_index: np.ndarray,
    origins_lin: np.ndarray,
    off_lin: np.ndarray,
    out_flat: np.ndarray,
) -> None:
    """Set out_flat[cell] for every cell visible from any origin (linear grid indices)."""
    for o in origins_lin:
        row = masks[free_index[o]]
        for w in range(row.shape[0]):
            word = row[w]
            while word:
                out_flat[o + off_lin[w * WORD + trailing_zeros(word)]] = True
                word &= word - np.uint64(1)


def _check_grid(occupancy: np.ndarray) -> np.ndarray:
    occ = np.asarray(occupancy)
    if occ.ndim != 2 or occ.dtype != np.bool_:
        raise ValueError(
            f"occupancy must be a 2-D bool array, got {occ.dtype} with shape {occ.shape}"
        )
    return np.ascontiguousarray(occ)


def _check_origin(occ: np.ndarray, origin) -> tuple[int, int]:
    r, c = (int(v) for v in origin)
    if not (0 <= r < occ.shape[0] and 0 <= c < occ.shape[1]):
        raise ValueError(f"origin {(r, c)} is outside the {occ.shape[0]}x{occ.shape[1]} map")
    if occ[r, c]:
        raise ValueError(f"origin {(r, c)} is a blocked cell")
    return r, c


def visible_mask(occupancy: np.ndarray, origin: tuple[int, int], radius: float) -> np.ndarray:
    """Cells visible from free cell `origin` within `radius` (docs/design.md, Visibility), same
    shape as the map."""
    occ = _check_grid(occupancy)
    r0, c0 = _check_origin(occ, origin)
    offsets, ptr, cells = _rays(float(radius))
    return _visible_from(occ, r0, c0, offsets, ptr, cells)


@dataclass(frozen=True, eq=False)
class VisibilityTable:
    """For every free cell, which offsets of the range disk it sees, as bit-packed masks.

    `masks[free_index[r * cols + c]]` is the row of cell (r, c); bit k refers to `offsets[k]`.
    """

    occupancy: np.ndarray
    radius: float
    offsets: np.ndarray  # (K, 2) int64
    off_lin: np.ndarray  # (K,) int64: dr * cols + dc
    free_lin: np.ndarray  # (N,) int64 linear index of each free cell
    free_index: np.ndarray  # (rows * cols,) int64: row of masks, -1 for blocked
    masks: np.ndarray  # (N, ceil(K / 64)) uint64

    @classmethod
    def build(cls, occupancy: np.ndarray, radius: float) -> VisibilityTable:
        occ = _check_grid(occupancy)
        offsets, ptr, cells = _rays(float(radius))
        cols = occ.shape[1]
        free_lin = np.flatnonzero(~occ.ravel()).astype(np.int64)
        free_index = np.full(occ.size, -1, dtype=np.int64)
        free_index[free_lin] = np.arange(len(free_lin))
        by_shadows = np.floor(radius) <= SHADOW_REACH_MAX
        build_masks = _build_masks if by_shadows else _build_masks_by_rays
        masks = build_masks(occ, free_lin, offsets, ptr, cells)
        off_lin = offsets[:, 0] * cols + offsets[:, 1]
        occ = occ.copy()
        occ.flags.writeable = False
        return cls(occ, float(radius), offsets, off_lin, free_lin, free_index, masks)

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape

    @property
    def nbytes(self) -> int:
        """Memory held by the table's arrays (the map itself excluded)."""
        arrays = (self.offsets, self.off_lin, self.free_lin, self.free_index, self.masks)
        return int(sum(a.nbytes for a in arrays))

    def linear(self, positions: np.ndarray) -> np.ndarray:
        """Linear indices of (N, 2) positions, each checked to be a free cell of this map."""
        pos = np.asarray(positions, dtype=np.int64).reshape(-1, 2)
        rows, cols = self.shape
        if pos.size and (pos.min() < 0 or (pos[:, 0] >= rows).any() or (pos[:, 1] >= cols).any()):
            raise ValueError(f"positions outside the {rows}x{cols} map: {pos.tolist()}")
        lin = pos[:, 0] * cols + pos[:, 1]
        if (self.free_index[lin] < 0).any():
            raise ValueError(
                f"positions on blocked cells: {pos[self.free_index[lin] < 0].tolist()}"
            )
        return lin

    def union(self, positions: np.ndarray) -> np.ndarray:
        """Bool map of the cells visible from any of the (N, 2) positions."""
        out = np.zeros(self.occupancy.size, dtype=np.bool_)
        _mark_visible(self.masks, self.free_index, self.linear(positions), self.off_lin, out)
        return out.reshape(self.shape)

    def mask(self, origin: tuple[int, int]) -> np.ndarray:
        """Bool map of the cells visible from one free cell."""
        return self.union(np.asarray(origin).reshape(1, 2))


# --- Test oracle -------------------------------------------------------------------------------


def _segment_meets_square(p0, p1, x0, x1, y0, y1) -> bool:
    """Liang-Barsky clipping in exact rationals: does the closed segment p0-p1 meet the closed box?"""
    t_lo, t_hi = Fraction(0), Fraction(1)
    for start, delta, lo, hi in ((p0[0], p1[0] - p0[0], x0, x1), (p0[1], p1[1] - p0[1], y0, y1)):
        if delta == 0:
            if not lo <= start <= hi:
                return False
            continue
        ta, tb = (lo - start) / delta, (hi - start) / delta
        if ta > tb:
            ta, tb = tb, ta
        t_lo, t_hi = max(t_lo, ta), min(t_hi, tb)
        if t_lo > t_hi:
            return False
    return True


def reference_visible_mask(
    occupancy: np.ndarray, origin: tuple[int, int], radius: float
) -> np.ndarray:
    """Plain-Python statement of the definition, independent of the fast path (the test oracle)."""
    occ = np.asarray(occupancy, dtype=bool)
    rows, cols = occ.shape
    r0, c0 = int(origin[0]), int(origin[1])
    if occ[r0, c0]:
        raise ValueError(f"origin {(r0, c0)} is a blocked cell")
    r2 = Fraction(radius) ** 2
    half = Fraction(1, 2)
    p0 = (c0 + half, r0 + half)  # (x, y)
    reach = int(radius) + 1
    out = np.zeros((rows, cols), dtype=bool)
    for r in range(max(0, r0 - reach), min(rows, r0 + reach + 1)):
        for c in range(max(0, c0 - reach), min(cols, c0 + reach + 1)):
            if occ[r, c] or (r - r0) ** 2 + (c - c0) ** 2 > r2:
                continue
            p1 = (c + half, r + half)
            # Squares outside the segment's bounding box cannot meet it; test all the others.
            out[r, c] = not any(
                _segment_meets_square(p0, p1, bc, bc + 1, br, br + 1)
                for br in range(min(r, r0) - 1, max(r, r0) + 2)
                for bc in range(min(c, c0) - 1, max(c, c0) + 2)
                if 0 <= br < rows and 0 <= bc < cols and occ[br, bc]
            )
    return out
