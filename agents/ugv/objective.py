"""The VPM objective over a planning horizon, evaluated only on the cells a path sees.

Over ticks 1..tq of the extended horizon, the objective is the sum over ticks and free cells of the
latency a robot believes. A cell's latency starts at its believed value `l0`, grows by `rate` up to
`l_max`, and is 0 on ticks when some robot sees it. So a cell's cost depends only on `l0` and the
set of ticks it is seen, kept as a bit mask (bit k = tick k + 1, tq <= 63). A path lowers the
objective by sum_c cost(B_c) - cost(B_c | V_c) over the cells c it sees (V_c: the ticks it sees
them; B_c: the ticks the robots already given paths see them). The work is proportional to the
cells the path sees, never to the map: a path's visits are built from the cells that come into and
go out of view at each unit step (precomputed per cell and direction), and a cell's cost is a few
table lookups per run of unseen ticks.

Cells are indexed by their row in the visibility table (0..n_free-1). The hot kernels take three
groups of arrays one by one, always in this order: the map's `SightArrays` (free_rc, vis_ptr,
vis_idx, step_ptr, step_idx); one round's `Horizon` (prefix, tq, rate, l_max, sat); and reusable
scratch (visits, touched, since: visits all zero and since all -1 between calls). Callers hold the
first two as named tuples, built by name (`SightArrays.of`, `Horizon.build`), and pass them whole
wherever a kernel runs once per path or tree rather than once per cell.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit, prange

from world.sight import Sight, step_direction
from world.visibility import trailing_zeros

# A tick of the horizon, or -1 (a rollout's "seen at" scratch): MAX_TQ fits a byte, and a byte a
# cell is an eighth of the memory the rollout reads for each view it weighs.
TICK = np.int8
# Unit-step directions in (dr, dc), in the order of world.grid's NORTH, SOUTH, EAST, WEST.
_STEPS = ((-1, 0), (1, 0), (0, 1), (0, -1))


# --- Horizon tables and a cell's cost -----------------------------------------------------------


_BLOCK = 1024  # cells horizon_tables fills at a time (8 KB of each row)


@njit(cache=True, nogil=True, parallel=True)
def horizon_tables(l0: np.ndarray, tq: int, rate: float, l_max: float) -> np.ndarray:
    """prefix[k, c]: cell c's summed latency over ticks 1..k if unseen, from l0[c], tick by tick
    as latency grows. Cells are independent: the same for any number of threads.

    Tick-major: the planner reads one item per cell, for cells side by side on the map (a view)
    and often at the same k (cells that came into view together), so neighbours' items share
    cache lines; cell-major, each item was a cache line of its own."""
    n = l0.shape[0]
    prefix = np.empty((tq + 1, n))  # every item is written: no zeroing pass first
    v = np.empty(n)  # each cell's latency at tick k
    for block in prange((n + _BLOCK - 1) // _BLOCK):  # tick by tick within a block of cells,
        lo, hi = block * _BLOCK, min(n, (block + 1) * _BLOCK)  # so that writes run along rows
        for c in range(lo, hi):
            prefix[0, c] = 0.0
            v[c] = l0[c]
        for k in range(1, tq + 1):
            for c in range(lo, hi):
                v[c] = min(l_max, v[c] + rate)
                prefix[k, c] = prefix[k - 1, c] + v[c]
    return prefix


@njit(cache=True, nogil=True)
def saturation(rate: float, l_max: float) -> int:
    """Ticks of growth from 0 that stay at or below l_max."""
    return 1 << 30 if rate <= 0.0 else int(np.floor(l_max / rate))


class Horizon(NamedTuple):
    """One planning round's horizon: the unseen-latency table and how latency grows."""

    prefix: np.ndarray
    """(tq + 1, n_free): see horizon_tables."""
    tq: int
    """Ticks planned, 1..MAX_TQ."""
    rate: float
    """Latency growth per tick."""
    l_max: float
    """Latency cap."""
    sat: int
    """saturation(rate, l_max)."""

    @classmethod
    def build(cls, l0: np.ndarray, tq: int, rate: float, l_max: float) -> Horizon:
        """The horizon of a round that starts from the believed latency `l0` (n_free,)."""
        return cls(horizon_tables(l0, tq, rate, l_max), tq, rate, l_max, saturation(rate, l_max))


class SightArrays(NamedTuple):
    """A map's visibility lists (world.sight.Sight), by name, as the kernels take them."""

    free_rc: np.ndarray
    vis_ptr: np.ndarray
    vis_idx: np.ndarray
    step_ptr: np.ndarray
    step_idx: np.ndarray
    max_step: int
    """The longest enter or leave list of a unit step."""

    @classmethod
    def of(cls, sight: Sight) -> SightArrays:
        return cls(
            free_rc=sight.free_rc,
            vis_ptr=sight.vis_ptr,
            vis_idx=sight.vis_idx,
            step_ptr=sight.step_ptr,
            step_idx=sight.step_idx,
            max_step=sight.max_step,
        )


