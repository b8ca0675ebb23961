"""A numba kernel that runs for about a second and returns a tuple of arrays, as the planner's
and the sight lists' kernels do: what a signal landing inside a kernel is tested with."""

from __future__ import annotations

import numpy as np
from numba import njit

LONG = 600_000_000  # steps: about a second on a 2-core CI machine, so past a signal at 0.05 s


@njit(nogil=True)
def busy(n: int):
    x = np.uint64(88172645463325252)
    for _ in range(n):
        x ^= x << np.uint64(13)
        x ^= x >> np.uint64(7)
        x ^= x << np.uint64(17)
    out = np.full(3, x)
    return out, out.copy()
