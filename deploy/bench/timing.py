"""Timing helpers shared by the benchmarks: best-of-N wall times, the least disturbed by load."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_of(fn: Callable[[], object], repeats: int) -> float:
    """Best wall time of `repeats` calls, in seconds (the least disturbed by other load)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def per_call(fn: Callable[[], object], calls: int, repeats: int = 5) -> float:
    """Best-of-`repeats` mean time of one call over `calls` calls, in seconds."""

    def batch() -> None:
        for _ in range(calls):
            fn()

    return best_of(batch, repeats) / calls