@njit(cache=True, nogil=True)
def _grown_sum(k: int, rate: float, l_max: float, sat: int) -> float:
    """Summed latency over k ticks after a sighting: rate, 2 rate, ... capped at l_max."""
    m = min(k, sat)
    return rate * m * (m + 1) / 2.0 + (k - m) * l_max


@njit(cache=True, nogil=True)
def _after_first_sighting(
    mask: np.uint64, k: int, tq: int, rate: float, l_max: float, sat: int
) -> float:
    """Summed latency over ticks k+1..tq, given that tick k+1 is seen (scalars only: array
    arguments to an inner kernel cost a refcount round trip per call)."""
    cost = 0.0
    while k < tq:
        k += np.int64(trailing_zeros(~(mask >> np.uint64(k))))  # skip the ticks it is seen
        if k >= tq:
            break
        rest = mask >> np.uint64(k)
        run = tq - k if rest == 0 else min(np.int64(trailing_zeros(rest)), tq - k)
        cost += _grown_sum(run, rate, l_max, sat)
        k += run
    return cost


@njit(cache=True, nogil=True)
def first_unseen(mask: np.uint64, tq: int) -> int:
    """Ticks before the first sighting (tq if never seen)."""
    return tq if mask == 0 else min(np.int64(trailing_zeros(mask)), tq)


@njit(cache=True, nogil=True)
def cell_cost(
    mask: np.uint64, c: int, prefix: np.ndarray, tq: int, rate: float, l_max: float, sat: int
) -> float:
    """Sum over ticks 1..tq of cell c's latency when seen on the ticks set in `mask`."""
    run = first_unseen(mask, tq)
    return prefix[run, c] + _after_first_sighting(mask, run, tq, rate, l_max, sat)


@njit(cache=True, nogil=True)
def cell_gain(base, bits, cost, c, prefix, tq, rate, l_max, sat) -> float:
    """What seeing cell c on the ticks `bits` takes off its cost `cost` = cell_cost(base, c)."""
    merged = base | bits
    if merged == base:
        return 0.0
    r0 = first_unseen(merged, tq)
    return cost - prefix[r0, c] - _after_first_sighting(merged, r0, tq, rate, l_max, sat)


@njit(cache=True, nogil=True)
def base_costs(base: np.ndarray, h: Horizon) -> np.ndarray:
    """cell_cost of every cell seen on the ticks `base` (n_free,) over the horizon `h`."""
    out = np.empty(base.shape[0])
    for c in range(base.shape[0]):
        out[c] = cell_cost(base[c], c, h.prefix, h.tq, h.rate, h.l_max, h.sat)
    return out


@njit(cache=True, nogil=True, parallel=True)
def base_costs_all(bases: np.ndarray, h: Horizon) -> np.ndarray:
    """base_costs of every row of `bases` (S, n_free), the cells shared out among threads (each
    cost is computed alone, so the result does not depend on their number)."""
    sims, n_free = bases.shape
    out = np.empty((sims, n_free))
    for c in prange(n_free):
        for s in range(sims):
            out[s, c] = cell_cost(bases[s, c], c, h.prefix, h.tq, h.rate, h.l_max, h.sat)
    return out


@njit(cache=True, nogil=True)
def base_costs_near(bases, h, grid_index, row, col, reach, out):
    """base_costs_all written into `out` (S, n_free) for the cells at most `reach` rows and
    columns from (row, col) alone; the rest of `out` is left as it was. A walk of a tree grown at
    (row, col) for tq ticks reads the costs of the cells seen from cells at most tq unit moves
    away, so a reach of tq + floor(vision range) holds every cost it reads: at 40 UGVs on
    250x250 that is an eighth of the map, and the rest took 1.4 ms of a 30 ms plan."""
    rows, cols = grid_index.shape
    for r in range(max(0, row - reach), min(rows, row + reach + 1)):
        for c in range(max(0, col - reach), min(cols, col + reach + 1)):
            cell = grid_index[r, c]
            if cell >= 0:
                for s in range(bases.shape[0]):
                    out[s, cell] = cell_cost(bases[s, cell], cell, h.prefix, h.tq, h.rate,
                                             h.l_max, h.sat)  # fmt: skip
    return out


@njit(cache=True, nogil=True)
def latency_after(mask: np.uint64, l0: float, ticks: int, rate: float, l_max: float) -> float:
    """A cell's latency after `ticks` ticks, seen on the ticks set in `mask` (closed form)."""
    low = mask & ((np.uint64(1) << np.uint64(ticks)) - np.uint64(1))
    if low == 0:
        return min(l_max, l0 + ticks * rate)
    last = 0  # bit of the last tick it was seen
    while low >> np.uint64(last + 1):
        last += 1
    return min(l_max, (ticks - 1 - last) * rate)


