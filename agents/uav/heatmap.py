"""The UAV's heatmap (the paper's generateHeatmap) in numpy alone: its shape, the UAV's mark, and
the sums of the particles' latency weights over coarse cells.

The L-PF's own kernel (`agents.uav.lpf.heatmap_kernel`) is numba; this is its test oracle, and
what the recorder draws the UAV's heatmap with. The recorder runs in the coordinator, which needs
no other kernel: importing numba there for this alone cost 0.25 s of CPU in the middle of every
distributed run's first ticks.
"""

from __future__ import annotations

import numpy as np

UAV_CELL_VALUE = -100.0  # the paper's heatmap value of the coarse cell holding the UAV


def heatmap_shape(shape: tuple[int, int], cell: int) -> tuple[int, int]:
    """The coarse grid of `cell` x `cell` squares over a map of `shape` (a last square may be cut)."""
    return -(-shape[0] // cell), -(-shape[1] // cell)


def sum_weights(particles: np.ndarray, weights: np.ndarray, cell: int, out: np.ndarray) -> None:
    """Add each of robot r's particles' weight W_r to its coarse cell of `out` (zeroed first), in
    particle order, as the kernel does (the same sums to the bit)."""
    out[:] = 0.0
    flat = particles.reshape(-1, 2) // cell
    np.add.at(out, (flat[:, 0], flat[:, 1]), np.repeat(weights, particles.shape[1]))


def weight_heatmap(
    particles: np.ndarray, weights: np.ndarray, shape: tuple[int, int], cell: int
) -> np.ndarray:
    """The heatmap's weight sums alone (no UAV mark), from particles (R, P, 2) and weights (R,)."""
    out = np.zeros(heatmap_shape(shape, cell))
    sum_weights(particles, weights, cell, out)
    return out
