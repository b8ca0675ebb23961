"""Latency dynamics (docs/design.md, Latency) and the average-latency objective.

A latency map is a float64 array shaped like the map, blocked cells at 0. Each tick every free
cell grows by `rate` up to `l_max`, then every cell visible from some UGV is set to 0.
`step_latency` states this in numpy (the oracle); `LatencyField` keeps the truth of a run and
agrees with it bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from world.errors import ParamError
from world.sight import Sight, step_direction
from world.visibility import VisibilityTable


@dataclass(frozen=True)
class LatencyParams:
    l_max: float = 1.0
    initial: float = 1.0
    rate: float = 0.02

    def __post_init__(self) -> None:
        if not self.l_max > 0:
            raise ParamError(f"l_max must be > 0, got {self.l_max}")
        if not 0 <= self.initial <= self.l_max:
            raise ParamError(f"initial must be in [0, l_max={self.l_max}], got {self.initial}")
        if not self.rate >= 0:
            raise ParamError(f"rate must be >= 0, got {self.rate}")


def initial_latency(occupancy: np.ndarray, params: LatencyParams) -> np.ndarray:
    """Every free cell at `initial`, blocked cells at 0."""
    return np.where(occupancy, 0.0, params.initial)


def step_latency(
    latency: np.ndarray, visible: np.ndarray, occupancy: np.ndarray, params: LatencyParams
) -> np.ndarray:
    """One tick of latency, as the definition says it (reference implementation)."""
    grown = np.minimum(latency + params.rate, params.l_max)
    return np.where(occupancy | visible, 0.0, grown)


def average_latency(latency: np.ndarray, occupancy: np.ndarray) -> float:
    """Mean latency over the free cells."""
    return float(latency[~occupancy].mean())


def ramp(start: float, params: LatencyParams) -> np.ndarray:
    """Latency after k = 0, 1, ... ticks unseen, from `start`, by repeated addition exactly as
    the definition grows it, up to the first value that never changes again."""
    values = [float(start)]
    while True:
        nxt = min(values[-1] + params.rate, params.l_max)
        if nxt == values[-1]:
            return np.array(values)
        values.append(nxt)


@njit(cache=True)
def _move_views(
    old, new, t, life, free_rc, vis_ptr, vis_idx, step_ptr, step_idx, viewers, seen, cnt, totals
) -> None:
    """Every UGV moved from old[u] to new[u] (table rows; -1: not on the map before) at tick t.

    A unit step touches only the cells coming into and going out of view; any other move
    leaves the whole old view and enters the whole new one. Entering cells leave their latency
    bucket; a cell no one sees any more was last seen at t - 1. (The bodies are written out
    here rather than in helpers: array arguments to an inner kernel are refcounted per call.)
    """
    for u in range(old.shape[0]):  # entering first, so a cell handed over stays in view
        a, b = old[u], new[u]
        if a == b:
            continue
        d = step_direction(free_rc, a, b) if a >= 0 else -1
        if d >= 0:
            s = (a * 4 + d) * 2
            lo, hi, src = step_ptr[s], step_ptr[s + 1], step_idx
        else:
            lo, hi, src = vis_ptr[b], vis_ptr[b + 1], vis_idx
        for q in range(lo, hi):
            c = src[q]
            if viewers[c] == 0:
                last = seen[c]
                if last < 0:
                    totals[1] -= 1  # never seen until now
                elif last <= t - life:
                    totals[0] -= 1  # already at its final value
                else:
                    cnt[last] -= 1
            viewers[c] += 1
    for u in range(old.shape[0]):
        a, b = old[u], new[u]
        if a == b or a < 0:
            continue
        d = step_direction(free_rc, a, b)
        if d >= 0:
            s = (a * 4 + d) * 2
            lo, hi, src = step_ptr[s + 1], step_ptr[s + 2], step_idx
        else:
            lo, hi, src = vis_ptr[a], vis_ptr[a + 1], vis_idx
        for q in range(lo, hi):
            c = src[q]
            viewers[c] -= 1
            if viewers[c] == 0:
                seen[c] = t - 1
                if life <= 1:
                    totals[0] += 1
                else:
                    cnt[t - 1] += 1


@njit(cache=True)
def _tick(
    t,
    positions,
    lin,
    free_index,
    life,
    free_rc,
    vis_ptr,
    vis_idx,
    step_ptr,
    step_idx,
    viewers,
    seen,
    cnt,
    totals,
    grown,
    initial_grown,
) -> float:
    """One whole tick in one call: age the buckets, move the views, return the latency sum.
    `positions` (table rows) is updated in place to the new positions `lin` (linear indices)."""
    if t - life >= 0:  # that bucket's cells reach their final value now
        totals[0] += cnt[t - life]
        cnt[t - life] = 0
    new = np.empty_like(positions)
    for u in range(lin.shape[0]):
        new[u] = free_index[lin[u]]
    _move_views(
        positions,
        new,
        t,
        life,
        free_rc,
        vis_ptr,
        vis_idx,
        step_ptr,
        step_idx,
        viewers,
        seen,
        cnt,
        totals,
    )
    positions[:] = new
    return _latency_sum(t, cnt, totals, life, grown, initial_grown)


@njit(cache=True)
def _latency_sum(t, cnt, totals, life, grown, initial_grown) -> float:
    """Summed latency of the free cells at tick t from the bucket counts."""
    total = 0.0
    for s in range(max(0, t - life + 1), t):
        total += cnt[s] * grown[t - s]
    total += totals[0] * grown[life]
    total += totals[1] * initial_grown[min(t, initial_grown.shape[0] - 1)]
    return total


@njit(cache=True)
def _materialise(t, viewers, seen, life, grown, initial_grown, free_lin, out) -> None:
    for c in range(viewers.shape[0]):
        if viewers[c] > 0:
            v = 0.0
        elif seen[c] < 0:
            v = initial_grown[min(t, initial_grown.shape[0] - 1)]
        else:
            v = grown[min(t - seen[c], life)]
        out[free_lin[c]] = v


class LatencyField:
    """The true latency of a map, advanced each tick from where the UGVs stand.

    It is stored lazily: for every free cell, how many UGVs see it now and the last tick it was
    seen. A cell's latency is then 0 in view, else the value reached after (now - last seen)
    ticks of growth, read from a table grown by repeated addition, so it equals the definition's
    tick-by-tick value bit for bit. Cells are counted by last-seen tick, so the average needs no
    pass over the map, and a tick costs only the cells that come into or go out of view.
    """

    def __init__(
        self, table: VisibilityTable, params: LatencyParams, sight: Sight | None = None
    ) -> None:
        self.table = table
        self.params = params
        self.sight = sight or Sight(table)
        self.n_free = len(table.free_lin)
        self.grown = ramp(0.0, params)
        self.initial_grown = ramp(params.initial, params)
        self.life = max(1, len(self.grown) - 1)  # ticks after a sighting to reach the final value
        if len(self.grown) <= self.life:
            self.grown = np.append(self.grown, self.grown[-1])
        self.viewers = np.zeros(self.n_free, dtype=np.int32)
        self.seen = np.full(self.n_free, -1, dtype=np.int64)
        self.cnt = np.zeros(1024, dtype=np.int64)  # cells by last-seen tick (live buckets only)
        self.totals = np.array([0, self.n_free], dtype=np.int64)  # saturated, never seen
        self.positions = np.zeros(0, dtype=np.int64)
        self.tick_no = 0
        self._sum = float(self.n_free * params.initial)
        self._values: np.ndarray | None = None

    def __getstate__(self) -> dict:
        """A checkpoint's copy: without the materialised map (a cache) and with only the live
        buckets of `cnt`, so its size does not grow with the tick. Every bucket up to
        `tick_no - life` has been folded into `totals` (and zeroed), none past `tick_no` is used."""
        state = dict(self.__dict__, _values=None)
        start = max(0, self.tick_no - self.life + 1)
        state["cnt"] = (len(self.cnt), start, self.cnt[start : self.tick_no + 1].copy())
        return state

    def __setstate__(self, state: dict) -> None:
        size, start, live = state["cnt"]
        cnt = np.zeros(size, dtype=np.int64)
        cnt[start : start + len(live)] = live
        self.__dict__.update(state, cnt=cnt)

    def observe(self, positions: np.ndarray) -> None:
        """Tick 0: the cells visible from the starting `positions` are 0; nothing grows."""
        rows = self.table.free_index[self.table.linear(positions)]
        self._apply(np.full(len(rows), -1, dtype=np.int64), rows)

    def tick(self, positions: np.ndarray) -> None:
        """Advance one tick with the UGVs now at `positions`."""
        self.tick_linear(self.table.linear(positions))

    def tick_linear(self, lin: np.ndarray) -> None:
        """`tick` for positions already given as checked linear indices (the hot path)."""
        self.tick_no += 1
        if self.tick_no >= len(self.cnt):
            self.cnt = np.concatenate([self.cnt, np.zeros_like(self.cnt)])
        if len(self.positions) != len(lin):  # no start observed: every UGV enters the map now
            self.positions = np.full(len(lin), -1, dtype=np.int64)
        sg = self.sight
        self._sum = _tick(
            self.tick_no,
            self.positions,
            lin,
            self.table.free_index,
            self.life,
            sg.free_rc,
            sg.vis_ptr,
            sg.vis_idx,
            sg.step_ptr,
            sg.step_idx,
            self.viewers,
            self.seen,
            self.cnt,
            self.totals,
            self.grown,
            self.initial_grown,
        )
        self._values = None

    def _apply(self, old: np.ndarray, new: np.ndarray) -> None:
        sg = self.sight
        _move_views(
            old,
            new,
            self.tick_no,
            self.life,
            sg.free_rc,
            sg.vis_ptr,
            sg.vis_idx,
            sg.step_ptr,
            sg.step_idx,
            self.viewers,
            self.seen,
            self.cnt,
            self.totals,
        )
        self.positions = new.astype(np.int64)
        self._sum = _latency_sum(
            self.tick_no, self.cnt, self.totals, self.life, self.grown, self.initial_grown
        )
        self._values = None

    def average(self) -> float:
        return float(self._sum / self.n_free)

    @property
    def values(self) -> np.ndarray:
        """The latency map now (float64, blocked cells 0), materialised on demand."""
        if self._values is None:
            out = np.zeros(self.table.occupancy.size)
            _materialise(
                self.tick_no,
                self.viewers,
                self.seen,
                self.life,
                self.grown,
                self.initial_grown,
                self.table.free_lin,
                out,
            )
            self._values = out.reshape(self.table.shape)
            self._values.flags.writeable = False
        return self._values