@njit(cache=True, nogil=True)
def run_bits(first: int, last: int) -> np.uint64:
    """Mask of ticks first+1 .. last+1 (bits first..last)."""
    width = last - first + 1
    ones = (np.uint64(1) << np.uint64(width)) - np.uint64(1) if width < 64 else ~np.uint64(0)
    return ones << np.uint64(first)


# --- A path's visits ----------------------------------------------------------------------------
# Hot kernels take arrays one by one: numba refcounts arrays unpacked from tuples on every call,
# which made these loops several times slower.


@njit(cache=True, nogil=True)
def path_visits(
    path, tq, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, visits, touched, since
) -> int:
    """Fill `visits` with the ticks on which the path sees each cell; list those cells in
    `touched` and return their count. `path[k]` is the cell the robot is on at tick k + 1.

    The cells in view are those of the start; at each unit step some go out of view (their run
    of ticks is recorded) and some come in (their run starts). A step that is not a unit step
    (only in tests) closes every cell in view and opens every cell seen from the new one.
    """
    n = 0
    first = path[0]
    for q in range(vis_ptr[first], vis_ptr[first + 1]):
        since[vis_idx[q]] = 0
    for k in range(1, tq + 1):
        if k < tq:
            a, b = path[k - 1], path[k]
            if a == b:
                continue
            d = step_direction(free_rc, a, b)
        else:
            a, b, d = path[tq - 1], -1, -1  # the end: everything still in view closes
        if d >= 0:
            s = (a * 4 + d) * 2
            lo, hi, src = step_ptr[s + 1], step_ptr[s + 2], step_idx
        else:
            lo, hi, src = vis_ptr[a], vis_ptr[a + 1], vis_idx
        for q in range(lo, hi):  # going out of view after tick k
            c = src[q]
            if visits[c] == 0:
                touched[n] = c
                n += 1
            visits[c] |= run_bits(since[c], k - 1)
            since[c] = -1
        if b < 0:
            break
        if d >= 0:
            lo, hi, src = step_ptr[s], step_ptr[s + 1], step_idx
        else:
            lo, hi, src = vis_ptr[b], vis_ptr[b + 1], vis_idx
        for q in range(lo, hi):  # coming into view at tick k + 1
            since[src[q]] = k
    return n


@njit(cache=True, nogil=True)
def path_gain(
    path,
    free_rc,
    vis_ptr,
    vis_idx,
    step_ptr,
    step_idx,
    base,
    base_cost,
    prefix,
    tq,
    rate,
    l_max,
    sat,
    visits,
    touched,
    since,
) -> float:
    """How much the path lowers the objective given the visits `base` already planned
    (`base_cost[c]` = cell_cost(base[c], c))."""
    n = path_visits(path, tq, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, visits, touched, since)
    gain = 0.0
    for q in range(n):
        c = touched[q]
        gain += cell_gain(base[c], visits[c], base_cost[c], c, prefix, tq, rate, l_max, sat)
        visits[c] = np.uint64(0)
    return gain


@njit(cache=True, nogil=True)
def add_path(
    path,
    free_rc,
    vis_ptr,
    vis_idx,
    step_ptr,
    step_idx,
    base,
    base_cost,
    prefix,
    tq,
    rate,
    l_max,
    sat,
    visits,
    touched,
    since,
) -> None:
    """Commit a path's visits into `base`, keeping `base_cost` in step."""
    n = path_visits(path, tq, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, visits, touched, since)
    for q in range(n):
        c = touched[q]
        merged = base[c] | visits[c]
        if merged != base[c]:
            base[c] = merged
            base_cost[c] = cell_cost(merged, c, prefix, tq, rate, l_max, sat)
        visits[c] = np.uint64(0)


@njit(cache=True, nogil=True)
def or_path(
    path, tq, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, base, visits, touched, since
) -> None:
    """OR a path's visits into `base` (no costs)."""
    n = path_visits(path, tq, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, visits, touched, since)
    for q in range(n):
        c = touched[q]
        base[c] |= visits[c]
        visits[c] = np.uint64(0)


# --- Oracles ------------------------------------------------------------------------------------


def reference_cost(seen_ticks: set[int], l0: float, tq: int, rate: float, l_max: float) -> float:
    """A cell's cost tick by tick (test oracle)."""
    value, total = l0, 0.0
    for tick in range(1, tq + 1):
        value = 0.0 if tick in seen_ticks else min(l_max, value + rate)
        total += value
    return total


def reference_visits(path, sight: Sight) -> dict[int, set[int]]:
    """cell -> ticks the path sees it, straight from the visible lists (test oracle)."""
    out: dict[int, set[int]] = {}
    for k, cell in enumerate(path):
        for c in sight.vis_idx[sight.vis_ptr[cell] : sight.vis_ptr[cell + 1]]:
            out.setdefault(int(c), set()).add(k + 1)
    return out
