"""Latency dynamics (DESIGN section 1) and the average-latency objective.

A latency field is a float64 array shaped like the map; blocked cells hold 0 and never change, so
sums over the whole array are sums over free cells. Each tick every free cell grows by `rate` up to
`l_max`, then every cell visible from some UGV is set to 0. `step_latency` states this in numpy (the
oracle); `tick_latency` does the same in one compiled pass over the visibility table, bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from world.visibility import WORD, VisibilityTable, trailing_zeros


@dataclass(frozen=True)
class LatencyParams:
    l_max: float = 1.0
    initial: float = 1.0
    rate: float = 0.02

    def __post_init__(self) -> None:
        if not self.l_max > 0:
            raise ValueError(f"l_max must be > 0, got {self.l_max}")
        if not 0 <= self.initial <= self.l_max:
            raise ValueError(f"initial must be in [0, l_max={self.l_max}], got {self.initial}")
        if not self.rate >= 0:
            raise ValueError(f"rate must be >= 0, got {self.rate}")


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


@njit(cache=True)
def _tick(
    lat: np.ndarray,
    free: np.ndarray,
    masks: np.ndarray,
    free_index: np.ndarray,
    origins_lin: np.ndarray,
    off_lin: np.ndarray,
    rate: float,
    l_max: float,
) -> None:
    # `free` is 1.0 on free cells and 0.0 on blocked ones: multiplying keeps blocked cells at 0
    # without a branch, so the loop vectorises.
    for i in range(lat.shape[0]):
        lat[i] = min(lat[i] + rate, l_max) * free[i]
    for o in origins_lin:
        row = masks[free_index[o]]
        for w in range(row.shape[0]):
            word = row[w]
            while word:
                lat[o + off_lin[w * WORD + trailing_zeros(word)]] = 0.0
                word &= word - np.uint64(1)


class LatencyField:
    """The true latency of a map, updated in place each tick from UGV positions."""

    def __init__(self, table: VisibilityTable, params: LatencyParams) -> None:
        self.table = table
        self.params = params
        self._free = (~table.occupancy.ravel()).astype(np.float64)
        self.values = initial_latency(table.occupancy, params)

    def observe(self, positions: np.ndarray) -> None:
        """Set to 0 the cells visible from `positions`, without growth (the start of a run)."""
        self.values.ravel()[self.table.union(positions).ravel()] = 0.0

    def tick(self, positions: np.ndarray) -> None:
        """Grow every free cell, then zero the cells visible from `positions`."""
        self.tick_linear(self.table.linear(positions))

    def tick_linear(self, lin: np.ndarray) -> None:
        """`tick` for positions already given as checked linear indices (the hot path)."""
        t = self.table
        _tick(
            self.values.ravel(),
            self._free,
            t.masks,
            t.free_index,
            lin,
            t.off_lin,
            self.params.rate,
            self.params.l_max,
        )

    def average(self) -> float:
        return float(self.values.sum() / self.table.free_lin.shape[0])
